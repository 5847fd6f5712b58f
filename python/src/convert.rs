//! `voxcast.convert`: a path, numpy array, memmap or array-like to a dataset.

use crate::errors::{volume, vx};
use crate::source::{ArraySource, ErrorSlot, PyProgress};
use crate::util::{bytes_arg, dims_from_shape, dtype_arg, np_dtype, spacing_arg, voxcast_dtype, zyx};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};
use std::path::{Path, PathBuf};
use voxcast_format::{DType, Layout};
use voxcast_volume::{ConvertOptions, ConvertReport, Endian, RawSource, VolumeError, VolumeSource};

/// A source with its spacing replaced by the caller's.
struct Respaced<'a> {
    inner: &'a dyn VolumeSource,
    spacing: [f64; 3],
}

impl VolumeSource for Respaced<'_> {
    fn dims(&self) -> [u64; 3] {
        self.inner.dims()
    }
    fn dtype(&self) -> DType {
        self.inner.dtype()
    }
    fn spacing(&self) -> [f64; 3] {
        self.spacing
    }
    fn origin(&self) -> [f64; 3] {
        self.inner.origin()
    }
    // The caller's spacing replaces the file's voxel size, so its orientation too (the
    // diagonal of the new spacing); whether it holds labels stays the file's word.
    fn labels(&self) -> bool {
        self.inner.labels()
    }
    fn sequential(&self) -> bool {
        self.inner.sequential()
    }
    fn input_bytes(&self) -> u64 {
        self.inner.input_bytes()
    }
    fn read_box(&self, origin: [u64; 3], size: [u64; 3], out: &mut [u8]) -> Result<(), VolumeError> {
        self.inner.read_box(origin, size, out)
    }
    fn constant_box(&self, origin: [u64; 3], size: [u64; 3]) -> Option<Vec<u8>> {
        self.inner.constant_box(origin, size)
    }
}

fn endian_arg(s: &str) -> PyResult<Endian> {
    match s {
        "little" | "<" => Ok(Endian::Little),
        "big" | ">" => Ok(Endian::Big),
        _ => Err(PyValueError::new_err(format!("endian='{s}' must be 'little' or 'big'"))),
    }
}

/// A path-like argument as a path, or `None` for anything else.
fn as_path(py: Python<'_>, obj: &Bound<'_, PyAny>) -> PyResult<Option<PathBuf>> {
    let is_path = obj.is_instance_of::<pyo3::types::PyString>() || obj.hasattr("__fspath__")?;
    if !is_path {
        return Ok(None);
    }
    let p = py.import("os")?.getattr("fspath")?.call1((obj,))?;
    Ok(Some(p.extract()?))
}

/// A `numpy.memmap` that maps a whole raw file from its `offset` in C order, as a [`RawSource`]
/// (read with positioned reads, so the mapping's pages never count against this process), or
/// `None` when it is a view, Fortran-ordered, copy-on-write, of another type, or the file holds
/// more than it.
fn memmap_source(
    py: Python<'_>,
    obj: &Bound<'_, PyAny>,
    dims: [u64; 3],
    dtype: DType,
    exact: bool,
) -> PyResult<Option<RawSource>> {
    let np = py.import("numpy")?;
    if !exact || !obj.is_instance(&np.getattr("memmap")?)? {
        return Ok(None);
    }
    let mmap_type = py.import("mmap")?.getattr("mmap")?;
    let base = obj.getattr("base")?;
    let c_contiguous: bool = obj.getattr("flags")?.getattr("c_contiguous")?.extract()?;
    let filename = obj.getattr("filename")?;
    // Copy-on-write maps ("c") may hold changes the file does not; those are read by slicing.
    let mode: String = obj.getattr("mode")?.extract().unwrap_or_default();
    if !base.is_instance(&mmap_type)? || !c_contiguous || filename.is_none() || mode == "c" {
        return Ok(None);
    }
    let byteorder: String = obj.getattr("dtype")?.getattr("byteorder")?.extract()?;
    let endian = match byteorder.as_str() {
        ">" => Endian::Big,
        "=" if cfg!(target_endian = "big") => Endian::Big,
        _ => Endian::Little,
    };
    let path: PathBuf = filename.extract()?;
    let offset: u64 = obj.getattr("offset")?.extract()?;
    Ok(RawSource::open(&path, dims, dtype, endian, offset).ok())
}

