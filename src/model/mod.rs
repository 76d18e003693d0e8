//! The whole RAPTR forward pass: preprocessed heatmaps `hor` `[B, T, D, W]` and `ver`
//! `[B, T, D, H]` in; joints `[B, N, K, 3]` in normalised radar coordinates, the pose
//! decoder's initial joints and the scores `σ(score)` `[B, N]` out. Four stages (backbone;
//! input projection and encoder; pose decoder; joint decoder), each callable alone and recorded
//! by name. Implements weights/CONTRACT.md, sections 3 to 7 through its submodules; inputs as
//! section 2 ("Input layout and coordinates"), section 8 ("Output") left to `crate::estimator`
//! and `crate::coords`. Kernels: one `raptr_kernels::KernelPath` (`LoadOptions::kernels`),
//! chosen at load, that every layer packs its weights for and runs. One form of activations
//! inside: row-major f32 buffers (the backbone's NHWC maps, its `Level`s, then tokens), with
//! candle tensors only at this module's public functions (inputs, outputs, stages).

use rayon::prelude::*;
use std::collections::BTreeMap;
use std::sync::Arc;

use candle_core::{DType, Device, Tensor};
use raptr_kernels::conv::MapBuffers;
use raptr_kernels::KernelPath;

mod backbone;
mod decoder_layer;
mod encoder;
mod input_proj;
mod joint_decoder;
mod nn;
mod pose_decoder;
pub mod position;
mod pseudo3d;

use backbone::{Backbone, Level};
use decoder_layer::{sigmoid, LayerOutput};
use encoder::Encoder;
use input_proj::InputProj;
use joint_decoder::JointDecoder;
use nn::values;
use pose_decoder::PoseDecoder;
use position::ViewGeometry;
use pseudo3d::Pseudo3dSampler;

use crate::config::Config;
use crate::error::{Error, Result};
use crate::weights::{exported_by, Store, WeightFile};

/// What the model computes for a batch, in normalised radar coordinates.
#[derive(Clone, Debug)]
pub struct ModelOutput {
    /// Final joints after the joint decoder, `[B, N, K, 3]` in `[0, 1]` (u_x, u_y, u_z).
    pub joints: Tensor,
    /// The pose decoder's joints, before the joint decoder, `[B, N, K, 3]`.
    pub initial_joints: Tensor,
    /// Pose confidence `σ(score)`, `[B, N]`.
    pub scores: Tensor,
}

/// The scratch memory of forward passes, owned by whoever runs them: the model itself holds
/// none (it is immutable and shared), so each stream or worker that keeps a workspace keeps its
/// buffers from one pass to the next, whatever other passes run at the same time. A fresh
/// workspace allocates, and faults in, what a pass needs; after a pass it holds that pass's
/// buffers (for hiber at batch 1 about 17 MiB) until it is dropped: a batch shared among the
/// workers a sample at a time ([`Model::forward_in`]) leaves one sample's buffers a worker, a
/// smaller batch (an evaluation's last) the whole batch's besides.
#[derive(Default)]
pub struct Workspace {
    /// The backbone's maps.
    backbone: MapBuffers,
    /// The encoder's token buffers.
    encoder: MapBuffers,
    /// One workspace a part of a batch split across the workers ([`Model::forward_in`]).
    parts: Vec<Workspace>,
}

impl std::fmt::Debug for Workspace {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Workspace").finish_non_exhaustive()
    }
}

/// Every intermediate result by the names of the golden fixtures (`backbone.hor.0`, `enc.1.ver`,
/// `pose.0.ref`, `joint.1.joints`, ...).
pub type Stages = BTreeMap<String, Tensor>;

/// Choices made once, when a model is loaded.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LoadOptions {
    /// The kernel path the weights are packed for and every layer runs
    /// ([`KernelPath::best`] by default; [`KernelPath::from_name`] picks another).
    pub kernels: KernelPath,
    /// Worker threads of the model's own pool, which every forward pass runs on; `None`
    /// (the default) runs on rayon's global pool.
    pub threads: Option<usize>,
}

