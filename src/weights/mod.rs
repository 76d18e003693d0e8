//! Weight files: reading safetensors through memmap2, and a store that checks every tensor.

#[cfg(feature = "onnx")]
pub(crate) mod onnx;
mod stored;

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::fmt::Display;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, MutexGuard};

use candle_core::{CpuStorage, DType, Device, Storage, Tensor};
use raptr_kernels::KernelPath;
use rayon::prelude::*;
use safetensors::{Dtype, SafeTensors};

use crate::config::Config;
use crate::error::{config_of, require_file, Error, Result};
use crate::synth::Rng;

pub use stored::StoredTensor;

/// The folded form of the pose decoder's `ref_pose_head(query_embed[:, :d])`, `[N, 3K]`, that
/// an ONNX file may hold instead of `ref_pose_head` (weights/README.md, "Folded forms").
pub(crate) const INITIAL_LOGITS: &str = "initial_reference_logits";

/// The folded form of a decoder's first-layer `tgt + self_attn(tgt + pos, tgt)`, `[n, d]`, under
/// `layers.0` (weights/README.md, "Folded forms").
pub(crate) const FIRST_RESIDUAL: &str = "self_attn_residual";

/// A decoder's query positions alone, `[n, d]`, held with [`FIRST_RESIDUAL`] when the export
/// folded the query embedding's content half away.
pub(crate) const QUERY_POS: &str = "query_pos";

/// What reading a weight file needs to know of the model, which the model supplies (so that
/// this module does not depend on the model's).
#[cfg(feature = "onnx")]
pub(crate) trait Contract {
    /// Every tensor a weight file of `config` holds, with its shape, in the order the model
    /// loads them.
    fn tensors(&self, config: &Config) -> Result<Vec<(String, Vec<usize>)>>;
    /// The contract's sine positions of a `rows x cols` map, `[rows * cols, d]` row-major.
    fn sine_position(&self, rows: usize, cols: usize, d: usize) -> Vec<f32>;
}

/// The header metadata key that holds the config JSON.
pub const CONFIG_KEY: &str = "raptr_config";

/// The tensors and config of a weight file, before the model takes them.
#[derive(Debug)]
pub struct WeightFile {
    /// Where the weights came from.
    pub path: PathBuf,
    /// The validated config.
    pub config: Config,
    /// Every tensor by contract name: f32 tensors of a safetensors file stay in its memory
    /// map until the model packs them; the others are converted to f32.
    pub tensors: HashMap<String, StoredTensor>,
    /// The storage dtypes of the file's tensors (f32, f16, bf16; f64 in an ONNX file), each
    /// once, widest first: a half-precision file may keep some tensors in f32
    /// (`weights/export.py --keep-f32`).
    pub dtypes: Vec<DType>,
    /// Initializers of an ONNX file that mapped to no contract name (listed when a tensor is
    /// missing); empty for safetensors.
    pub unmapped_initializers: Vec<String>,
    /// Where each tensor of an ONNX file came from (initializer and transform, for `raptr-infer
    /// inspect`); empty for safetensors, whose tensors carry their names.
    pub sources: BTreeMap<String, String>,
    /// What wrote an ONNX file: its producer and version, the torch version raptr's exporter
    /// records and its opsets (`pytorch 2.16.0, torch 2.16.0 (opset 18)`), which a file that
    /// does not map names; `None` for safetensors.
    pub exporter: Option<String>,
}

