//! Rendering wrappers: `Camera`, `TransferFunction`, `Dataset.render` and PNG encoding.

use crate::dataset::Dataset;
use crate::errors::vx;
use crate::VoxcastError;
use numpy::{PyArray1, PyArrayDyn, PyArrayMethods, PyUntypedArrayMethods};
use pyo3::exceptions::{PyFileNotFoundError, PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyString};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use voxcast_render::camera::{DEFAULT_AZIMUTH, DEFAULT_DISTANCE, DEFAULT_ELEVATION, DEFAULT_FOV};
use voxcast_render::{Camera as RCamera, Clip, Image, Isa, Projection, RenderSettings, TransferFunction as RTf};
use voxcast_volume::TreeVolume;

/// An `(x, y, z)` tuple from Python.
type Point3 = (f64, f64, f64);

fn projection_arg(s: &str) -> PyResult<Projection> {
    match s {
        "perspective" => Ok(Projection::Perspective),
        "orthographic" => Ok(Projection::Orthographic),
        _ => Err(PyValueError::new_err(format!(
            "projection='{s}' must be 'perspective' or 'orthographic'"
        ))),
    }
}

fn projection_name(p: Projection) -> &'static str {
    match p {
        Projection::Perspective => "perspective",
        Projection::Orthographic => "orthographic",
    }
}

fn finite3(v: (f64, f64, f64), what: &str) -> PyResult<[f64; 3]> {
    let a = [v.0, v.1, v.2];
    if a.iter().any(|x| !x.is_finite()) {
        return Err(PyValueError::new_err(format!("{what} {a:?} must be finite")));
    }
    Ok(a)
}

fn check_fov(fov: f64) -> PyResult<()> {
    if !(fov.is_finite() && fov > 0.0 && fov < 180.0) {
        return Err(PyValueError::new_err(format!("fov {fov} must be in (0, 180) degrees")));
    }
    Ok(())
}

/// A look-at camera in world space (the volume is centred at the origin, longest edge 1;
/// axes as in index space, up = +z for the orbit camera).
#[pyclass(frozen, module = "voxcast")]
#[derive(Clone)]
pub struct Camera {
    inner: RCamera,
}

#[pymethods]
impl Camera {
    /// A camera at `eye` looking at `target` with `up` as the up hint and a vertical field of
    /// view of `fov` degrees.
    #[new]
    #[pyo3(signature = (eye, target=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0), fov=DEFAULT_FOV, projection="perspective"))]
    fn new(
        eye: (f64, f64, f64),
        target: (f64, f64, f64),
        up: (f64, f64, f64),
        fov: f64,
        projection: &str,
    ) -> PyResult<Camera> {
        check_fov(fov)?;
        let (eye, target, up) = (finite3(eye, "eye")?, finite3(target, "target")?, finite3(up, "up")?);
        if eye == target {
            return Err(PyValueError::new_err("eye and target must differ"));
        }
        Ok(Camera {
            inner: RCamera {
                eye,
                target,
                up,
                fov_deg: fov,
                projection: projection_arg(projection)?,
            },
        })
    }

