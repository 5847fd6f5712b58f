//! Argument conversion shared by the wrappers: numpy dtypes, axis order, byte sizes.

use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyString;
use voxcast_format::DType;

/// The numpy dtype string (little-endian) that holds `d`'s voxels.
pub fn numpy_name(d: DType) -> &'static str {
    match d {
        DType::U8 => "<u1",
        DType::I8 => "<i1",
        DType::U16 => "<u2",
        DType::I16 => "<i2",
        DType::U32 => "<u4",
        DType::F32 => "<f4",
    }
}

/// `numpy.dtype(obj)`.
pub fn np_dtype<'py>(py: Python<'py>, obj: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
    py.import("numpy")?.getattr("dtype")?.call1((obj,))
}

/// The Voxcast type of a numpy dtype, if Voxcast stores it as is: `(dtype, exact)`.
/// `exact == false` means the values are cast (float64 -> f32, bool -> u8).
pub fn voxcast_dtype(dt: &Bound<'_, PyAny>) -> PyResult<Option<(DType, bool)>> {
    let kind: String = dt.getattr("kind")?.extract()?;
    let size: usize = dt.getattr("itemsize")?.extract()?;
    Ok(match (kind.as_str(), size) {
        ("u", 1) => Some((DType::U8, true)),
        ("i", 1) => Some((DType::I8, true)),
        ("u", 2) => Some((DType::U16, true)),
        ("i", 2) => Some((DType::I16, true)),
        ("u", 4) => Some((DType::U32, true)),
        ("f", 4) => Some((DType::F32, true)),
        ("f", 8) | ("f", 2) => Some((DType::F32, false)),
        ("b", 1) => Some((DType::U8, false)),
        _ => None,
    })
}

/// The Voxcast type named by a user's `dtype=` argument (a numpy dtype, a type, or a name such
/// as "u16" or "uint16").
pub fn dtype_arg(py: Python<'_>, obj: &Bound<'_, PyAny>) -> PyResult<DType> {
    if let Ok(s) = obj.cast::<PyString>() {
        if let Ok(d) = s.extract::<String>()?.parse::<DType>() {
            return Ok(d);
        }
    }
    let dt = np_dtype(py, obj).map_err(|_| PyTypeError::new_err(format!("dtype {obj} is not a numpy dtype")))?;
    match voxcast_dtype(&dt)? {
        Some((d, true)) => Ok(d),
        _ => Err(PyTypeError::new_err(format!(
            "dtype {dt} is not a Voxcast voxel type (uint8, int8, uint16, int16, uint32, float32)"
        ))),
    }
}

/// numpy `shape (D, H, W)` -> Voxcast `dims [W, H, D]`.
pub fn dims_from_shape(shape: &[usize]) -> PyResult<[u64; 3]> {
    if shape.len() != 3 {
        return Err(PyValueError::new_err(format!(
            "a volume must have 3 dimensions (D, H, W), got shape {shape:?}; add axes with a[None] for 2D data"
        )));
    }
    if shape.contains(&0) {
        return Err(PyValueError::new_err(format!("shape {shape:?} has an empty axis")));
    }
    Ok([shape[2] as u64, shape[1] as u64, shape[0] as u64])
}

/// Voxcast `[x, y, z]` -> numpy axis order `(z, y, x)`.
pub fn zyx<T: Copy>(a: [T; 3]) -> (T, T, T) {
    (a[2], a[1], a[0])
}

/// numpy-order `(sz, sy, sx)` -> Voxcast `[sx, sy, sz]`, checked finite and positive.
pub fn spacing_arg(s: Option<(f64, f64, f64)>) -> PyResult<Option<[f64; 3]>> {
    let Some((z, y, x)) = s else { return Ok(None) };
    let sp = [x, y, z];
    if sp.iter().any(|v| !v.is_finite() || *v <= 0.0) {
        return Err(PyValueError::new_err(format!(
            "spacing ({z}, {y}, {x}) must be three finite positive numbers (z, y, x)"
        )));
    }
    Ok(Some(sp))
}

/// A byte count: an int, or a string with a K/M/G/T suffix (powers of 1024; "512M", "2GiB").
pub fn bytes_arg(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<u64> {
    if let Ok(n) = obj.extract::<u64>() {
        return Ok(n);
    }
    let bad = || {
        PyValueError::new_err(format!(
            "{what}={obj} is not a byte count (an int, or a string such as '512M')"
        ))
    };
    let s: String = obj.extract().map_err(|_| bad())?;
    let t = s.trim().to_ascii_uppercase();
    let t = t.strip_suffix("IB").or_else(|| t.strip_suffix('B')).unwrap_or(&t);
    let (num, mul) = match t.chars().last() {
        Some('K') => (&t[..t.len() - 1], 1u64 << 10),
        Some('M') => (&t[..t.len() - 1], 1 << 20),
        Some('G') => (&t[..t.len() - 1], 1 << 30),
        Some('T') => (&t[..t.len() - 1], 1 << 40),
        _ => (t, 1),
    };
    let v: f64 = num.trim().parse().map_err(|_| bad())?;
    if !v.is_finite() || v < 0.0 || v * mul as f64 > u64::MAX as f64 {
        return Err(bad());
    }
    Ok((v * mul as f64) as u64)
}
