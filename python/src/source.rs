//! Python objects as converter input: [`ArraySource`] reads boxes of any array-like (numpy
//! arrays, memmaps, zarr, dask, h5py) by slicing it, and [`PyProgress`] forwards the converter's
//! progress to a Python callback and lets Ctrl-C cancel it.

use crate::util::numpy_name;
use numpy::{PyArrayDyn, PyArrayMethods, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PySlice, PyTuple};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;
use voxcast_format::{DType, Voxel};
use voxcast_volume::{Progress, VolumeError, VolumeSource};

/// The first Python exception raised while converting; re-raised when the conversion returns.
#[derive(Default)]
pub struct ErrorSlot(Mutex<Option<PyErr>>);

impl ErrorSlot {
    /// Keep `e` unless an earlier error is already kept.
    pub fn keep(&self, e: PyErr) {
        let mut g = self.0.lock().unwrap_or_else(|p| p.into_inner());
        if g.is_none() {
            *g = Some(e);
        }
    }
    /// The kept error, if any.
    pub fn take(&self) -> Option<PyErr> {
        self.0.lock().unwrap_or_else(|p| p.into_inner()).take()
    }
    /// True once an error is kept.
    pub fn is_set(&self) -> bool {
        self.0.lock().unwrap_or_else(|p| p.into_inner()).is_some()
    }
}

/// A `VolumeSource` over a Python array-like of shape `(D, H, W)`: `read_box` takes the GIL,
/// slices `obj[z0:z1, y0:y1, x0:x1]`, turns the slab into a C-contiguous little-endian numpy
/// array of the target type (`numpy.ascontiguousarray`, which also computes dask arrays and
/// reads zarr chunks), copies it out and lets the GIL go.
pub struct ArraySource<'a> {
    obj: Py<PyAny>,
    dims: [u64; 3],
    dtype: DType,
    spacing: [f64; 3],
    errors: &'a ErrorSlot,
}

impl<'a> ArraySource<'a> {
    /// Wrap `obj`, whose shape is `dims` reversed and whose voxels become `dtype`.
    pub fn new(obj: Py<PyAny>, dims: [u64; 3], dtype: DType, spacing: [f64; 3], errors: &'a ErrorSlot) -> Self {
        ArraySource {
            obj,
            dims,
            dtype,
            spacing,
            errors,
        }
    }

    fn read_py(&self, py: Python<'_>, origin: [u64; 3], size: [u64; 3], out: &mut [u8]) -> PyResult<()> {
        let slice = |a: usize| PySlice::new(py, origin[a] as isize, (origin[a] + size[a]) as isize, 1);
        let key = PyTuple::new(py, [slice(2), slice(1), slice(0)])?;
        let slab = self.obj.bind(py).get_item(key)?;
        let kwargs = PyDict::new(py);
        kwargs.set_item("dtype", numpy_name(self.dtype))?;
        let arr = py
            .import("numpy")?
            .getattr("ascontiguousarray")?
            .call((slab,), Some(&kwargs))?;
        let want = [size[2] as usize, size[1] as usize, size[0] as usize];
        match self.dtype {
            DType::U8 => copy_out::<u8>(&arr, want, out),
            DType::I8 => copy_out::<i8>(&arr, want, out),
            DType::U16 => copy_out::<u16>(&arr, want, out),
            DType::I16 => copy_out::<i16>(&arr, want, out),
            DType::U32 => copy_out::<u32>(&arr, want, out),
            DType::F32 => copy_out::<f32>(&arr, want, out),
        }
    }
}

/// Copy a C-contiguous numpy array of `T` and shape `want` into `out` as little-endian bytes.
fn copy_out<T: Voxel + numpy::Element>(arr: &Bound<'_, PyAny>, want: [usize; 3], out: &mut [u8]) -> PyResult<()> {
    let arr = arr.cast::<PyArrayDyn<T>>()?;
    if arr.shape() != want {
        return Err(pyo3::exceptions::PyValueError::new_err(format!(
            "slicing the source returned shape {:?} where {want:?} was asked for; \
             the array-like must support [z0:z1, y0:y1, x0:x1] slicing",
            arr.shape()
        )));
    }
    let ro = arr.readonly();
    let voxels = ro.as_slice()?;
    if cfg!(target_endian = "little") {
        out.copy_from_slice(bytemuck::cast_slice(voxels));
    } else {
        for (v, o) in voxels.iter().zip(out.chunks_exact_mut(T::DTYPE.size())) {
            v.write_le(o);
        }
    }
    Ok(())
}

impl VolumeSource for ArraySource<'_> {
    fn dims(&self) -> [u64; 3] {
        self.dims
    }
    fn dtype(&self) -> DType {
        self.dtype
    }
    fn spacing(&self) -> [f64; 3] {
        self.spacing
    }
    fn input_bytes(&self) -> u64 {
        self.dims.iter().product::<u64>() * self.dtype.size() as u64
    }
    fn read_box(&self, origin: [u64; 3], size: [u64; 3], out: &mut [u8]) -> Result<(), VolumeError> {
        Python::attach(|py| {
            self.read_py(py, origin, size, out).map_err(|e| {
                let msg = format!(
                    "reading [{}:{}, {}:{}, {}:{}] of the source: {e}",
                    origin[2],
                    origin[2] + size[2],
                    origin[1],
                    origin[1] + size[1],
                    origin[0],
                    origin[0] + size[0]
                );
                self.errors.keep(e);
                VolumeError::Invalid(msg)
            })
        })
    }
}

/// Converter progress for Python: calls `callback(done_bytes, total_bytes)` about every percent,
/// and cancels when Ctrl-C is pressed, the callback raises, or the source raised.
pub struct PyProgress<'a> {
    callback: Option<Py<PyAny>>,
    total: AtomicU64,
    done: AtomicU64,
    reported: AtomicU64,
    errors: &'a ErrorSlot,
}

impl<'a> PyProgress<'a> {
    /// Report to `callback` (if any); keep Python errors in `errors`.
    pub fn new(callback: Option<Py<PyAny>>, errors: &'a ErrorSlot) -> Self {
        PyProgress {
            callback,
            total: AtomicU64::new(0),
            done: AtomicU64::new(0),
            reported: AtomicU64::new(0),
            errors,
        }
    }

    fn report(&self, done: u64, total: u64) {
        if let Some(cb) = &self.callback {
            Python::attach(|py| {
                if let Err(e) = cb.bind(py).call1((done, total)) {
                    self.errors.keep(e);
                }
            });
        }
    }
}

impl Progress for PyProgress<'_> {
    fn set_total(&self, bytes: u64) {
        self.total.store(bytes, Ordering::Relaxed);
        self.report(0, bytes);
    }
    fn advance(&self, bytes: u64) {
        let done = self.done.fetch_add(bytes, Ordering::Relaxed) + bytes;
        let total = self.total.load(Ordering::Relaxed);
        let step = (total / 100).max(1);
        let last = self.reported.load(Ordering::Relaxed);
        if (done >= last + step || done >= total)
            && self
                .reported
                .compare_exchange(last, done, Ordering::Relaxed, Ordering::Relaxed)
                .is_ok()
        {
            self.report(done.min(total), total);
        }
    }
    fn cancelled(&self) -> bool {
        if self.errors.is_set() {
            return true;
        }
        Python::attach(|py| match py.check_signals() {
            Ok(()) => false,
            Err(e) => {
                self.errors.keep(e);
                true
            }
        })
    }
}