    /// The orbit camera of docs/conventions.md: `eye = target + distance * (cos el cos az, cos el sin az,
    /// sin el)`, azimuth from +x towards +y, elevation towards +z, angles in degrees.
    /// Defaults: azimuth 30, elevation 20, distance 2.2, fov 35.
    #[staticmethod]
    #[pyo3(signature = (azimuth=DEFAULT_AZIMUTH, elevation=DEFAULT_ELEVATION, distance=DEFAULT_DISTANCE,
        fov=DEFAULT_FOV, target=(0.0, 0.0, 0.0), projection="perspective"))]
    fn orbit(
        azimuth: f64,
        elevation: f64,
        distance: f64,
        fov: f64,
        target: (f64, f64, f64),
        projection: &str,
    ) -> PyResult<Camera> {
        check_fov(fov)?;
        if !(distance.is_finite() && distance > 0.0 && azimuth.is_finite() && elevation.is_finite()) {
            return Err(PyValueError::new_err(format!(
                "orbit(azimuth={azimuth}, elevation={elevation}, distance={distance}): angles must be finite and distance > 0"
            )));
        }
        let mut inner = RCamera::orbit(azimuth, elevation, distance, finite3(target, "target")?, fov);
        inner.projection = projection_arg(projection)?;
        Ok(Camera { inner })
    }

    /// Eye position `(x, y, z)` in world space.
    #[getter]
    fn eye(&self) -> (f64, f64, f64) {
        let e = self.inner.eye;
        (e[0], e[1], e[2])
    }
    /// Point looked at.
    #[getter]
    fn target(&self) -> (f64, f64, f64) {
        let e = self.inner.target;
        (e[0], e[1], e[2])
    }
    /// Up hint.
    #[getter]
    fn up(&self) -> (f64, f64, f64) {
        let e = self.inner.up;
        (e[0], e[1], e[2])
    }
    /// Vertical field of view in degrees.
    #[getter]
    fn fov(&self) -> f64 {
        self.inner.fov_deg
    }
    /// "perspective" or "orthographic".
    #[getter]
    fn projection(&self) -> &'static str {
        projection_name(self.inner.projection)
    }

    fn __repr__(&self) -> String {
        let c = &self.inner;
        format!(
            "Camera(eye={:?}, target={:?}, up={:?}, fov={}, projection='{}')",
            c.eye,
            c.target,
            c.up,
            c.fov_deg,
            projection_name(c.projection)
        )
    }
}

/// A piecewise-linear transfer function: colour and extinction (sigma, per unit of world
/// length) over a normalized key in [0, 1] (0 maps to the low end of the value range, 1 to the
/// high end).
#[pyclass(frozen, module = "voxcast")]
#[derive(Clone)]
pub struct TransferFunction {
    inner: RTf,
}

#[pymethods]
impl TransferFunction {
    /// Read a file: the thesis's text format (counts, `key r g b` lines, `key alpha` lines) or
    /// ParaView colour-map JSON (`.json`, keys in data units).
    #[staticmethod]
    fn from_file(py: Python<'_>, path: PathBuf) -> PyResult<TransferFunction> {
        if !path.is_file() {
            return Err(PyFileNotFoundError::new_err(format!(
                "transfer function file {} does not exist",
                path.display()
            )));
        }
        // `load` takes preset names first; a relative path is made explicit so it never is one.
        let spec = if path.is_relative() {
            Path::new(".").join(&path)
        } else {
            path
        };
        let spec = spec.to_string_lossy().into_owned();
        let inner = py.detach(|| RTf::load(&spec)).map_err(vx)?;
        Ok(TransferFunction { inner })
    }

    /// Build from points. `colors` is a sequence of `(key, r, g, b)` and `opacity` of
    /// `(key, sigma)`; or give only `colors` as `(key, r, g, b, sigma)` rows. Keys in [0, 1],
    /// colours in [0, 1], sigma >= 0. `range=(lo, hi)` makes that value range the default
    /// mapping of keys 0 and 1 (otherwise the voxel type's range, or the data's for float32).
    #[staticmethod]
    #[pyo3(signature = (colors, opacity=None, range=None))]
    fn from_points(
        colors: Vec<Vec<f64>>,
        opacity: Option<Vec<(f64, f64)>>,
        range: Option<(f64, f64)>,
    ) -> PyResult<TransferFunction> {
        let width = if opacity.is_some() { 4 } else { 5 };
        if let Some(row) = colors.iter().find(|r| r.len() != width) {
            return Err(PyValueError::new_err(if width == 4 {
                format!("colour point {row:?} must be (key, r, g, b)")
            } else {
                format!("point {row:?} must be (key, r, g, b, sigma) when opacity is not given")
            }));
        }
        let sigma = match opacity {
            Some(o) => o,
            None => colors.iter().map(|r| (r[0], r[4])).collect(),
        };
        let colors = colors.iter().map(|r| (r[0], [r[1], r[2], r[3]])).collect();
        let range = match range {
            Some((lo, hi)) if lo.is_finite() && hi.is_finite() && lo < hi => Some([lo, hi]),
            Some((lo, hi)) => {
                return Err(PyValueError::new_err(format!(
                    "range ({lo}, {hi}) must be finite with lo < hi"
                )))
            }
            None => None,
        };
        let inner = RTf::new(colors, sigma, range).map_err(|e| PyValueError::new_err(e.to_string()))?;
        Ok(TransferFunction { inner })
    }