fn report_dict<'py>(py: Python<'py>, r: &ConvertReport) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("path", &r.out_dir)?;
    d.set_item("input_bytes", r.input_bytes)?;
    d.set_item("meta_bytes", r.meta_bytes)?;
    d.set_item("data_bytes", r.data_bytes)?;
    d.set_item("output_bytes", r.output_bytes())?;
    d.set_item("percent_of_raw", r.percent_of_raw())?;
    d.set_item("total_bricks", r.total_bricks())?;
    d.set_item("constant_bricks", r.constant_bricks())?;
    d.set_item("constant_percent", r.constant_percent())?;
    d.set_item("seconds", r.seconds)?;
    d.set_item("mb_per_s", r.mb_per_s())?;
    d.set_item("threads", r.threads)?;
    d.set_item("tile_bricks", zyx(r.tile_bricks))?;
    d.set_item("mapped_bytes", r.mapped_bytes)?;
    d.set_item("peak_rss", r.peak_rss)?;
    d.set_item("channels", r.channels)?;
    let levels = PyList::empty(py);
    for (i, l) in r.levels.iter().enumerate() {
        let ld = PyDict::new(py);
        ld.set_item("level", i)?;
        ld.set_item("shape", zyx(l.dims))?;
        ld.set_item("bricks", l.bricks)?;
        ld.set_item("stored", l.stored)?;
        ld.set_item("constant", l.constant)?;
        levels.append(ld)?;
    }
    d.set_item("levels", levels)?;
    Ok(d)
}

/// Convert a volume into a Voxcast dataset directory `out`.
///
/// `source` is a path (any format the importers read; a raw file needs `shape` and `dtype`), a
/// numpy array, a `numpy.memmap` (read straight from its file), or any array-like with `shape`,
/// `dtype` and `[z0:z1, y0:y1, x0:x1]` slicing (zarr, dask, h5py), read slab by slab so memory
/// stays within `memory` bytes plus one slab. Arrays are `(D, H, W)` with x fastest.
/// For files, `format`, `array`, `level` (OME-Zarr), `channel`, `time`, `rescale` ("apply" or
/// "keep"), `temp_dir` and `max_temp` are the importer options of `voxcast convert`.
/// `space_check=False` starts even when the worst case (every brick the source does not know to
/// be constant stored) exceeds the free disk.
/// Several channels (docs/format.md section 2b): a file with a channel axis (NIfTI dim 5, TIFF
/// samples, OME `c`) keeps every channel unless `channel=` picks one, and a list or tuple of
/// arrays of one shape converts each array as a channel.
/// Returns the conversion report as a dict. The GIL is released while converting.
#[pyfunction]
#[pyo3(signature = (source, out, brick=64, *, layout="morton", memory=None, threads=None, force=false,
    space_check=true, spacing=None, dtype=None, shape=None, header_bytes=0, endian="little", progress=None,
    format=None, array=None, level=None, channel=None, time=None, rescale="apply", temp_dir=None, max_temp=None,
    labels=false))]
