//! One tensor of a weight file: in memory, or still in the file's memory map, from where the
//! packed layers read it without a copy.

use std::sync::Arc;

use candle_core::{DType, Device, Tensor};
use memmap2::Mmap;

use super::with_host_f32;
use crate::error::Result;

/// A tensor of a [`super::WeightFile`], by contract name.
#[derive(Clone, Debug)]
pub struct StoredTensor(Stored);

#[derive(Clone, Debug)]
enum Stored {
    /// In memory (f32, or read as f32).
    Tensor(Tensor),
    /// Little-endian f32 values at `start` bytes into the map (a multiple of 4), `shape`.
    Mapped {
        map: Arc<Mmap>,
        start: usize,
        shape: Vec<usize>,
    },
}

impl StoredTensor {
    /// The f32 `shape` values at `start` bytes into `map`, when they are there, 4-byte aligned
    /// and native-endian (little, as safetensors writes them); `None` otherwise.
    pub(super) fn mapped(map: &Arc<Mmap>, start: usize, shape: &[usize]) -> Option<Self> {
        let len = shape.iter().product::<usize>().checked_mul(4)?;
        let fits = start.checked_add(len).is_some_and(|end| end <= map.len());
        let aligned = (map.as_ptr() as usize).checked_add(start)? % 4 == 0;
        (cfg!(target_endian = "little") && fits && aligned).then(|| {
            Self(Stored::Mapped {
                map: Arc::clone(map),
                start,
                shape: shape.to_vec(),
            })
        })
    }

    /// The tensor's shape.
    pub fn dims(&self) -> &[usize] {
        match &self.0 {
            Stored::Tensor(t) => t.dims(),
            Stored::Mapped { shape, .. } => shape,
        }
    }

    /// The tensor in memory, f32 (a copy out of the map for a mapped one).
    pub fn to_tensor(&self) -> Result<Tensor> {
        match &self.0 {
            Stored::Tensor(t) => Ok(t.to_dtype(DType::F32)?),
            Stored::Mapped { shape, .. } => {
                Ok(self.with_f32(|v| Tensor::from_slice(v, shape.as_slice(), &Device::Cpu))??)
            }
        }
    }

    /// Runs `f` on the f32 values, borrowed from the map or the tensor where they are f32
    /// already (no copy).
    pub(crate) fn with_f32<R>(&self, f: impl FnOnce(&[f32]) -> R) -> Result<R> {
        match &self.0 {
            Stored::Tensor(t) => with_host_f32(t, f),
            Stored::Mapped { map, start, shape } => {
                let len = shape.iter().product::<usize>();
                // SAFETY: `mapped` checked that the `4 * len` bytes at `start` lie inside the
                // map and are 4-byte aligned, and every bit pattern is an f32; the map is
                // read-only and outlives the borrow (held by `self`). A file truncated under
                // the map faults, the usual caveat of memory-mapped reading.
                let values = unsafe {
                    std::slice::from_raw_parts(map.as_ptr().add(*start).cast::<f32>(), len)
                };
                Ok(f(values))
            }
        }
    }
}

impl From<Tensor> for StoredTensor {
    /// A tensor in memory (read as f32).
    fn from(t: Tensor) -> Self {
        Self(Stored::Tensor(t))
    }
}
