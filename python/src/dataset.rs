//! `voxcast.open` and the `Dataset` class: a memory-mapped `TreeVolume`.

use crate::errors::volume;
use crate::util::{numpy_name, zyx};
use numpy::{PyArray1, PyArrayDyn, PyArrayMethods, PyUntypedArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};
use rayon::prelude::*;
use std::path::PathBuf;
use std::sync::{Arc, RwLock, RwLockReadGuard};
use voxcast_format::{DType, Voxel};
use voxcast_volume::TreeVolume;

/// An opened Voxcast dataset (a directory holding `meta.vxm` and `data.vxd`), memory-mapped.
///
/// `shape` is numpy-style `(D, H, W)`, `spacing` is in the same axis order `(z, y, x)`, and
/// `dims` is Voxcast's `(W, H, D)`. Points given to `sample` are `(x, y, z)` in level-0 index
/// space: voxel `(x, y, z)` sits at the integer point, so `ds.sample([[x, y, z]])` at integers
/// equals `array[z, y, x]` of the array that was converted.
///
/// A multichannel dataset (`channels > 1`) opens every channel; `sample` and the properties read
/// channel 0 unless told, `render` composites the channels it is given (all by default).
#[pyclass(frozen, module = "voxcast")]
pub struct Dataset {
    /// Channel 0.
    pub(crate) vol: Shared,
    /// Every channel, channel 0 first.
    pub(crate) all: Vec<Shared>,
    path: PathBuf,
}

/// One channel's volume. Samples and frames read it under the read lock. `render` drops filled
/// bricks under the write lock, which it only tries for (`try_write`), so it never waits on a
/// reader and never blocks one for longer than the drop.
pub(crate) type Shared = Arc<RwLock<TreeVolume>>;

/// The read lock of `v` (a panic under the lock leaves the volume whole: its state changes are
/// each one step).
pub(crate) fn read(v: &Shared) -> RwLockReadGuard<'_, TreeVolume> {
    v.read().unwrap_or_else(|e| e.into_inner())
}

/// Before a frame with the brick budget `budget`: a volume whose bricks fill memory (an
/// OME-Zarr store read in place, or `mmap=False`) keeps them within it (`auto`: half the memory
/// available; shared by `vols`; none dropped with no budget), the bricks asked for least
/// recently going first, when nothing else reads it now (docs/in-place.md).
pub(crate) fn evict_before_frame(vols: &[&Shared], budget: voxcast_render::Budget) {
    let Some(cap) = budget.resolve() else {
        return;
    };
    let keep = cap / vols.len().max(1) as u64;
    for v in vols {
        if let Ok(mut w) = v.try_write() {
            w.evict_filled(keep);
        }
    }
}

/// Open a converted dataset directory, or an OME-Zarr multiscale image read in place (not
/// converted: docs/in-place.md): a folder, an `http(s)://` URL or an `s3://bucket/path`
/// (`s3_endpoint` names an S3-compatible server; default the AWS environment variables).
/// Raises `VoxcastError` when it is missing or invalid (checksums of the header and octree,
/// every field and brick address are checked). With `mmap=False` bricks are read with plain
/// reads instead of a memory map (network filesystems, disks that may fail: no SIGBUS), each
/// checked against its checksum when first read.
#[pyfunction]
#[pyo3(signature = (path, mmap=true, s3_endpoint=None))]
pub fn open(py: Python<'_>, path: PathBuf, mmap: bool, s3_endpoint: Option<String>) -> PyResult<Dataset> {
    // An OME-Zarr multiscale image is read in place (docs/in-place.md): one channel, 64^3 bricks.
    let remote = path
        .to_str()
        .filter(|p| voxcast_io::store::is_remote(p))
        .map(str::to_string);
    if remote.is_some() || voxcast_io::in_place::is_multiscale(&path) {
        let location = remote.unwrap_or_else(|| path.to_string_lossy().into_owned());
        let options = voxcast_io::store::RemoteOptions {
            s3_endpoint,
            ..voxcast_io::store::RemoteOptions::from_env()
        };
        let store = py
            .detach(|| {
                voxcast_io::in_place::open_location_in_place(
                    &location,
                    &options,
                    &voxcast_io::ImportOptions::default(),
                    64,
                )
            })
            .map_err(crate::errors::vx)?;
        let vol = Arc::new(RwLock::new(store.volume));
        return Ok(Dataset {
            vol: vol.clone(),
            all: vec![vol],
            path,
        });
    }
    let access = if mmap {
        voxcast_volume::Access::Mmap
    } else {
        voxcast_volume::Access::Read
    };
    let all: Vec<Shared> = py
        .detach(|| TreeVolume::open_channels(&path, access))
        .map_err(volume)?
        .into_iter()
        .map(|v| Arc::new(RwLock::new(v)))
        .collect();
    Ok(Dataset {
        vol: all[0].clone(),
        all,
        path,
    })
}