/// The most worker threads a model's own pool may have ([`LoadOptions::threads`]): more is
/// refused before anything is loaded.
pub const MAX_THREADS: usize = 1024;

impl LoadOptions {
    /// Checks the options' ranges: `threads` within 1..=[`MAX_THREADS`].
    pub fn validate(&self) -> Result<()> {
        match self.threads {
            Some(0) => Err(Error::Options("threads must be at least 1".into())),
            Some(n) if n > MAX_THREADS => Err(Error::Options(format!(
                "threads {n} is more than the {MAX_THREADS} a model's pool may have"
            ))),
            _ => Ok(()),
        }
    }
}

impl Default for LoadOptions {
    fn default() -> Self {
        Self {
            kernels: KernelPath::best(),
            threads: None,
        }
    }
}

/// A loaded RAPTR model. Immutable after loading: `Send + Sync`, shareable across threads.
#[derive(Clone)]
pub struct Model {
    config: Config,
    kernels: KernelPath,
    /// The model's own worker pool (`LoadOptions::threads`), shared by its clones.
    pool: Option<Arc<rayon::ThreadPool>>,
    /// Shared by the model's clones (a clone with another calibration costs no weights).
    layers: Arc<Layers>,
}

/// The config and how the model runs, never the weights.
impl std::fmt::Debug for Model {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Model")
            .field("config", &self.config)
            .field("kernels", &self.kernels)
            .field("threads", &self.threads())
            .finish_non_exhaustive()
    }
}

/// Reads the weights and config of an ONNX export (`torch.onnx.export`, any style: README.md,
/// "ONNX"). The config comes from `config` when given, else from the model's `metadata_props`
/// (`raptr_config`), else from a sidecar `.json` next to the file.
#[cfg(feature = "onnx")]
pub fn read_onnx(
    path: impl AsRef<std::path::Path>,
    config: Option<&std::path::Path>,
) -> Result<WeightFile> {
    crate::weights::onnx::read_onnx(path.as_ref(), config, &ModelContract)
}

/// What sees each recorded stage's output, by the stage's name.
type StageRecorder<'a> = &'a mut dyn FnMut(String, &Tensor);

/// The contract as the model defines it: the tensors its layers ask for, its sine positions.
#[cfg(feature = "onnx")]
struct ModelContract;

#[cfg(feature = "onnx")]
impl crate::weights::Contract for ModelContract {
    fn tensors(&self, config: &Config) -> Result<Vec<(String, Vec<usize>)>> {
        let store = Store::random(1, KernelPath::best());
        Layers::load(config, &store)?;
        Ok(store.requests())
    }

    fn sine_position(&self, rows: usize, cols: usize, d: usize) -> Vec<f32> {
        position::sine_position(rows, cols, d)
    }
}

/// The model's layers, loaded from a store.
#[derive(Clone)]
struct Layers {
    backbone: Backbone,
    input_proj: Vec<InputProj>,
    hor: ViewGeometry,
    ver: ViewGeometry,
    encoder: Encoder,
    pseudo3d_sampler: Pseudo3dSampler,
    pose_decoder: PoseDecoder,
    joint_decoder: JointDecoder,
}