    /// A built-in preset by name (see `TransferFunction.presets()`).
    #[staticmethod]
    fn preset(name: &str) -> PyResult<TransferFunction> {
        RTf::preset(name)
            .map(|inner| TransferFunction { inner })
            .ok_or_else(|| {
                PyValueError::new_err(format!(
                    "unknown preset '{name}' (presets: {})",
                    voxcast_render::PRESETS.join(", ")
                ))
            })
    }

    /// Names of the built-in presets.
    #[staticmethod]
    fn presets() -> Vec<&'static str> {
        voxcast_render::PRESETS.to_vec()
    }

    /// `[(key, (r, g, b)), ...]`, sorted by key.
    #[getter]
    fn colors(&self) -> Vec<(f64, (f64, f64, f64))> {
        self.inner
            .colors
            .iter()
            .map(|(k, c)| (*k, (c[0], c[1], c[2])))
            .collect()
    }
    /// `[(key, sigma), ...]`, sorted by key.
    #[getter]
    fn opacity(&self) -> Vec<(f64, f64)> {
        self.inner.sigma.clone()
    }
    /// The value range the keys map to by default, when the TF carries one (ParaView files).
    #[getter]
    fn range(&self) -> Option<(f64, f64)> {
        self.inner.native_range.map(|r| (r[0], r[1]))
    }
    /// Colour `(r, g, b)` at normalized key `k`.
    fn color_at(&self, k: f64) -> (f64, f64, f64) {
        let c = self.inner.color(k);
        (c[0], c[1], c[2])
    }
    /// Extinction at normalized key `k`.
    fn sigma_at(&self, k: f64) -> f64 {
        self.inner.sigma_at(k)
    }

    fn __repr__(&self) -> String {
        format!(
            "TransferFunction({} colour points, {} opacity points, range={:?})",
            self.inner.colors.len(),
            self.inner.sigma.len(),
            self.inner.native_range
        )
    }
}

/// `tf=` of `render`: a `TransferFunction`, or a string naming a preset or a file.
fn tf_arg(py: Python<'_>, tf: &Bound<'_, PyAny>) -> PyResult<RTf> {
    if let Ok(t) = tf.cast::<TransferFunction>() {
        return Ok(t.get().inner.clone());
    }
    let spec: String = if tf.is_instance_of::<PyString>() || tf.hasattr("__fspath__")? {
        py.import("os")?.getattr("fspath")?.call1((tf,))?.extract()?
    } else {
        return Err(PyTypeError::new_err(
            "tf must be a voxcast.TransferFunction, a preset name or a transfer function file",
        ));
    };
    py.detach(|| RTf::load(&spec)).map_err(vx)
}

fn isa_arg(s: &str) -> PyResult<Isa> {
    s.parse()
        .map_err(|_| PyValueError::new_err(format!("isa='{s}' must be 'avx512', 'avx2' or 'portable'")))
}

/// The transfer function `render` uses when none is given.
const DEFAULT_TF: &str = "bone";

static PNG_COUNTER: AtomicU64 = AtomicU64::new(0);

/// PNG bytes of `img`, via `Image::write_png` (the render crate has no in-memory encoder yet).
fn png_bytes(img: &Image) -> PyResult<Vec<u8>> {
    let n = PNG_COUNTER.fetch_add(1, Ordering::Relaxed);
    let path = std::env::temp_dir().join(format!(".voxcast-png-{}-{n}.png", std::process::id()));
    let result = img
        .write_png(&path)
        .map_err(vx)
        .and_then(|()| std::fs::read(&path).map_err(|e| vx(format!("{}: {e}", path.display()))));
    let _ = std::fs::remove_file(&path);
    result
}

