//! Dense arrays on the wire: how observations and the other columns of a trajectory travel.

use serde::{Deserialize, Serialize};

/// Element type of a [`Tensor`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum DType {
    /// 8-bit unsigned (camera frames).
    U8,
    /// 32-bit float (proprioception, log-probs, rewards).
    F32,
    /// 64-bit signed (action tokens).
    I64,
}

impl DType {
    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            DType::U8 => 1,
            DType::F32 => 4,
            DType::I64 => 8,
        }
    }
    /// numpy's name for it, for the Python side.
    pub fn numpy(self) -> &'static str {
        match self {
            DType::U8 => "uint8",
            DType::F32 => "float32",
            DType::I64 => "int64",
        }
    }
}

/// A dense array as raw little-endian bytes with its shape: how observations and other
/// columns of a trajectory travel (one memcpy in, one out; never element by element).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Tensor {
    /// Element type.
    pub dtype: DType,
    /// Shape, outermost first (time first for trajectory columns).
    pub shape: Vec<u32>,
    /// `product(shape) * dtype.size()` bytes, C order, little-endian.
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
}

impl Default for Tensor {
    /// An empty column (no rows), to append to.
    fn default() -> Self {
        Tensor { dtype: DType::F32, shape: vec![0], data: vec![] }
    }
}

impl Tensor {
    /// Number of elements the shape says; `usize::MAX` for a shape no memory holds (a forged
    /// frame) instead of an overflow.
    pub fn numel(&self) -> usize {
        self.shape.iter().try_fold(1usize, |n, &d| n.checked_mul(d as usize)).unwrap_or(usize::MAX)
    }
    /// Whether the data length agrees with shape and dtype.
    pub fn is_consistent(&self) -> bool {
        self.numel().checked_mul(self.dtype.size()) == Some(self.data.len())
    }
    /// A float32 tensor from values.
    pub fn from_f32(shape: Vec<u32>, values: &[f32]) -> Self {
        let mut data = Vec::with_capacity(values.len() * 4);
        for v in values {
            data.extend_from_slice(&v.to_le_bytes());
        }
        Tensor { dtype: DType::F32, shape, data }
    }
    /// The values of a float32 tensor (None for another dtype).
    pub fn to_f32(&self) -> Option<Vec<f32>> {
        (self.dtype == DType::F32)
            .then(|| self.data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
    }
}