impl WeightFile {
    /// Reads a safetensors file (memory-mapped) with the config in its header metadata.
    pub fn read_safetensors(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        require_file(path)?;
        let file = File::open(path).map_err(|source| Error::Io {
            path: path.to_path_buf(),
            source,
        })?;
        // SAFETY: the map is read-only and lives while the tensors that stay in it do (until
        // the model has packed them); a file truncated under us may fault, which is the usual
        // caveat of memory-mapped reading.
        let mmap = unsafe { memmap2::Mmap::map(&file) }.map_err(|source| Error::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let map = Arc::new(mmap);
        Self::parse(&map, path, Some(&map))
    }

    /// Parses the bytes of a safetensors file; `path` names it in errors. Every tensor is
    /// copied out of `bytes`.
    pub fn from_bytes(bytes: &[u8], path: &Path) -> Result<Self> {
        Self::parse(bytes, path, None)
    }

    /// Parses `bytes`; when they are `map`, its f32 tensors stay there.
    fn parse(bytes: &[u8], path: &Path, map: Option<&Arc<memmap2::Mmap>>) -> Result<Self> {
        let fail = |problem: String| Error::Weights {
            path: path.to_path_buf(),
            problems: vec![problem],
        };
        let (_, meta) =
            SafeTensors::read_metadata(bytes).map_err(|e| fail(not_safetensors(bytes, e)))?;
        let json = meta
            .metadata()
            .as_ref()
            .and_then(|m| m.get(CONFIG_KEY))
            .ok_or_else(|| fail(format!("the header metadata has no `{CONFIG_KEY}`")))?;
        let config = Config::from_json(json).map_err(config_of(path))?;
        let st = SafeTensors::deserialize(bytes).map_err(|e| fail(not_safetensors(bytes, e)))?;
        // Copies (of what cannot stay in the map) in parallel: for a large file, copies and
        // their page faults are most of the load.
        let read: Vec<std::result::Result<(String, DType, StoredTensor), String>> = st
            .tensors()
            .into_par_iter()
            .map(|(name, view)| {
                let dtype = match view.dtype() {
                    Dtype::F32 => DType::F32,
                    Dtype::F16 => DType::F16,
                    Dtype::BF16 => DType::BF16,
                    other => {
                        return Err(format!(
                            "{name}: dtype {other:?} (expected F32, F16 or BF16)"
                        ))
                    }
                };
                let start = (view.data().as_ptr() as usize).wrapping_sub(bytes.as_ptr() as usize);
                let mapped = map
                    .filter(|_| dtype == DType::F32)
                    .and_then(|map| StoredTensor::mapped(map, start, view.shape()));
                if let Some(mapped) = mapped {
                    return Ok((name, dtype, mapped));
                }
                Tensor::from_raw_buffer(view.data(), dtype, view.shape(), &Device::Cpu)
                    .and_then(|t| t.to_dtype(DType::F32))
                    .map(|t| (name.clone(), dtype, t.into()))
                    .map_err(|e| format!("{name}: {e}"))
            })
            .collect();
        let mut tensors = HashMap::new();
        let mut dtypes = Vec::new();
        let mut problems = Vec::new();
        for entry in read {
            match entry {
                Ok((name, dtype, tensor)) => {
                    if !dtypes.contains(&dtype) {
                        dtypes.push(dtype);
                    }
                    tensors.insert(name, tensor);
                }
                Err(problem) => problems.push(problem),
            }
        }
        if !problems.is_empty() {
            return Err(Error::Weights {
                path: path.to_path_buf(),
                problems,
            });
        }
        // f32 first, then the narrower ones.
        dtypes.sort_by_key(|d| std::cmp::Reverse(d.size_in_bytes()));
        Ok(Self {
            path: path.to_path_buf(),
            config,
            tensors,
            dtypes,
            unmapped_initializers: Vec::new(),
            exporter: None,
            sources: BTreeMap::new(),
        })
    }
}

/// Hands tensors to the model's constructors and keeps account: a tensor asked for that is
/// missing or mis-shaped, and a tensor never asked for, are all reported together by
/// [`Store::finish`]. While building, a defective tensor is stood in for by zeros of the expected
/// shape so that the build goes on and finds every other defect; `finish` then fails. Layers
/// may be built on several threads at once ([`Scope::join`]).
pub(crate) struct Store {
    tensors: HashMap<String, StoredTensor>,
    /// The kernel path the weights are packed for.
    kernels: KernelPath,
    /// When set, every tensor asked for is drawn at random from this generator instead.
    random: Option<Mutex<Rng>>,
    used: Mutex<BTreeSet<String>>,
    problems: Mutex<Vec<String>>,
    /// Every tensor asked for, with its shape: in the model's order for random weights (built
    /// in order), the threads' interleaving of it otherwise.
    #[cfg(feature = "onnx")]
    requests: Mutex<Vec<(String, Vec<usize>)>>,
}

impl Store {
    pub(crate) fn new(tensors: HashMap<String, StoredTensor>, kernels: KernelPath) -> Self {
        Self {
            tensors,
            kernels,
            random: None,
            used: Mutex::default(),
            problems: Mutex::default(),
            #[cfg(feature = "onnx")]
            requests: Mutex::default(),
        }
    }

    /// A store that makes up seeded random weights of whatever shape is asked for.
    pub(crate) fn random(seed: u64, kernels: KernelPath) -> Self {
        Self {
            random: Some(Mutex::new(Rng::new(seed))),
            ..Self::new(HashMap::new(), kernels)
        }
    }

    pub(crate) fn root(&self) -> Scope<'_> {
        Scope {
            store: self,
            prefix: String::new(),
        }
    }

    /// The kernel path the weights are packed for.
    pub(crate) fn kernels(&self) -> KernelPath {
        self.kernels
    }

    /// Every tensor asked for so far, with its shape: the contract's list of tensors for the
    /// config the model was built from.
    #[cfg(feature = "onnx")]
    pub(crate) fn requests(&self) -> Vec<(String, Vec<usize>)> {
        locked(&self.requests).clone()
    }

