//! The embedded Python interpreter: the project venv's, `python/` on the path, and the
//! array conversions that cross the boundary (whole buffers, never element by element).

use anyhow::{anyhow, Context, Result};
use numpy::{PyArrayDyn, PyArrayMethods, PyUntypedArrayMethods};
use proto::msg::{DType, Tensor};
use pyo3::prelude::*;
use pyo3::types::PyList;
use std::path::{Path, PathBuf};

fn site_packages(venv: &Path) -> Result<PathBuf> {
    let lib = venv.join("lib");
    let entries = std::fs::read_dir(&lib).with_context(|| {
        format!(
            "venv {} has no lib/ directory; run `make setup` (or pass a venv made with python -m venv)",
            venv.display()
        )
    })?;
    for e in entries.flatten() {
        let p = e.path().join("site-packages");
        if e.file_name().to_string_lossy().starts_with("python") && p.is_dir() {
            return Ok(p);
        }
    }
    Err(anyhow!("no lib/python*/site-packages in venv {}; run `make setup`", venv.display()))
}

/// Starts the interpreter (once per process) with the venv's packages and crl's `python/`
/// importable. Sizes torch's, OpenMP's and BLAS's pools to this process's share of the cores
/// ([`crate::cores::threads`]) and sets headless-GL defaults for the simulators.
pub fn init(venv: &Path) -> Result<()> {
    let site = site_packages(venv)?;
    let pkg = crate::venv::python_path();
    let threads = crate::cores::threads();
    // SAFETY: called before the interpreter (and any other thread that reads the
    // environment) starts; MUJOCO_GL must be set before mujoco is imported, the thread
    // counts before torch is.
    unsafe {
        for (k, v) in crate::cores::thread_env(threads) {
            std::env::set_var(k, v);
        }
        if std::env::var_os("MUJOCO_GL").is_none() {
            std::env::set_var("MUJOCO_GL", "egl");
        }
        if std::env::var_os("PYOPENGL_PLATFORM").is_none() {
            std::env::set_var("PYOPENGL_PLATFORM", std::env::var("MUJOCO_GL").unwrap_or_default());
        }
    }
    Python::attach(|py| -> PyResult<()> {
        let site_mod = py.import("site")?;
        site_mod.call_method1("addsitedir", (site.to_string_lossy().to_string(),))?;
        let sys = py.import("sys")?;
        let path = sys.getattr("path")?.cast_into::<PyList>()?;
        path.insert(0, pkg.to_string_lossy().to_string())?;
        Ok(())
    })
    .map_err(|e| anyhow!("embedding Python from {}: {}", venv.display(), format_err(&e)))?;
    tracing::info!(venv = %venv.display(), threads, cpus = %crate::cores::format_cpus(&crate::cores::available()), "embedded python ready");
    Ok(())
}

/// A Python exception as an error of the Rust side, its text [`format_err`]'s: what every
/// call across the boundary (`.map_err(py_err)`) turns a raised exception into.
pub fn py_err(e: PyErr) -> anyhow::Error {
    anyhow!(format_err(&e))
}

/// A JSON text (a run config, as every Python entry point takes it) as Python objects: a
/// `dict` for an object.
pub fn json_loads<'py>(py: Python<'py>, text: &str) -> Result<Bound<'py, PyAny>> {
    py.import("json").and_then(|j| j.call_method1("loads", (text,))).map_err(py_err)
}

/// A Python exception as one readable string: type, message and the traceback's last frames.
pub fn format_err(err: &PyErr) -> String {
    Python::attach(|py| {
        let tb = err
            .traceback(py)
            .and_then(|tb| tb.format().ok())
            .map(|s| {
                let lines: Vec<&str> = s.lines().collect();
                let tail = lines[lines.len().saturating_sub(6)..].join("\n");
                format!("\n{tail}")
            })
            .unwrap_or_default();
        format!("{}{}", err, tb)
    })
}