impl Layers {
    /// Every layer of `cfg`, each asking `store` for its tensors.
    fn load(cfg: &Config, store: &Store) -> Result<Self> {
        let root = store.root();
        let (w, d, s) = (cfg.backbone_width, cfg.d_model, cfg.num_levels);
        // The backbone (three quarters of the weights) beside everything after it, which
        // comes back as the model waiting for its backbone.
        let (backbone, with_backbone) = root.join(
            || Backbone::load(&root.pp("backbone"), cfg),
            || -> Result<_> {
                let input_proj = [2 * w, 4 * w, 8 * w]
                    .iter()
                    .enumerate()
                    .map(|(i, &c)| InputProj::load(&root.pp("input_proj").pp(i), c, d))
                    .collect::<Result<Vec<_>>>()?;
                let level_embed: Vec<Vec<f32>> = root.get(&[s, d], "level_embed").to_vec2()?;
                let hor = ViewGeometry::new(Config::level_shapes(cfg.hor_shape), &level_embed, d)?;
                let ver = ViewGeometry::new(Config::level_shapes(cfg.ver_shape), &level_embed, d)?;
                let encoder = Encoder::load(&root.pp("encoder"), cfg, &hor, &ver)?;
                let pseudo3d_sampler = Pseudo3dSampler::new(&hor, &ver, root.kernels())?;
                let pose_decoder = PoseDecoder::load(&root.pp("pose_decoder"), cfg)?;
                let joint_decoder = JointDecoder::load(&root.pp("joint_decoder"), cfg)?;
                Ok(move |backbone| Self {
                    backbone,
                    input_proj,
                    hor,
                    ver,
                    encoder,
                    pseudo3d_sampler,
                    pose_decoder,
                    joint_decoder,
                })
            },
        );
        let backbone = backbone?;
        Ok(with_backbone?(backbone))
    }
}

/// Runs `work` on one of `pool`'s threads, or without one in the rayon pool the caller is a
/// worker of (the global pool when it is none): the kernels' parallel loops inside then start
/// where their workers are, instead of each being handed over from (and waited for on) a
/// thread outside the pool. The load uses it: its many small packings each paid that hand-over.
fn on_pool<T: Send>(pool: Option<&rayon::ThreadPool>, work: impl FnOnce() -> T + Send) -> T {
    match pool {
        Some(pool) => pool.install(work),
        None => rayon::scope(|_| work()),
    }
}

impl Model {
    /// Builds the model from a weight file, checking every tensor against the config: missing,
    /// unexpected and mis-shaped tensors are reported together.
    pub fn from_weights(weights: WeightFile) -> Result<Self> {
        Self::from_weights_with(weights, &LoadOptions::default())
    }

    /// [`Model::from_weights`] with the given options.
    pub fn from_weights_with(weights: WeightFile, opts: &LoadOptions) -> Result<Self> {
        let WeightFile {
            path,
            config: cfg,
            tensors,
            unmapped_initializers,
            exporter,
            ..
        } = weights;
        let store = Store::new(tensors, opts.kernels);
        let onnx = (&unmapped_initializers[..], exporter.as_deref());
        Self::build(cfg, store, &path, onnx, opts)
    }

    /// A model of `config` with seeded random weights, for benchmarks and demos: its poses are
    /// meaningless.
    pub fn random(config: Config, seed: u64, opts: &LoadOptions) -> Result<Self> {
        Self::build(
            config,
            Store::random(seed, opts.kernels),
            std::path::Path::new("<random weights>"),
            (&[], None),
            opts,
        )
    }

    /// Reads a weight file by its extension, without building the model: `.onnx` as ONNX
    /// ([`read_onnx`], config from its metadata or a sidecar `.json`; needs the `onnx` feature),
    /// anything else as safetensors.
    pub fn read_weights(path: impl AsRef<std::path::Path>) -> Result<WeightFile> {
        Self::read_weights_with(path.as_ref(), None)
    }