#[allow(clippy::too_many_arguments)]
pub fn convert<'py>(
    py: Python<'py>,
    source: &Bound<'py, PyAny>,
    out: PathBuf,
    brick: u64,
    layout: &str,
    memory: Option<&Bound<'py, PyAny>>,
    threads: Option<usize>,
    force: bool,
    space_check: bool,
    spacing: Option<(f64, f64, f64)>,
    dtype: Option<&Bound<'py, PyAny>>,
    shape: Option<Vec<usize>>,
    header_bytes: u64,
    endian: &str,
    progress: Option<Py<PyAny>>,
    format: Option<&str>,
    array: Option<String>,
    level: Option<u64>,
    channel: Option<u64>,
    time: Option<u64>,
    rescale: &str,
    temp_dir: Option<PathBuf>,
    max_temp: Option<&Bound<'py, PyAny>>,
    labels: bool,
) -> PyResult<Bound<'py, PyDict>> {
    // Before any reading: an existing dataset at `out` is kept unless force=True (the converter's
    // own refusal names the command line's --force).
    if !force && voxcast_volume::DatasetPaths::new(&out).exists() {
        return Err(vx(format!(
            "{} already exists (pass force=True to replace it)",
            out.display()
        )));
    }
    let mut import = voxcast_io::ImportOptions {
        format: format
            .map(|f| f.parse::<voxcast_io::Format>())
            .transpose()
            .map_err(PyValueError::new_err)?,
        array,
        level,
        channel,
        time,
        rescale: match rescale {
            "apply" => voxcast_io::RescaleMode::Apply,
            "keep" => voxcast_io::RescaleMode::Keep,
            _ => {
                return Err(PyValueError::new_err(format!(
                    "rescale='{rescale}' must be 'apply' or 'keep'"
                )))
            }
        },
        temp_dir,
        max_temp_bytes: max_temp
            .map(|m| bytes_arg(m, "max_temp"))
            .transpose()?
            .unwrap_or(u64::MAX),
        forward: None,
    };
    let import_given = import.format.is_some()
        || import.array.is_some()
        || import.level.is_some()
        || import.channel.is_some()
        || import.time.is_some();
    let mut opts = ConvertOptions {
        brick,
        layout: layout
            .parse::<Layout>()
            .map_err(|e| PyValueError::new_err(e.to_string()))?,
        threads,
        force,
        space_check,
        labels,
        ..ConvertOptions::default()
    };
    if threads == Some(0) {
        return Err(PyValueError::new_err(
            "threads must be at least 1 (or None for every core)",
        ));
    }
    if let Some(m) = memory {
        opts.memory_budget = bytes_arg(m, "memory")?;
    }
    // The converter reads each source once, in order: a gzip file is read as it decompresses
    // where whole slabs fit the budget (no temporary copy), as `voxcast convert` does.
    import.forward = Some(voxcast_io::SlabBudget {
        brick,
        budget: opts.memory_budget,
    });
    if let Some(p) = &progress {
        if !p.bind(py).is_callable() {
            return Err(PyTypeError::new_err(
                "progress must be callable as progress(done_bytes, total_bytes)",
            ));
        }
    }
    let spacing = spacing_arg(spacing)?;
    let errors = ErrorSlot::default();
    let prog = PyProgress::new(progress, &errors);

    // Resolve the sources (one per channel): a file, a memmap's file, or slices of array-likes.
    let mut boxes: Vec<Box<dyn VolumeSource + '_>> = Vec::new();
    if let Some(path) = as_path(py, source)? {
        if shape.is_none() && dtype.is_none() && import.channel.is_none() {
            let count = py.detach(|| voxcast_io::channel_count(&path, &import)).map_err(vx)?;
            for c in (0..count).filter(|_| count > 1) {
                let one = voxcast_io::ImportOptions {
                    channel: Some(c),
                    ..import.clone()
                };
                boxes.push(path_source(py, &path, None, None, header_bytes, endian, &one)?);
            }
        }
        if boxes.is_empty() {
            boxes.push(path_source(py, &path, shape, dtype, header_bytes, endian, &import)?);
        }
    } else {
        if import_given {
            return Err(PyTypeError::new_err(
                "format=, array=, level=, channel= and time= select what to read from a file; the source is an array",
            ));
        }
        if shape.is_some() || header_bytes != 0 {
            return Err(PyTypeError::new_err(
                "shape= and header_bytes= are for raw files; an array has its own shape",
            ));
        }
        // A list or tuple of arrays: one channel each (nested lists of numbers are one array).
        let items: Vec<Bound<'py, PyAny>> = match source.cast::<PyList>().map(|l| l.iter().collect::<Vec<_>>()) {
            Ok(v) => v,
            Err(_) => match source.cast::<pyo3::types::PyTuple>() {
                Ok(t) => t.iter().collect(),
                Err(_) => Vec::new(),
            },
        };
        let channels_given = !items.is_empty()
            && items
                .iter()
                .all(|a| a.hasattr("shape").unwrap_or(false) && a.hasattr("dtype").unwrap_or(false));
        let items = if channels_given { items } else { vec![source.clone()] };
        for item in &items {
            boxes.push(array_source(py, item, dtype, spacing, &errors)?);
        }
    }
    let respaced: Vec<Respaced<'_>>;
    let srcs: Vec<&dyn VolumeSource> = match spacing {
        Some(sp) if boxes.iter().any(|b| b.spacing() != sp) => {
            respaced = boxes
                .iter()
                .map(|b| Respaced {
                    inner: &**b,
                    spacing: sp,
                })
                .collect();
            respaced.iter().map(|r| r as &dyn VolumeSource).collect()
        }
        _ => boxes.iter().map(|b| &**b as &dyn VolumeSource).collect(),
    };

    let result = py.detach(|| voxcast_volume::convert_channels(&srcs, &out, &opts, &prog));
    if let Some(e) = errors.take() {
        return Err(e);
    }
    let report = result.map_err(volume)?;
    report_dict(py, &report)
}