    /// All problems found (in the order of their text, whichever thread found them first),
    /// then the unexpected tensors; `Ok` when there are none.
    pub(crate) fn finish(self, path: &Path) -> Result<()> {
        let used = into_inner(self.used);
        let mut problems = into_inner(self.problems);
        problems.sort();
        let mut unexpected: Vec<&String> =
            self.tensors.keys().filter(|k| !used.contains(*k)).collect();
        unexpected.sort();
        problems.extend(
            unexpected
                .into_iter()
                .map(|k| format!("unexpected tensor {k}")),
        );
        if problems.is_empty() {
            Ok(())
        } else {
            Err(Error::Weights {
                path: path.to_path_buf(),
                problems,
            })
        }
    }
}

/// A name prefix inside a [`Store`]: the module tree is the weight-name tree.
#[derive(Clone)]
pub(crate) struct Scope<'a> {
    store: &'a Store,
    prefix: String,
}

impl<'a> Scope<'a> {
    /// The kernel path that layers built from this scope pack their weights for.
    pub(crate) fn kernels(&self) -> KernelPath {
        self.store.kernels
    }

    /// A kernel's refusal to pack this scope's weights: a defect of the weight file, named
    /// with the scope (the model fills in the file, [`in_weight_file`]).
    pub(crate) fn defect(&self, e: raptr_kernels::ShapeError) -> Error {
        Error::Weights {
            path: PathBuf::new(),
            problems: vec![format!("{}: {e}", self.prefix)],
        }
    }

    /// The child scope `prefix.name`.
    pub(crate) fn pp(&self, name: impl Display) -> Scope<'a> {
        let prefix = if self.prefix.is_empty() {
            name.to_string()
        } else {
            format!("{}.{name}", self.prefix)
        };
        Scope {
            store: self.store,
            prefix,
        }
    }

    /// `(a(), b())`, on two threads for a weight file; in this order for random weights, whose
    /// draws (and the list of tensors asked for) follow the order of the requests.
    pub(crate) fn join<A: Send, B: Send>(
        &self,
        a: impl FnOnce() -> A + Send,
        b: impl FnOnce() -> B + Send,
    ) -> (A, B) {
        if self.store.random.is_some() {
            (a(), b())
        } else {
            rayon::join(a, b)
        }
    }

    /// Whether the store holds `prefix.name` (never, for random weights).
    pub(crate) fn has(&self, name: &str) -> bool {
        self.store.tensors.contains_key(&self.pp(name).prefix)
    }

    /// The tensor `prefix.name`, which must have `shape`.
    pub(crate) fn get(&self, shape: &[usize], name: &str) -> Tensor {
        match self.lookup(shape, name) {
            Lookup::Found(stored) => stored.to_tensor().unwrap_or_else(|e| {
                self.problem(format!("{}: {e}", self.pp(name).prefix));
                zeros(shape)
            }),
            Lookup::StandIn(t) => t,
        }
    }

    /// Runs `f` on the f32 values of `prefix.name`, which must have `shape`: borrowed from the
    /// weight file's map where they are there (no copy), as [`Scope::get`] otherwise.
    pub(crate) fn with_f32<R>(
        &self,
        shape: &[usize],
        name: &str,
        f: impl FnOnce(&[f32]) -> R,
    ) -> Result<R> {
        match self.lookup(shape, name) {
            Lookup::Found(stored) => stored.with_f32(f),
            Lookup::StandIn(t) => with_host_f32(&t, f),
        }
    }

    /// Books a request for `prefix.name` of `shape` and finds it: a stored tensor of that
    /// shape (values checked), or a stand-in (random weights, or zeros for a tensor that is
    /// missing or mis-shaped, which is a problem).
    fn lookup(&self, shape: &[usize], name: &str) -> Lookup<'a> {
        let full = self.pp(name).prefix;
        #[cfg(feature = "onnx")]
        locked(&self.store.requests).push((full.clone(), shape.to_vec()));
        if let Some(state) = &self.store.random {
            return Lookup::StandIn(random_tensor(&full, shape, &mut locked(state)));
        }
        let found = self.store.tensors.get(&full);
        locked(&self.store.used).insert(full.clone());
        match found {
            Some(t) if t.dims() == shape => {
                if !t.with_f32(all_finite).unwrap_or(false) {
                    self.problem(format!("{full}: holds NaN or infinity"));
                }
                Lookup::Found(t)
            }
            Some(t) => {
                self.problem(format!("{full}: shape {:?}, expected {shape:?}", t.dims()));
                Lookup::StandIn(zeros(shape))
            }
            None => {
                self.problem(format!("missing tensor {full} {shape:?}"));
                Lookup::StandIn(zeros(shape))
            }
        }
    }

    fn problem(&self, problem: String) {
        locked(&self.store.problems).push(problem);
    }
}