/// An (h, w, 3) uint8 numpy array as a render-crate `Image`.
fn image_arg(pixels: &Bound<'_, PyAny>) -> PyResult<Image> {
    let py = pixels.py();
    let arr = py.import("numpy")?.getattr("ascontiguousarray")?.call1((pixels,))?;
    let arr = arr
        .cast::<PyArrayDyn<u8>>()
        .map_err(|_| PyTypeError::new_err("an image must be a uint8 array of shape (h, w, 3)"))?;
    let shape = arr.shape().to_vec();
    if shape.len() != 3 || shape[2] != 3 || shape[0] == 0 || shape[1] == 0 {
        return Err(PyValueError::new_err(format!(
            "an image must have shape (h, w, 3), got {shape:?}"
        )));
    }
    let (h, w) = (u32::try_from(shape[0]), u32::try_from(shape[1]));
    let (Ok(height), Ok(width)) = (h, w) else {
        return Err(PyValueError::new_err("image too large"));
    };
    Ok(Image {
        width,
        height,
        pixels: arr.readonly().as_slice()?.to_vec(),
    })
}

/// PNG-encode an (h, w, 3) uint8 array (8-bit RGB, as `voxcast render` writes it).
#[pyfunction]
fn encode_png<'py>(py: Python<'py>, pixels: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyBytes>> {
    let img = image_arg(pixels)?;
    let bytes = py.detach(|| png_bytes(&img))?;
    Ok(PyBytes::new(py, &bytes))
}

/// Write an (h, w, 3) uint8 array as an 8-bit RGB PNG file (the name must end in `.png`).
#[pyfunction]
fn write_png(py: Python<'_>, pixels: &Bound<'_, PyAny>, path: PathBuf) -> PyResult<()> {
    let png = path.extension().is_some_and(|e| e.eq_ignore_ascii_case("png"));
    if !png {
        return Err(PyValueError::new_err(format!(
            "{}: voxcast writes PNG images only; give a name ending in .png",
            path.display()
        )));
    }
    let img = image_arg(pixels)?;
    py.detach(|| img.write_png(&path)).map_err(vx)
}

/// Read a PNG file as an (h, w, 3) uint8 array.
#[pyfunction]
fn read_png<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyAny>> {
    let img = py.detach(|| Image::read_png(&path)).map_err(vx)?;
    let (h, w) = (img.height as usize, img.width as usize);
    Ok(PyArray1::from_vec(py, img.pixels).reshape([h, w, 3])?.into_any())
}

/// PSNR in dB of two (h, w, 3) uint8 images (docs/conventions.md's quality metric; inf when equal).
#[pyfunction]
fn psnr(py: Python<'_>, a: &Bound<'_, PyAny>, b: &Bound<'_, PyAny>) -> PyResult<f64> {
    let (a, b) = (image_arg(a)?, image_arg(b)?);
    py.detach(|| voxcast_render::psnr(&a, &b))
        .map_err(|e| PyValueError::new_err(e.to_string()))
}