/// One array-like as a source (a memmap read from its file, anything else slab by slab).
fn array_source<'py, 'e>(
    py: Python<'py>,
    source: &Bound<'py, PyAny>,
    dtype: Option<&Bound<'py, PyAny>>,
    spacing: Option<[f64; 3]>,
    errors: &'e ErrorSlot,
) -> PyResult<Box<dyn VolumeSource + 'e>> {
    {
        let np = py.import("numpy")?;
        let arr = if source.hasattr("shape")? && source.hasattr("dtype")? && source.hasattr("__getitem__")? {
            source.clone()
        } else {
            np.getattr("asarray")?.call1((source,)).map_err(|e| {
                PyTypeError::new_err(format!(
                    "source must be a path, a numpy array or an array-like with shape, dtype and slicing ({e})"
                ))
            })?
        };
        let kind: String = arr.getattr("dtype")?.getattr("kind")?.extract().unwrap_or_default();
        if kind == "O" {
            return Err(PyTypeError::new_err(
                "source must be a path, a numpy array or an array-like with shape, dtype and slicing \
                 (it became a numpy array of Python objects)",
            ));
        }
        let shp: Vec<usize> = arr.getattr("shape")?.extract()?;
        let dims = dims_from_shape(&shp)?;
        let src_dt = np_dtype(py, &arr.getattr("dtype")?)?;
        let (vt, exact) = match dtype {
            Some(d) => {
                let vt = dtype_arg(py, d)?;
                (vt, voxcast_dtype(&src_dt)? == Some((vt, true)))
            }
            None => voxcast_dtype(&src_dt)?.ok_or_else(|| {
                PyTypeError::new_err(format!(
                    "arrays of {src_dt} cannot be stored as they are; pass dtype= one of \
                     uint8, int8, uint16, int16, uint32, float32 to cast slab by slab"
                ))
            })?,
        };
        let sp = spacing.unwrap_or([1.0; 3]);
        Ok(match memmap_source(py, &arr, dims, vt, exact)? {
            Some(raw) => Box::new(raw.with_spacing(sp)),
            None => Box::new(ArraySource::new(arr.unbind(), dims, vt, sp, errors)),
        })
    }
}

fn path_source(
    py: Python<'_>,
    path: &Path,
    shape: Option<Vec<usize>>,
    dtype: Option<&Bound<'_, PyAny>>,
    header_bytes: u64,
    endian: &str,
    import: &voxcast_io::ImportOptions,
) -> PyResult<Box<dyn VolumeSource>> {
    let endian = endian_arg(endian)?;
    match (shape, dtype) {
        (Some(shape), Some(dt)) => {
            let dims = dims_from_shape(&shape)?;
            let dt = dtype_arg(py, dt)?;
            let raw = RawSource::open(path, dims, dt, endian, header_bytes).map_err(volume)?;
            Ok(Box::new(raw))
        }
        (None, None) => match py.detach(|| voxcast_io::open(path, import)).map_err(vx)? {
            Some(s) => Ok(s),
            None => Err(vx(format!(
                "{}: not a format Voxcast recognises; for a raw file pass shape=(D, H, W) and dtype=",
                path.display()
            ))),
        },
        _ => Err(PyTypeError::new_err("a raw file needs both shape=(D, H, W) and dtype=")),
    }
}