fn sample_all<T: Voxel>(vol: &TreeVolume, level: usize, pts: &[f32]) -> Vec<f32> {
    let mut out = vec![0f32; pts.len() / 3];
    out.par_chunks_mut(4096).enumerate().for_each(|(c, o)| {
        for (i, v) in o.iter_mut().enumerate() {
            let j = (c * 4096 + i) * 3;
            *v = vol.sample::<T>(level, [pts[j], pts[j + 1], pts[j + 2]]);
        }
    });
    out
}

#[pymethods]
impl Dataset {
    /// Numpy-style shape `(D, H, W)` of level 0.
    #[getter]
    fn shape(&self) -> (u64, u64, u64) {
        zyx(read(&self.vol).header().dims)
    }

    /// Voxcast's dims `(W, H, D)` of level 0 (x fastest).
    #[getter]
    fn dims(&self) -> (u64, u64, u64) {
        let d = read(&self.vol).header().dims;
        (d[0], d[1], d[2])
    }

    /// The voxel type as a `numpy.dtype`.
    #[getter]
    fn dtype<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        crate::util::np_dtype(
            py,
            &pyo3::types::PyString::new(py, numpy_name(read(&self.vol).header().dtype)),
        )
    }

    /// Voxel spacing in array axis order `(sz, sy, sx)`.
    #[getter]
    fn spacing(&self) -> (f64, f64, f64) {
        zyx(read(&self.vol).header().spacing)
    }

    /// True for a label volume (ids: the pyramid by mode, renders sample the nearest voxel).
    #[getter]
    fn labels(&self) -> bool {
        read(&self.vol).header().labels
    }

    /// The index -> physical affine as three rows `(m0, m1, m2, t)` in Voxcast's `(x, y, z)`
    /// order: `physical = m . (x, y, z) + t` (docs/format.md section 2a).
    #[getter]
    fn affine(&self) -> [[f64; 4]; 3] {
        read(&self.vol).header().affine
    }

    /// Bytes of bricks this process holds in its own memory for the dataset, every channel:
    /// those read with plain reads (`mmap=False`) or from a store read in place. 0 for a
    /// memory-mapped dataset, whose bricks the page cache holds. `render` keeps them within its
    /// budget (docs/in-place.md).
    #[getter]
    fn memory_bytes(&self) -> u64 {
        self.all
            .iter()
            .map(|v| read(v))
            .filter(|v| v.access() == voxcast_volume::Access::Read)
            .map(|v| v.resident_bytes())
            .sum()
    }

    /// Number of channels (each its own pyramid; docs/format.md section 2b).
    #[getter]
    fn channels(&self) -> usize {
        self.all.len()
    }

    /// Each channel's own `(min, max)` of its level-0 values (`None` when it has no finite
    /// value), channel 0 first.
    #[getter]
    fn channel_ranges(&self) -> Vec<Option<(f64, f64)>> {
        self.all
            .iter()
            .map(|v| {
                let (lo, hi) = read(v).value_range();
                (lo <= hi).then_some((lo, hi))
            })
            .collect()
    }

    /// Number of levels in the pyramid (level 0 is the finest, `levels - 1` a single brick).
    #[getter]
    fn levels(&self) -> usize {
        read(&self.vol).geometry().level_count()
    }

    /// Brick edge in voxels.
    #[getter]
    fn brick(&self) -> u64 {
        read(&self.vol).header().brick
    }

    /// The dataset directory.
    #[getter]
    fn path(&self) -> PathBuf {
        self.path.clone()
    }

    /// Everything the header and octree say, as a dict (shapes in `(z, y, x)` order).
    fn info<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let vol = read(&self.vol);
        let (h, g) = (vol.header(), vol.geometry());
        let d = PyDict::new(py);
        d.set_item("path", &self.path)?;
        d.set_item("shape", zyx(h.dims))?;
        d.set_item("dims", (h.dims[0], h.dims[1], h.dims[2]))?;
        d.set_item("dtype", h.dtype.name())?;
        d.set_item("brick", h.brick)?;
        d.set_item("layout", h.layout.name())?;
        d.set_item("levels", g.level_count())?;
        d.set_item("spacing", zyx(h.spacing))?;
        d.set_item("origin", zyx(h.origin))?;
        d.set_item("affine", h.affine)?;
        d.set_item("labels", h.labels)?;
        d.set_item("channels", h.channels)?;
        d.set_item("channel_ranges", self.channel_ranges())?;
        let range = (h.value_min <= h.value_max).then_some((h.value_min, h.value_max));
        d.set_item("value_range", range)?;
        d.set_item("nodes", g.node_count())?;
        d.set_item("stored_bricks", h.stored_bricks)?;
        d.set_item("data_bytes", h.data_bytes)?;
        d.set_item("meta_bytes", h.meta_bytes(g))?;
        d.set_item("raw_bytes", h.raw_bytes())?;
        let levels = PyList::empty(py);
        for l in 0..g.level_count() {
            let lg = g.level(l);
            let ld = PyDict::new(py);
            ld.set_item("level", l)?;
            ld.set_item("shape", zyx(lg.dims))?;
            ld.set_item("bricks", zyx(lg.bricks))?;
            levels.append(ld)?;
        }
        d.set_item("level_info", levels)?;
        Ok(d)
    }

    /// Trilinear samples at `points`, an `(..., 3)` array of level-0 index-space `(x, y, z)`
    /// coordinates, read from the bricks of `level` (0 = full resolution). Points outside the
    /// volume are clamped to it. Returns float32 of shape `points.shape[:-1]`.
    /// `channel` picks the channel of a multichannel dataset (default 0).
    #[pyo3(signature = (points, level=0, channel=0))]
    fn sample<'py>(
        &self,
        py: Python<'py>,
        points: &Bound<'py, PyAny>,
        level: usize,
        channel: usize,
    ) -> PyResult<Bound<'py, PyAny>> {
        let Some(vol) = self.all.get(channel) else {
            return Err(PyValueError::new_err(format!(
                "channel {channel} does not exist: this dataset has {} (0 to {})",
                self.all.len(),
                self.all.len() - 1
            )));
        };
        let top = read(&self.vol).top_level();
        if level > top {
            return Err(PyValueError::new_err(format!(
                "level {level} does not exist: this dataset has levels 0..={top}"
            )));
        }
        let kwargs = PyDict::new(py);
        kwargs.set_item("dtype", "float32")?;
        let arr = py
            .import("numpy")?
            .getattr("ascontiguousarray")?
            .call((points,), Some(&kwargs))
            .map_err(|e| PyValueError::new_err(format!("points must be an (N, 3) array of numbers: {e}")))?;
        let arr = arr.cast::<PyArrayDyn<f32>>()?;
        let shape = arr.shape().to_vec();
        if shape.last() != Some(&3) {
            return Err(PyValueError::new_err(format!(
                "points must have shape (N, 3) with (x, y, z) in the last axis, got {shape:?}"
            )));
        }
        let pts: Vec<f32> = arr.readonly().as_slice()?.to_vec();
        if let Some(bad) = pts.iter().position(|v| !v.is_finite()) {
            return Err(PyValueError::new_err(format!("point {} is not finite", bad / 3)));
        }
        let guard = read(vol);
        let vol = &*guard;
        let out = py.detach(|| match vol.header().dtype {
            DType::U8 => sample_all::<u8>(vol, level, &pts),
            DType::I8 => sample_all::<i8>(vol, level, &pts),
            DType::U16 => sample_all::<u16>(vol, level, &pts),
            DType::I16 => sample_all::<i16>(vol, level, &pts),
            DType::U32 => sample_all::<u32>(vol, level, &pts),
            DType::F32 => sample_all::<f32>(vol, level, &pts),
        });
        let flat = PyArray1::from_vec(py, out);
        flat.reshape(&shape[..shape.len() - 1])
            .map(|a| a.into_any())
            .or_else(|_| Ok(flat.into_any()))
    }

    fn __repr__(&self) -> String {
        let vol = read(&self.vol);
        let h = vol.header();
        let (d, hh, w) = zyx(h.dims);
        format!(
            "<voxcast.Dataset {} shape=({d}, {hh}, {w}) dtype={} brick={} levels={}>",
            self.path.display(),
            h.dtype,
            h.brick,
            read(&self.vol).geometry().level_count()
        )
    }
}
