//! The `voxcast._voxcast` extension module: PyO3 wrappers over the Voxcast crates.
//!
//! Nothing here computes anything a Rust user of the crates would not get: every function
//! converts its arguments (Python objects, numpy arrays, axis order), releases the GIL, calls
//! the crates, and converts the result back. The one Python-facing type that is new is
//! `source::ArraySource`, a `VolumeSource` that reads boxes of any array-like object by
//! slicing it, holding the GIL only while one slab is copied.
//!
//! Axis convention (documented in docs/python.md): a C-ordered numpy array of shape `(D, H, W)`
//! has x fastest, exactly Voxcast's raw order, so `shape (D, H, W)` is `dims (W, H, D)`.
//! `shape` and `spacing` follow the array's axis order (z, y, x); points are `(x, y, z)`.

use pyo3::exceptions::PyException;
use pyo3::prelude::*;

mod convert;
mod dataset;
mod errors;
mod render;
mod source;
mod util;

pyo3::create_exception!(
    voxcast,
    VoxcastError,
    PyException,
    "An error reported by the Voxcast Rust crates; the message is theirs."
);

/// The extension module (imported by the `voxcast` package, which re-exports everything).
#[pymodule]
fn _voxcast(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add("VoxcastError", py.get_type::<VoxcastError>())?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_function(wrap_pyfunction!(convert::convert, m)?)?;
    m.add_function(wrap_pyfunction!(dataset::open, m)?)?;
    m.add_class::<dataset::Dataset>()?;
    render::register(m)?;
    Ok(())
}