/// What [`Scope::lookup`] found.
enum Lookup<'a> {
    Found(&'a StoredTensor),
    StandIn(Tensor),
}

/// Plausible random values for the tensor `name`: norm scales and variances in [0.5, 1.5),
/// biases and means small, embeddings ~N(0, 1), weights ~N(0, 1/fan_in).
fn random_tensor(name: &str, shape: &[usize], rng: &mut Rng) -> Tensor {
    let mut uniform = || rng.uniform() as f32;
    let n: usize = shape.iter().product();
    let fan_in: usize = shape.iter().skip(1).product::<usize>().max(1);
    let positive = name.ends_with("running_var") || (shape.len() == 1 && name.ends_with("weight"));
    let small = name.ends_with("bias") || name.ends_with("running_mean");
    let scale = if name.ends_with("embed") || name.ends_with("embed.weight") {
        1.0
    } else if small {
        0.1
    } else {
        (1.0 / fan_in as f32).sqrt()
    };
    let data: Vec<f32> = (0..n)
        .map(|_| {
            if positive {
                0.5 + uniform()
            } else {
                // Irwin-Hall: the sum of four uniforms, centred and scaled to unit variance.
                let g = (uniform() + uniform() + uniform() + uniform() - 2.0) * 3f32.sqrt();
                g * scale
            }
        })
        .collect();
    Tensor::from_vec(data, shape, &Device::Cpu).expect("a tensor of its own shape")
}

/// Whether no value is NaN or infinite: their exponent bits are all set, a comparison of bit
/// patterns that vectorises on any x86-64 or aarch64 baseline (chunks in parallel, no early
/// exit inside one).
fn all_finite(values: &[f32]) -> bool {
    const EXPONENT: u32 = 0x7f80_0000;
    values.par_chunks(1 << 16).all(|c| {
        c.iter().fold(0u32, |bad, x| {
            bad | u32::from(x.to_bits() & EXPONENT == EXPONENT)
        }) == 0
    })
}

/// The value behind `mutex`; a thread that panicked holding it leaves nothing half-done (a
/// holder pushes, inserts, or steps the random generator, whose every state is valid).
fn locked<T>(mutex: &Mutex<T>) -> MutexGuard<'_, T> {
    mutex
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// The value in `mutex`, as [`locked`].
fn into_inner<T>(mutex: Mutex<T>) -> T {
    mutex
        .into_inner()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

fn zeros(shape: &[usize]) -> Tensor {
    Tensor::zeros(shape, DType::F32, &Device::Cpu).expect("zeros on the CPU cannot fail")
}

/// Runs `f` on the f32 data of `t`, borrowed when `t` is a contiguous f32 tensor on the CPU
/// (no copy), copied otherwise.
pub(crate) fn with_host_f32<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> Result<R> {
    {
        let (storage, layout) = t.storage_and_layout();
        if let (Storage::Cpu(CpuStorage::F32(data)), Some((start, end))) =
            (&*storage, layout.contiguous_offsets())
        {
            return Ok(f(&data[start..end]));
        }
    }
    Ok(f(&t
        .to_dtype(DType::F32)?
        .flatten_all()?
        .to_vec1::<f32>()?))
}

/// Why `bytes` are not a safetensors file, naming what they look like instead when it is a
/// PyTorch checkpoint (a zip archive, or a pickle) or an ONNX file's protobuf.
fn not_safetensors(bytes: &[u8], e: safetensors::SafeTensorError) -> String {
    let looks_like = if bytes.starts_with(b"PK\x03\x04") || bytes.starts_with(&[0x80]) {
        ": it looks like a PyTorch checkpoint (.pth/.pt); convert it with \
         `python weights/export.py --checkpoint FILE` (weights/README.md)"
    } else if bytes.starts_with(&[0x08]) {
        ": it looks like an ONNX model; name it `.onnx`"
    } else {
        ""
    };
    format!("not a safetensors file ({e}){looks_like}")
}

/// A weight-file error found while the layers were built ([`Scope::defect`]), named with the
/// file `path`; other errors unchanged.
pub(crate) fn in_weight_file(path: &Path) -> impl Fn(Error) -> Error + '_ {
    move |e| match e {
        Error::Weights { path: p, problems } if p.as_os_str().is_empty() => Error::Weights {
            path: path.to_path_buf(),
            problems,
        },
        other => other,
    }
}

/// The problem line that names what wrote an ONNX file that does not map
/// ([`WeightFile::exporter`]).
pub(crate) fn exported_by(exporter: &str) -> String {
    format!("exported by {exporter}; weights/README.md lists the exporters and styles raptr reads")
}