    /// [`Model::read_weights`], an ONNX file's config read from `onnx_config` when given (the
    /// one place that tells weight formats apart: the CLI, the C ABI and `inspect` come here).
    /// A config for a safetensors file is refused: its config is in its own header.
    pub fn read_weights_with(
        path: &std::path::Path,
        onnx_config: Option<&std::path::Path>,
    ) -> Result<WeightFile> {
        let onnx = path
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("onnx"));
        if !onnx {
            if let Some(config) = onnx_config {
                return Err(Error::Options(format!(
                    "onnx-config {} is for .onnx weights; {} is read as safetensors, whose \
                     config is in its own header",
                    config.display(),
                    path.display()
                )));
            }
            return WeightFile::read_safetensors(path);
        }
        #[cfg(feature = "onnx")]
        return read_onnx(path, onnx_config);
        #[cfg(not(feature = "onnx"))]
        crate::error::require_file(path)?;
        #[cfg(not(feature = "onnx"))]
        Err(Error::Weights {
            path: path.to_path_buf(),
            problems: vec![
                "an ONNX file, and this build of raptr has no ONNX support (its `onnx` feature)"
                    .into(),
            ],
        })
    }

    fn build(
        cfg: Config,
        store: Store,
        path: &std::path::Path,
        (unmapped_initializers, exporter): (&[String], Option<&str>),
        opts: &LoadOptions,
    ) -> Result<Self> {
        opts.validate()?;
        let pool = match opts.threads {
            Some(n) => Some(Arc::new(
                rayon::ThreadPoolBuilder::new()
                    .num_threads(n)
                    .build()
                    .map_err(|e| Error::Options(format!("a pool of {n} threads: {e}")))?,
            )),
            None => None,
        };
        let kernels = store.kernels();
        let layers = on_pool(pool.as_deref(), || Layers::load(&cfg, &store))
            .map_err(crate::weights::in_weight_file(path))?;
        store.finish(path).map_err(|e| match e {
            Error::Weights { path, mut problems } => {
                if !unmapped_initializers.is_empty() {
                    problems.push(format!(
                        "initializers that map to no tensor: {}",
                        unmapped_initializers.join(", ")
                    ));
                }
                if let Some(exporter) = exporter {
                    problems.push(exported_by(exporter));
                }
                Error::Weights { path, problems }
            }
            other => other,
        })?;
        Ok(Self {
            config: cfg,
            kernels,
            pool,
            layers: Arc::new(layers),
        })
    }

    /// Reads a weight file (safetensors, or ONNX with the `onnx` feature; see
    /// [`Model::read_weights`]) and builds the model.
    pub fn load(path: impl AsRef<std::path::Path>) -> Result<Self> {
        Self::load_with(path, &LoadOptions::default())
    }

    /// [`Model::load`] with the given options.
    pub fn load_with(path: impl AsRef<std::path::Path>, opts: &LoadOptions) -> Result<Self> {
        opts.validate()?;
        Self::from_weights_with(Self::read_weights(path)?, opts)
    }

    /// The model's config.
    pub fn config(&self) -> &Config {
        &self.config
    }

    /// The kernel path the model runs.
    pub fn kernels(&self) -> KernelPath {
        self.kernels
    }

    /// Worker threads the model runs on: its own pool's, else rayon's global pool's.
    pub fn threads(&self) -> usize {
        self.pool
            .as_ref()
            .map_or_else(rayon::current_num_threads, |p| p.current_num_threads())
    }

    /// Runs `work` on the model's own pool, when it has one; else on the calling thread (on
    /// one of the global pool's, a batch-1 pass's memory would come from glibc's arenas of
    /// those threads: peak RSS 163 -> 180-240 MiB for hiber, no faster; a batch shared among
    /// the workers runs its samples there all the same). Work beside the model (the radar
    /// chain) runs here too, so that both share its threads.
    pub fn in_pool<T: Send>(&self, work: impl FnOnce() -> T + Send) -> T {
        match &self.pool {
            Some(pool) => pool.install(work),
            None => work(),
        }
    }

    /// Runs the model on preprocessed heatmaps `hor` `[B, T, D, W]` and `ver` `[B, T, D, H]`,
    /// with a fresh [`Workspace`]; [`Model::forward_in`] keeps one across passes.
    pub fn forward(&self, hor: &Tensor, ver: &Tensor) -> Result<ModelOutput> {
        self.forward_in(hor, ver, &mut Workspace::default())
    }

    /// [`Model::forward`] with the scratch memory of `workspace`, which keeps it for the next
    /// pass. A batch of at least as many samples as the model has workers is shared among them a
    /// sample at a time (each sample's parallel loops left to its worker, and to the others
    /// once idle), instead of every operation of the whole batch being shared out; either way
    /// a sample's results match it run alone (within 1e-6, `tests/parity.rs`).
    pub fn forward_in(
        &self,
        hor: &Tensor,
        ver: &Tensor,
        workspace: &mut Workspace,
    ) -> Result<ModelOutput> {
        let threads = self.threads();
        match (hor.dims(), ver.dims()) {
            ([b, ..], [v, ..]) if b == v && threads > 1 && *b >= threads => {
                self.forward_per_worker(hor, ver, threads, &mut workspace.parts)
            }
            _ => self.in_pool(|| self.run(hor, ver, &mut None, workspace)),
        }
    }

    /// A batch of at least `threads` samples shared among the model's `threads` workers: each
    /// runs its share of whole samples one by one, in a workspace of its own from `parts` (one
    /// sample's maps stay in a core's caches, where a batch's do not).
    fn forward_per_worker(
        &self,
        hor: &Tensor,
        ver: &Tensor,
        threads: usize,
        parts: &mut Vec<Workspace>,
    ) -> Result<ModelOutput> {
        // Checked whole, so that an error names the batch's shapes, not a sample's.
        let hor = self.check_input("hor", hor, self.config.hor_shape)?;
        let ver = self.check_input("ver", ver, self.config.ver_shape)?;
        let batch = hor.dim(0)?;
        let shares: Vec<std::ops::Range<usize>> = (0..threads)
            .map(|i| i * batch / threads..(i + 1) * batch / threads)
            .collect();
        parts.resize_with(threads, Workspace::default);
        let outputs: Vec<Vec<ModelOutput>> = self.in_pool(|| {
            shares
                .into_par_iter()
                .zip(parts.par_iter_mut())
                .map(|(share, part)| {
                    share
                        .map(|k| {
                            let sample = |x: &Tensor| x.narrow(0, k, 1);
                            self.run(&sample(&hor)?, &sample(&ver)?, &mut None, part)
                        })
                        .collect()
                })
                .collect::<Result<_>>()
        })?;
        let outputs: Vec<ModelOutput> = outputs.into_iter().flatten().collect();
        let joined = |field: fn(&ModelOutput) -> &Tensor| -> Result<Tensor> {
            let samples: Vec<&Tensor> = outputs.iter().map(field).collect();
            Ok(Tensor::cat(&samples, 0)?)
        };
        Ok(ModelOutput {
            joints: joined(|o| &o.joints)?,
            initial_joints: joined(|o| &o.initial_joints)?,
            scores: joined(|o| &o.scores)?,
        })
    }

    /// Like [`Model::forward`], also returning every intermediate result.
    pub fn forward_with_stages(&self, hor: &Tensor, ver: &Tensor) -> Result<(ModelOutput, Stages)> {
        let mut stages = Some(Stages::new());
        let workspace = &mut Workspace::default();
        let out = self.in_pool(|| self.run(hor, ver, &mut stages, workspace))?;
        Ok((out, stages.unwrap_or_default()))
    }

    fn check_input(&self, name: &str, x: &Tensor, shape: [usize; 2]) -> Result<Tensor> {
        let t = self.config.num_frames;
        match x.dims() {
            &[b, tt, rows, cols] if b > 0 && tt == t && [rows, cols] == shape => {
                Ok(x.to_dtype(DType::F32)?)
            }
            dims => Err(Error::Input(format!(
                "`{name}` has shape {dims:?}, expected [B, {t}, {}, {}]",
                shape[0], shape[1]
            ))),
        }
    }

    /// Stage 1: the backbone's three levels for each view, channels last: `[B, D_s, L_s, C_s]`
    /// (preprocessed, shape-checked inputs; one pass over both views when their maps have one
    /// shape).
    pub fn backbone_levels(&self, hor: &Tensor, ver: &Tensor) -> Result<[Vec<Tensor>; 2]> {
        self.backbone_levels_in(hor, ver, &mut Workspace::default())
    }

    /// [`Model::backbone_levels`] with the scratch memory of `workspace`.
    pub fn backbone_levels_in(
        &self,
        hor: &Tensor,
        ver: &Tensor,
        workspace: &mut Workspace,
    ) -> Result<[Vec<Tensor>; 2]> {
        let buffers = &mut workspace.backbone;
        let [h, v] = self.in_pool(|| self.backbone_both(hor, ver, buffers))?;
        let tensors = |levels: Vec<Level>| -> Result<Vec<Tensor>> {
            levels
                .into_iter()
                .map(|l| Ok(Tensor::from_vec(l.data, &l.dims, &Device::Cpu)?))
                .collect()
        };
        Ok([tensors(h)?, tensors(v)?])
    }

    fn backbone_both(
        &self,
        hor: &Tensor,
        ver: &Tensor,
        buffers: &mut MapBuffers,
    ) -> Result<[Vec<Level>; 2]> {
        let backbone = &self.layers.backbone;
        if hor.dims() != ver.dims() {
            return Ok([
                backbone.forward(hor, buffers)?,
                backbone.forward(ver, buffers)?,
            ]);
        }
        let b = hor.dim(0)?;
        let both = backbone.forward(&Tensor::cat(&[hor, ver], 0)?, buffers)?;
        let split = |start| both.iter().map(|l| l.samples(start, b)).collect();
        Ok([split(0), split(b)])
    }

    /// Stage 2: input projection and the cross-view encoder; returns the memory
    /// `[B, n_hor + n_ver, d]` of both views.
    pub fn encode(&self, levels: &[Vec<Tensor>; 2]) -> Result<Tensor> {
        self.encode_in(levels, &mut Workspace::default())
    }

    /// [`Model::encode`] with the scratch memory of `workspace`.
    pub fn encode_in(
        &self,
        levels: &[Vec<Tensor>; 2],
        workspace: &mut Workspace,
    ) -> Result<Tensor> {
        let host = |levels: &[Tensor]| -> Result<Vec<Level>> {
            levels
                .iter()
                .map(|t| {
                    let (b, rows, cols, c) = t.dims4()?;
                    Ok(Level {
                        data: values(t)?,
                        dims: [b, rows, cols, c],
                    })
                })
                .collect()
        };
        let levels = [host(&levels[0])?, host(&levels[1])?];
        let buffers = &mut workspace.encoder;
        let (memory, b) = self.in_pool(|| self.encode_recorded(&levels, None, buffers))?;
        let d = self.config.d_model;
        let n = memory.len() / (b * d).max(1);
        Ok(Tensor::from_vec(memory, (b, n, d), &Device::Cpu)?)
    }

    /// Stage 3: the pose decoder on the memory; returns `(joints [B, N, K, 3], score logits [B, N])`.
    pub fn decode_poses(&self, memory: &Tensor) -> Result<(Tensor, Tensor)> {
        let b = memory.dim(0)?;
        let memory = values(memory)?;
        let poses = self.in_pool(|| {
            self.layers
                .pose_decoder
                .forward((&memory, b), &self.layers.pseudo3d_sampler, |_| {})
        })?;
        let (n, k) = (self.config.num_queries, self.config.num_joints);
        Ok((
            Tensor::from_vec(poses.joints, (b, n, k, 3), &Device::Cpu)?,
            Tensor::from_vec(poses.score_logits, (b, n), &Device::Cpu)?,
        ))
    }

    /// Stage 4: the joint decoder refines `poses` `[B, N, K, 3]` against the memory.
    pub fn refine_joints(&self, poses: &Tensor, memory: &Tensor) -> Result<Tensor> {
        let (b, n, k, _) = poses.dims4()?;
        let (poses, memory) = (values(poses)?, values(memory)?);
        let joints = self.in_pool(|| {
            self.layers.joint_decoder.forward(
                (&poses, b, n),
                &memory,
                &self.layers.pseudo3d_sampler,
                |_| {},
            )
        })?;
        Ok(Tensor::from_vec(joints, (b, n, k, 3), &Device::Cpu)?)
    }

    /// Stage 2, each step's output given to `put` when there is one; the memory `[b,
    /// n_hor + n_ver, d]` and b.
    fn encode_recorded(
        &self,
        levels: &[Vec<Level>; 2],
        mut put: Option<StageRecorder>,
        buffers: &mut MapBuffers,
    ) -> Result<(Vec<f32>, usize)> {
        let recording = put.is_some();
        let mut put = |name: String, data: &[f32], dims: &[usize]| -> Result<()> {
            if let Some(put) = put.as_mut() {
                put(name, &Tensor::from_slice(data, dims, &Device::Cpu)?);
            }
            Ok(())
        };
        let d = self.config.d_model;
        let b = levels[0].first().map_or(0, |l| l.dims[0]);
        for (view, levels) in [("horizontal", &levels[0]), ("vertical", &levels[1])] {
            if let Some(l) = levels.iter().find(|l| l.dims[0] != b) {
                return Err(Error::Input(format!(
                    "encoder: a level of the {view} view holds {} samples, the horizontal \
                     view's first {b}",
                    l.dims[0]
                )));
            }
        }
        let mut tokens: Vec<Vec<f32>> = Vec::with_capacity(2);
        for ((view, geom), levels) in [("hor", &self.layers.hor), ("ver", &self.layers.ver)]
            .into_iter()
            .zip(levels)
        {
            let mut projected = Vec::with_capacity(levels.len());
            for (s, (level, proj)) in levels.iter().zip(&self.layers.input_proj).enumerate() {
                let p = proj.forward(level)?;
                if recording {
                    // Recorded channels first, as the reference's NCHW tensors.
                    let [lb, rows, cols, c] = level.dims;
                    put(
                        format!("backbone.{view}.{s}"),
                        &nchw(&level.data, level.dims),
                        &[lb, c, rows, cols],
                    )?;
                    put(
                        format!("proj.{view}.{s}"),
                        &nchw(&p, [lb, rows, cols, d]),
                        &[lb, d, rows, cols],
                    )?;
                }
                projected.push(p);
            }
            put(format!("pos.{view}"), &geom.pos, &[geom.pos.len() / d, d])?;
            // Each sample's tokens: its levels' one after the other.
            let mut x = Vec::with_capacity(projected.iter().map(Vec::len).sum());
            for i in 0..b {
                for p in &projected {
                    let per = p.len() / b.max(1);
                    x.extend_from_slice(&p[i * per..(i + 1) * per]);
                }
            }
            tokens.push(x);
        }
        let (n_hor, n_ver) = (
            tokens[0].len() / (b * d).max(1),
            tokens[1].len() / (b * d).max(1),
        );
        let mut record_error = Ok(());
        let memory = self.layers.encoder.forward(
            (&tokens[0], &tokens[1]),
            b,
            &self.layers.hor,
            &self.layers.ver,
            recording.then_some(&mut |i, h: &[f32], v: &[f32]| {
                let done = put(format!("enc.{i}.hor"), h, &[b, n_hor, d])
                    .and_then(|()| put(format!("enc.{i}.ver"), v, &[b, n_ver, d]));
                if record_error.is_ok() {
                    record_error = done;
                }
            }),
            buffers,
        )?;
        record_error?;
        Ok((memory, b))
    }

    fn run(
        &self,
        hor: &Tensor,
        ver: &Tensor,
        stages: &mut Option<Stages>,
        workspace: &mut Workspace,
    ) -> Result<ModelOutput> {
        let hor = self.check_input("hor", hor, self.config.hor_shape)?;
        let ver = self.check_input("ver", ver, self.config.ver_shape)?;
        if hor.dim(0)? != ver.dim(0)? {
            return Err(Error::Input(format!(
                "batch sizes differ: hor {}, ver {}",
                hor.dim(0)?,
                ver.dim(0)?
            )));
        }
        let recording = stages.is_some();
        let mut put = |name: String, t: &Tensor| {
            if let Some(st) = stages.as_mut() {
                st.insert(name, t.clone());
            }
        };
        let levels = self.backbone_both(&hor, &ver, &mut workspace.backbone)?;
        let (memory, b) = self.encode_recorded(
            &levels,
            recording.then_some(&mut put),
            &mut workspace.encoder,
        )?;
        // The decoders' outputs, recorded as tensors when asked for.
        let mut recorded: Vec<(String, Vec<f32>, Vec<usize>)> = Vec::new();
        let mut keep = |name: String, (data, dims): (&[f32], &[usize])| {
            if recording {
                recorded.push((name, data.to_vec(), dims.to_vec()));
            }
        };
        let sampler = &self.layers.pseudo3d_sampler;
        let poses = self
            .layers
            .pose_decoder
            .forward((&memory, b), sampler, |o: LayerOutput| {
                keep(
                    format!("pose.{}.ref", o.layer),
                    (o.reference.0, &o.reference.1),
                );
                if let Some((s, dims)) = o.score {
                    keep(format!("pose.{}.score", o.layer), (s, &dims));
                }
                if let Some((m, dims)) = o.mask_logits {
                    keep(format!("pose.{}.mask_logits", o.layer), (m, &dims));
                }
            })?;
        let (n, k) = (self.config.num_queries, self.config.num_joints);
        let joints = self.layers.joint_decoder.forward(
            (&poses.joints, b, n),
            &memory,
            sampler,
            |o: LayerOutput| {
                keep(
                    format!("joint.{}.joints", o.layer),
                    (o.reference.0, &o.reference.1),
                );
                if let Some((m, dims)) = o.mask_logits {
                    keep(format!("joint.{}.mask_logits", o.layer), (m, &dims));
                }
            },
        )?;
        let tensor = |data: Vec<f32>, dims: &[usize]| -> Result<Tensor> {
            Ok(Tensor::from_vec(data, dims, &Device::Cpu)?)
        };
        let scores: Vec<f32> = poses.score_logits.iter().map(|&x| sigmoid(x)).collect();
        let out = ModelOutput {
            joints: tensor(joints, &[b, n, k, 3])?,
            initial_joints: tensor(poses.joints, &[b, n, k, 3])?,
            scores: tensor(scores, &[b, n])?,
        };
        if let Some(st) = stages.as_mut() {
            for (name, data, dims) in recorded {
                st.insert(name, tensor(data, &dims)?);
            }
            st.insert("pose.ref0".into(), tensor(poses.reference0, &[b, n, k, 3])?);
            st.insert("scores".into(), out.scores.clone());
            st.insert("joints".into(), out.joints.clone());
            st.insert("initial_joints".into(), out.initial_joints.clone());
        }
        Ok(out)
    }
}

/// A `[b, rows, cols, c]` map's values in NCHW order.
fn nchw(data: &[f32], [b, rows, cols, c]: [usize; 4]) -> Vec<f32> {
    let mut out = Vec::with_capacity(data.len());
    for i in 0..b {
        for ch in 0..c {
            for r in 0..rows {
                for col in 0..cols {
                    out.push(data[((i * rows + r) * cols + col) * c + ch]);
                }
            }
        }
    }
    out
}