#[pymethods]
impl Dataset {
    /// Render the dataset and return an `Image`: a numpy (h, w, 3) uint8 array with `.stats`
    /// (the dict `voxcast render --stats-json` prints), `.save(path)` and inline display in
    /// Jupyter. The defaults are those of `voxcast render` (the default orbit camera,
    /// `tf="bone"`, `size=(512, 512)`), so equal arguments give the CLI's image bit for bit.
    ///
    /// Level of detail: `quality=Q` (per-ray LOD, larger is finer, default 1), `lossless=True`
    /// (level 0 everywhere) or `level=L` (one uniform level); give at most one. `budget` caps
    /// the bytes of bricks the frame reads (bytes, `"512M"`, `"none"`; default `"auto"`, half
    /// the available memory); `.stats` then reports how it was spent and the estimated PSNR.
    /// `lod_rule` picks how LOD frames choose levels (`"both"`: pixel footprint and opacity,
    /// `"opacity"`, `"footprint"`), `lod_bias` shifts the footprint level, `supersample=K`
    /// traces K x K rays per pixel (1, 2, 4 or 8). The GIL is released while rendering.
    ///
    /// `overlays=[ds, ...]` draws other single-channel datasets of the same grid in the same pass
    /// (a segmentation over its scan): a label dataset with `label_colors` (`{id: (r, g, b, a)}`)
    /// and `labels_visible` (ids), which apply to every label layer, an intensity one with the
    /// next of `overlay_tfs` (default the channel colour ramps).
    #[pyo3(signature = (camera=None, tf=None, size=(512, 512), *, quality=None, lossless=false, level=None,
        step=0.5, termination=0.01, renderer="simd", preintegration=true, background=(0.0, 0.0, 0.0),
        range=None, threads=None, skip_empty=true, homogeneous=true, level_step=true, prefetch=true, isa=None,
        budget=None, mode="dvr", iso=None, shading=false, gradient_opacity=false, crop=None, clip_planes=None,
        lod_rule="both", lod_bias=0.0, supersample=1, channels=None, tfs=None, overlays=None, overlay_tfs=None,
        label_colors=None, labels_visible=None))]
    #[allow(clippy::too_many_arguments)]
    fn render<'py>(
        &self,
        py: Python<'py>,
        camera: Option<&Bound<'py, PyAny>>,
        tf: Option<&Bound<'py, PyAny>>,
        size: (u32, u32),
        quality: Option<f32>,
        lossless: bool,
        level: Option<usize>,
        step: f32,
        termination: f32,
        renderer: &str,
        preintegration: bool,
        background: (f32, f32, f32),
        range: Option<(f64, f64)>,
        threads: Option<usize>,
        skip_empty: bool,
        homogeneous: bool,
        level_step: bool,
        prefetch: bool,
        isa: Option<&str>,
        budget: Option<&Bound<'py, PyAny>>,
        mode: &str,
        iso: Option<f32>,
        shading: bool,
        gradient_opacity: bool,
        crop: Option<(Point3, Point3)>,
        clip_planes: Option<Vec<(f64, f64, f64, f64)>>,
        lod_rule: &str,
        lod_bias: f32,
        supersample: u32,
        channels: Option<Vec<usize>>,
        tfs: Option<Vec<Bound<'py, PyAny>>>,
        overlays: Option<Vec<Bound<'py, Dataset>>>,
        overlay_tfs: Option<Vec<Bound<'py, PyAny>>>,
        label_colors: Option<std::collections::BTreeMap<i64, (f64, f64, f64, f64)>>,
        labels_visible: Option<Vec<i64>>,
    ) -> PyResult<Bound<'py, PyAny>> {
        // Which channels, and one TF each (docs/rendering.md, "Several channels").
        let count = self.all.len();
        let chosen: Vec<usize> = channels.unwrap_or_else(|| (0..count).collect());
        if chosen.is_empty() {
            return Err(PyValueError::new_err("channels lists no channel"));
        }
        for (k, &c) in chosen.iter().enumerate() {
            if c >= count {
                return Err(PyValueError::new_err(format!(
                    "channel {c} does not exist: this dataset has {count} (0 to {})",
                    count - 1
                )));
            }
            if chosen[..k].contains(&c) {
                return Err(PyValueError::new_err(format!("channel {c} is listed twice")));
            }
        }
        if tf.is_some() && tfs.is_some() {
            return Err(PyValueError::new_err(
                "give tf= (one channel) or tfs=[...] (one per channel), not both",
            ));
        }
        if chosen.len() > 1 && tf.is_some() {
            return Err(PyValueError::new_err(format!(
                "{} channels: give one transfer function per channel with tfs=[...]",
                chosen.len()
            )));
        }
        let layer_tfs: Option<Vec<RTf>> = match &tfs {
            Some(list) if list.len() != chosen.len() => {
                return Err(PyValueError::new_err(format!(
                    "tfs has {} transfer functions for {} channels",
                    list.len(),
                    chosen.len()
                )))
            }
            Some(list) => Some(list.iter().map(|t| tf_arg(py, t)).collect::<PyResult<_>>()?),
            None if chosen.len() > 1 => Some((0..chosen.len()).map(voxcast_render::channels::default_tf).collect()),
            None => None,
        };
        // Overlays: single-channel datasets, each a layer after the channels.
        let overlays: Vec<crate::dataset::Shared> = overlays
            .unwrap_or_default()
            .iter()
            .map(|d| {
                let d = d.get();
                if d.all.len() > 1 {
                    return Err(PyValueError::new_err(format!(
                        "overlays takes single-channel datasets; one has {} channels",
                        d.all.len()
                    )));
                }
                Ok(d.vol.clone())
            })
            .collect::<PyResult<_>>()?;
        let intensity = overlays
            .iter()
            .filter(|o| !crate::dataset::read(o).header().labels)
            .count();
        let overlay_tfs: Vec<RTf> = match &overlay_tfs {
            Some(list) if list.len() != intensity => {
                return Err(PyValueError::new_err(format!(
                    "overlay_tfs has {} transfer functions for {intensity} intensity overlays",
                    list.len()
                )))
            }
            Some(list) => list.iter().map(|t| tf_arg(py, t)).collect::<PyResult<_>>()?,
            None => (0..intensity)
                .map(|k| voxcast_render::channels::default_tf(chosen.len() + k))
                .collect(),
        };
        let label_table = if label_colors.is_none() && labels_visible.is_none() {
            None
        } else {
            let mut t = voxcast_render::LabelTable::default();
            for (id, (r, g, b, a)) in label_colors.unwrap_or_default() {
                if [r, g, b].iter().any(|c| !(0.0..=1.0).contains(c)) || !(a.is_finite() && a >= 0.0) {
                    return Err(PyValueError::new_err(format!(
                        "label_colors[{id}]: colour must be in [0, 1] and a finite and >= 0"
                    )));
                }
                t.entries.insert(id, [r, g, b, a]);
            }
            t.visible = labels_visible.map(|v| v.into_iter().collect());
            Some(t)
        };
        let budget = match budget {
            None => voxcast_render::Budget::Auto,
            Some(b) => {
                if let Ok(n) = b.extract::<i64>() {
                    if n < 0 {
                        return Err(PyValueError::new_err(format!("budget {n} must not be negative")));
                    }
                    voxcast_render::Budget::Bytes(n as u64)
                } else if let Ok(t) = b.extract::<String>() {
                    t.parse().map_err(PyValueError::new_err)?
                } else {
                    return Err(PyTypeError::new_err(
                        "budget must be a byte count, a size like '512M', 'auto' or 'none'",
                    ));
                }
            }
        };
        let clip = Clip {
            crop: crop.map(|(lo, hi)| [[lo.0, lo.1, lo.2], [hi.0, hi.1, hi.2]]),
            planes: clip_planes
                .unwrap_or_default()
                .into_iter()
                .map(|p| [p.0, p.1, p.2, p.3])
                .collect(),
        };
        let cam = match camera {
            None => RCamera::default(),
            Some(c) => {
                c.cast::<Camera>()
                    .map_err(|_| PyTypeError::new_err("camera must be a voxcast.Camera (see Camera.orbit)"))?
                    .get()
                    .inner
            }
        };
        let tf = match (tf, &layer_tfs) {
            (Some(t), _) => tf_arg(py, t)?,
            (None, Some(list)) => list[0].clone(),
            (None, None) => RTf::preset(DEFAULT_TF).ok_or_else(|| vx("the default preset is missing"))?,
        };
        let invalid = |e: voxcast_render::RenderError| match e {
            voxcast_render::RenderError::Invalid(m) => PyValueError::new_err(m),
            e => vx(e),
        };
        let background = [background.0, background.1, background.2];
        let settings = RenderSettings {
            width: size.0,
            height: size.1,
            step,
            termination,
            lod_rule: lod_rule
                .parse()
                .map_err(|e: voxcast_render::RenderError| PyValueError::new_err(e.to_string()))?,
            lod_bias,
            supersample,
            renderer: renderer
                .parse()
                .map_err(|e: voxcast_render::RenderError| PyValueError::new_err(e.to_string()))?,
            preintegration,
            background,
            threads,
            range: range.map(|r| [r.0, r.1]),
            skip_empty,
            homogeneous,
            level_step,
            prefetch,
            isa: isa.map(isa_arg).transpose()?,
            budget,
            clip,
            cancel: Some(voxcast_render::Cancel::new()),
            ..RenderSettings::default()
        }
        // The shared choices and checks, as the CLI and the viewer make them.
        .builder()
        .lod(quality, lossless, level)
        .mode(mode, iso)
        .shading(shading, gradient_opacity)
        .build(crate::dataset::read(&self.vol).geometry().level_count())
        .map_err(invalid)?;
        let settings = RenderSettings {
            labels: label_table.or(settings.labels),
            ..settings
        };
        // Filled bricks over the memory cap go first (nothing reads them now), then the frame
        // reads every volume under its read lock.
        let shared: Vec<&crate::dataset::Shared> = chosen.iter().map(|&c| &self.all[c]).chain(&overlays).collect();
        crate::dataset::evict_before_frame(&shared, settings.budget);
        let guards: Vec<_> = chosen.iter().map(|&c| crate::dataset::read(&self.all[c])).collect();
        let overlay_guards: Vec<_> = overlays.iter().map(crate::dataset::read).collect();
        let overlays: Vec<&TreeVolume> = overlay_guards.iter().map(|g| &**g).collect();
        let vols: Vec<&TreeVolume> = guards.iter().map(|g| &**g).collect();
        let vol = vols[0];
        let mut layers: Vec<voxcast_render::Layer<'_>> = match &layer_tfs {
            Some(list) if chosen.len() > 1 => vols
                .iter()
                .zip(list)
                .map(|(vol, tf)| voxcast_render::Layer::new(vol, tf))
                .collect(),
            _ if !overlays.is_empty() => vec![voxcast_render::Layer::new(vol, &tf)],
            _ => Vec::new(),
        };
        voxcast_render::channels::push_overlays(&mut layers, overlays.iter().copied(), &overlay_tfs)
            .map_err(invalid)?;
        let cancel = settings.cancel.clone().expect("set above");
        // Render on a helper thread while this one checks Python's signals (Ctrl-C) every 20 ms
        // and raises the render's cancel flag when one arrives.
        let (result, interrupt) = py.detach(|| {
            std::thread::scope(|scope| {
                let job = scope.spawn(|| {
                    if layers.is_empty() {
                        voxcast_render::render(vol, &cam, &tf, &settings)
                    } else {
                        voxcast_render::render_channels(&layers, &cam, &settings)
                    }
                });
                let mut interrupt = None;
                while !job.is_finished() {
                    std::thread::sleep(std::time::Duration::from_millis(20));
                    if interrupt.is_none() {
                        if let Err(e) = Python::attach(|py| py.check_signals()) {
                            cancel.cancel();
                            interrupt = Some(e);
                        }
                    }
                }
                (job.join(), interrupt)
            })
        });
        if let Some(e) = interrupt {
            return Err(e);
        }
        let result = result.map_err(|_| VoxcastError::new_err("the render thread panicked"))?;
        let (img, stats) = result.map_err(invalid)?;
        // A brick that failed its checksum was drawn as zeros: raise instead of returning it.
        if let Some(e) = vols
            .iter()
            .copied()
            .chain(overlays.iter().copied())
            .find_map(|v| v.read_error())
        {
            return Err(VoxcastError::new_err(format!("{e}; no image returned")));
        }
        let (h, w) = (img.height as usize, img.width as usize);
        let pixels = PyArray1::from_vec(py, img.pixels).reshape([h, w, 3])?;
        let stats = py.import("json")?.getattr("loads")?.call1((stats.to_json(),))?;
        py.import("voxcast._image")?.getattr("Image")?.call1((pixels, stats))
    }
}

/// Add the rendering classes and functions to the module.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Camera>()?;
    m.add_class::<TransferFunction>()?;
    m.add("PRESETS", voxcast_render::PRESETS.to_vec())?;
    m.add_function(wrap_pyfunction!(encode_png, m)?)?;
    m.add_function(wrap_pyfunction!(write_png, m)?)?;
    m.add_function(wrap_pyfunction!(read_png, m)?)?;
    m.add_function(wrap_pyfunction!(psnr, m)?)?;
    Ok(())
}