/// A Python `bytes` object as [`proto::Bytes`], without copying: the object is kept alive
/// with the view, so the learner writes an adapter from the trainer's own buffer straight
/// into shared memory.
pub fn shared_bytes(b: &Bound<'_, pyo3::types::PyBytes>) -> proto::Bytes {
    use pyo3::types::PyBytesMethods;
    /// The object and where its contents are.
    struct Owner {
        _obj: Py<pyo3::types::PyBytes>,
        ptr: *const u8,
        len: usize,
    }
    // SAFETY: the pointer is into the buffer of a `bytes` object this owner keeps alive; a
    // `bytes` never changes and never moves its buffer, so reading it needs no GIL, and a
    // `Py` may be dropped on any thread (pyo3 defers the decref to the next GIL holder).
    unsafe impl Send for Owner {}
    impl AsRef<[u8]> for Owner {
        fn as_ref(&self) -> &[u8] {
            // SAFETY: see `Send` above: `len` bytes at `ptr` live as long as `_obj`.
            unsafe { std::slice::from_raw_parts(self.ptr, self.len) }
        }
    }
    let s = b.as_bytes();
    proto::Bytes::from_owner(Owner { _obj: b.clone().unbind(), ptr: s.as_ptr(), len: s.len() })
}

/// Copies a C-contiguous numpy array (uint8, float32 or int64) into a [`Tensor`]: one memcpy.
pub fn array_to_tensor(obj: &Bound<'_, PyAny>) -> Result<Tensor> {
    fn take<T: numpy::Element + Copy>(obj: &Bound<'_, PyAny>, dtype: DType) -> Result<Option<Tensor>> {
        let Ok(arr) = obj.cast::<PyArrayDyn<T>>() else { return Ok(None) };
        let ro = arr.readonly();
        let shape = arr.shape().iter().map(|&d| d as u32).collect();
        let slice = ro.as_slice().map_err(|e| anyhow!("array is not C-contiguous ({e}); call np.ascontiguousarray"))?;
        // SAFETY: T is a plain numeric type; viewing its buffer as bytes is sound.
        let bytes = unsafe { std::slice::from_raw_parts(slice.as_ptr() as *const u8, std::mem::size_of_val(slice)) };
        Ok(Some(Tensor { dtype, shape, data: bytes.to_vec() }))
    }
    if let Some(t) = take::<u8>(obj, DType::U8)? {
        return Ok(t);
    }
    if let Some(t) = take::<f32>(obj, DType::F32)? {
        return Ok(t);
    }
    if let Some(t) = take::<i64>(obj, DType::I64)? {
        return Ok(t);
    }
    let ty = obj.getattr("dtype").map(|d| d.to_string()).unwrap_or_else(|_| obj.get_type().to_string());
    Err(anyhow!("expected a numpy array of uint8, float32 or int64, got {ty}"))
}

/// A numpy array holding a copy of `t`'s data, shaped like it.
pub fn tensor_to_array<'py>(py: Python<'py>, t: &Tensor) -> Result<Bound<'py, PyAny>> {
    if !t.is_consistent() {
        return Err(anyhow!(
            "tensor of shape {:?} has {} bytes, expected {}",
            t.shape,
            t.data.len(),
            t.numel().saturating_mul(t.dtype.size())
        ));
    }
    let shape: Vec<usize> = t.shape.iter().map(|&d| d as usize).collect();
    fn build<'py, T: numpy::Element + Copy + Default>(
        py: Python<'py>,
        data: &[u8],
        shape: &[usize],
    ) -> PyResult<Bound<'py, PyAny>> {
        let n = data.len() / std::mem::size_of::<T>();
        let mut v: Vec<T> = vec![T::default(); n];
        // SAFETY: v has exactly data.len() bytes of plain numeric storage.
        unsafe { std::ptr::copy_nonoverlapping(data.as_ptr(), v.as_mut_ptr() as *mut u8, data.len()) };
        Ok(numpy::PyArray1::from_vec(py, v).reshape(shape.to_vec())?.into_any())
    }
    let r = match t.dtype {
        DType::U8 => build::<u8>(py, &t.data, &shape),
        DType::F32 => build::<f32>(py, &t.data, &shape),
        DType::I64 => build::<i64>(py, &t.data, &shape),
    };
    r.map_err(|e| anyhow!("building a numpy array: {}", format_err(&e)))
}
