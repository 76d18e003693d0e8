//! The command-line flags: clap's tree of every subcommand, and nothing else (what the flags
//! become is `load.rs`'s and each subcommand's).

use std::path::PathBuf;

use clap::{Args, Parser, Subcommand, ValueEnum};
#[cfg(feature = "radar")]
use raptr::radar::{live::ALIGN_TOLERANCE, udp::UDP_PACKET_BYTES};

/// Output formats.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Format {
    /// One JSON document: a header and every sample.
    Json,
    /// JSON lines: the header, then one line per sample.
    Jsonl,
    /// One row per joint of every reported pose.
    Csv,
}

/// Estimate 3D human poses from radar heatmaps with a RAPTR model.
///
/// Each INPUT is an .npz file with keys `hor` and `ver` (or MMVR's `hm_hori` and `hm_vert`),
/// each [T, D, L] for one sample or [B, T, D, L] for several, in f32, f64 or f16. Values are
/// raw radar power: the model's preprocessing (log, NaN fill, mean/std) is applied here.
///
/// Without --weights the bundled demo model is used: it was trained on synthetic scenes only
/// (`raptr-infer synth`), for demonstration, not for real radar data; export your trained model
/// with weights/export.py and pass it with --weights.
///
/// `raptr-infer synth` writes a labelled synthetic dataset, `raptr-infer eval` evaluates a model
/// (or saved predictions) on one, and `raptr-infer eval-merge` combines shard reports;
/// `raptr-infer heatmaps` turns raw radar captures into input heatmaps and
/// `raptr-infer simulate-raw` writes simulated captures; `raptr-infer render` draws a sample
/// with its poses.
#[derive(Debug, Parser)]
#[command(
    name = "raptr-infer",
    version,
    about,
    long_about,
    args_conflicts_with_subcommands = true,
    subcommand_negates_reqs = true
)]
pub struct Cli {
    /// A dataset command instead of inference.
    #[command(subcommand)]
    pub command: Option<Command>,
    /// Inference on heatmap files.
    #[command(flatten)]
    pub infer: InferArgs,
}

/// The dataset commands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Write a labelled synthetic dataset (raptr's layout) for demos and tests.
    Synth(SynthArgs),
    /// Evaluate a model, or saved predictions, on a dataset; prints the metrics table.
    Eval(EvalArgs),
    /// Combine shard reports of `eval --shard` into the report of the whole.
    EvalMerge(MergeArgs),
    /// Estimate poses of live frame pairs from standard input or a TCP connection, a JSON line
    /// per frame.
    Stream(StreamArgs),
    /// Show a weight file (safetensors or ONNX): its config, its tensors and, for ONNX, which
    /// initializer and transform gave each; exits 2 with every problem if it does not load.
    Inspect(InspectArgs),
    /// Turn raw radar captures (TI DCA1000) into the model's input heatmaps (.npz).
    #[cfg(feature = "radar")]
    Heatmaps(HeatmapsArgs),
    /// Write simulated raw captures (DCA1000 .bin) of moving point reflectors.
    #[cfg(feature = "radar")]
    SimulateRaw(SimulateRawArgs),
    /// Estimate poses of two live radars from their DCA1000 UDP packets (or a paced replay of
    /// captures), a JSON line per frame pair.
    #[cfg(feature = "radar")]
    Live(LiveArgs),
    /// Send two DCA1000 captures to two UDP addresses as the radars' DCA1000s would, at a real
    /// pace: a loopback sender for `live` or a gateway of your own.
    #[cfg(feature = "radar")]
    Send(SendArgs),
    /// Draw one sample: its heatmaps with the predicted (and labelled) skeletons, a 3D view and
    /// the camera's image plane, as PNG or SVG.
    #[cfg(feature = "render")]
    Render(RenderArgs),
}

/// Inference on heatmap files.
#[derive(Debug, Args)]
pub struct InferArgs {
    /// Input .npz files (one or more).
    #[arg(required = true, value_name = "INPUT")]
    pub inputs: Vec<PathBuf>,
    /// Where to write the poses; `-` for standard output.
    #[arg(short, long, value_name = "FILE", required = true)]
    pub output: Option<PathBuf>,
    /// Output format.
    #[arg(long, value_enum, default_value_t = Format::Json)]
    pub format: Format,
    /// Also report the pose decoder's joints, before the joint decoder's refinement.
    #[arg(long)]
    pub initial_poses: bool,
    /// The model and how to run it.
    #[command(flatten)]
    pub model: ModelArgs,
    /// Batches and failed samples.
    #[command(flatten)]
    pub batch: BatchArgs,
}

/// The model, its calibration and how to run it.
#[derive(Debug, Args)]
pub struct ModelArgs {
    /// Weight file: .safetensors, or .onnx (a torch.onnx export of the model); defaults to the
    /// bundled demo model.
    #[arg(long, value_name = "FILE")]
    pub weights: Option<PathBuf>,
    /// Config JSON for an .onnx weight file without `raptr_config` in its metadata (default: the
    /// metadata, else a .json next to the .onnx file).
    #[arg(long, value_name = "FILE", requires = "weights")]
    pub onnx_config: Option<PathBuf>,
    /// Calibration JSON (axis ranges, radar-to-world, camera); defaults to the bundled one.
    #[arg(long, value_name = "FILE")]
    pub calib: Option<PathBuf>,
    /// Preprocessing JSON ({"hor": {log, nan_fill, mean, std}, "ver": {...}}) replacing the
    /// model's, e.g. another recording day's statistics.
    #[arg(long, value_name = "FILE")]
    pub preprocess: Option<PathBuf>,
    /// Report poses whose confidence σ(score) is >= SCORE, within [0, 1].
    #[arg(
        long,
        default_value_t = 0.5,
        value_name = "SCORE",
        allow_negative_numbers = true
    )]
    pub threshold: f32,
    /// A sample fails when more than this fraction of a view's values is not finite after the
    /// log (NaN, infinity, a log of 0 or of a negative value), within [0, 1].
    #[arg(
        long,
        default_value_t = 0.5,
        value_name = "FRACTION",
        allow_negative_numbers = true
    )]
    pub max_non_finite: f64,
    /// Report at most this many poses per sample (highest scores first).
    #[arg(long, value_name = "N")]
    pub max_people: Option<usize>,
    /// Worker threads of the model's own pool, 1 to 1024 (default: rayon's global pool, all
    /// cores).
    #[arg(long, value_name = "N")]
    pub threads: Option<usize>,
    /// Kernel path: avx512, avx2, neon or portable (default: $RAPTR_KERNELS, else the fastest
    /// this CPU runs). A path this CPU cannot run is refused.
    #[arg(long, value_name = "PATH")]
    pub kernels: Option<String>,
    /// No progress bar.
    #[arg(short, long)]
    pub quiet: bool,
}

/// How a run over many samples goes: batches, and what a failed sample does.
#[derive(Debug, Args)]
pub struct BatchArgs {
    /// Report a failed sample (unreadable, non-finite) with its error and go on; without it the
    /// first failed sample stops the run (exit 2) and no output is written.
    #[arg(long)]
    pub skip_bad: bool,
    /// Samples per forward pass.
    #[arg(long, default_value_t = 8, value_name = "N")]
    pub batch_size: usize,
}

/// `synth`: a labelled synthetic dataset.
#[derive(Debug, Args)]
pub struct SynthArgs {
    /// Number of samples.
    #[arg(short = 'n', long, default_value_t = 64)]
    pub count: usize,
    /// Output folder (created; must not hold a dataset already).
    #[arg(short, long, value_name = "DIR")]
    pub output: PathBuf,
    /// Seed: the same seed gives the same dataset.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Most people per sample.
    #[arg(long, default_value_t = 3)]
    pub max_people: usize,
    /// Take map shapes and joints from this weight file (default: the bundled model).
    #[arg(long, value_name = "FILE")]
    pub weights: Option<PathBuf>,
    /// Calibration for the scene and labels (default: the bundled one).
    #[arg(long, value_name = "FILE")]
    pub calib: Option<PathBuf>,
}

/// `eval`: metrics on a dataset.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Dataset folder: raptr's layout (`dataset.json`, from `synth`), MMVR's
    /// (`P1|P2/dXsY/NNN/FFFFF_*.npz`) or HIBER's (`CATEGORY/{HORIZONTAL,VERTICAL}_HEATMAPS/...`).
    #[arg(value_name = "DATASET")]
    pub dataset: PathBuf,
    /// Evaluate these saved predictions instead of running a model: a raptr-infer report (JSON
    /// or JSON lines) for raptr's layout, or what `--save-predictions` wrote for any layout.
    #[arg(long, value_name = "FILE", conflicts_with = "save_predictions")]
    pub predictions: Option<PathBuf>,
    /// Also write every sample's poses (or error) as JSON lines, keyed by the sample's name
    /// relative to DATASET: `--predictions` scores them again without the model.
    #[arg(long, value_name = "FILE")]
    pub save_predictions: Option<PathBuf>,
    /// Evaluate only shard i of n (samples whose index is i modulo n), e.g. `--shard 0/4`.
    #[arg(long, value_name = "I/N")]
    pub shard: Option<String>,
    /// Write the JSON report here (sums and counts, mergeable with eval-merge).
    #[arg(short, long, value_name = "FILE")]
    pub output: Option<PathBuf>,
    /// Keep only the MMVR segments or HIBER sequences listed in this file (one path relative to
    /// DATASET per line; `#` starts a comment), e.g. an official split.
    #[arg(long, value_name = "FILE")]
    pub split: Option<PathBuf>,
    /// Also draw the per-joint MPJPE, the error against depth and the error's cumulative
    /// distribution into this folder (created), each as PNG and SVG.
    #[cfg(feature = "render")]
    #[arg(long, value_name = "DIR")]
    pub plots: Option<PathBuf>,
    /// The model and how to run it.
    #[command(flatten)]
    pub model: ModelArgs,
    /// Batches and failed samples.
    #[command(flatten)]
    pub batch: BatchArgs,
}

/// `eval-merge`: shard reports into one.
#[derive(Debug, Args)]
pub struct MergeArgs {
    /// Shard reports written by `eval --shard i/n -o FILE`.
    #[arg(required = true, value_name = "REPORT")]
    pub reports: Vec<PathBuf>,
    /// Write the merged JSON report here.
    #[arg(short, long, value_name = "FILE")]
    pub output: Option<PathBuf>,
    /// Merge an incomplete set of shards; the table then says "k of n shards".
    #[arg(long)]
    pub partial: bool,
}

/// `stream`: live frames in, poses out.
#[derive(Debug, Args)]
pub struct StreamArgs {
    /// Read frames from one TCP connection on this address, e.g. `127.0.0.1:7000` or
    /// `localhost:7000` (default: standard input); the lines go back on the connection.
    #[arg(long, value_name = "HOST:PORT")]
    pub listen: Option<String>,
    /// Allow a --listen address that is not loopback.
    #[arg(long, requires = "listen")]
    pub listen_any: bool,
    /// Give up when no byte arrives for this many seconds (TCP).
    #[arg(long, default_value_t = 10.0, value_name = "SECONDS")]
    pub read_timeout: f64,
    /// Infer the window of every frame, however far behind (for replaying a recording
    /// offline); without it, frames that queued up while the model ran are added to the window
    /// and only the newest is inferred.
    #[arg(long)]
    pub every_frame: bool,
    /// Where the lines go; `-` for standard output (default: standard output, or with --listen
    /// the connection).
    #[arg(short, long, value_name = "FILE")]
    pub output: Option<PathBuf>,
    /// The model and how to run it.
    #[command(flatten)]
    pub model: ModelArgs,
}

#[cfg(feature = "radar")]
/// How a capture file stores its frames.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum CaptureFormat {
    /// The DCA1000's `.bin` file: frames of int16 I/Q back to back.
    Bin,
    /// Raw UDP packets as the DCA1000 sends them (sequence number, byte count, data), back to back.
    Udp,
}

#[cfg(feature = "radar")]
/// `heatmaps`: raw captures of both radars to an `.npz` the main command reads.
#[derive(Debug, Args)]
pub struct HeatmapsArgs {
    /// The horizontal radar's capture (depth x lateral-x).
    #[arg(long, value_name = "FILE")]
    pub hor: PathBuf,
    /// The vertical radar's capture (depth x lateral-y).
    #[arg(long, value_name = "FILE")]
    pub ver: PathBuf,
    /// Radar description JSON (both radars, unless --ver-radar).
    #[arg(long, value_name = "FILE")]
    pub radar: PathBuf,
    /// The vertical radar's description, when it differs.
    #[arg(long, value_name = "FILE")]
    pub ver_radar: Option<PathBuf>,
    /// How the captures store their frames.
    #[arg(long, value_enum, default_value_t = CaptureFormat::Bin)]
    pub capture: CaptureFormat,
    /// Bytes of one UDP packet, header included (with --capture udp).
    #[arg(long, default_value_t = UDP_PACKET_BYTES, value_name = "N")]
    pub packet_bytes: usize,
    /// The grid: `mmvr` or `hiber` (default: the calibration's axes at the model's map shapes).
    #[arg(long, value_name = "NAME")]
    pub grid: Option<String>,
    /// Weight file whose map shapes and frame count the output takes (default: the bundled model).
    #[arg(long, value_name = "FILE")]
    pub weights: Option<PathBuf>,
    /// Calibration whose axes give the grid (default: the bundled one).
    #[arg(long, value_name = "FILE")]
    pub calib: Option<PathBuf>,
    /// Frames stacked into each sample (default: the model's T).
    #[arg(long, value_name = "T")]
    pub frames: Option<usize>,
    /// Output `.npz` (`hor` [B, T, D, W] and `ver` [B, T, D, H], raw power, one sample a frame).
    #[arg(short, long, value_name = "FILE")]
    pub output: PathBuf,
    /// Deflate the arrays (raw power barely compresses: about 15% smaller, many times slower).
    #[arg(long)]
    pub compress: bool,
}

#[cfg(feature = "radar")]
/// `live`: both radars' DCA1000 UDP packets in, a JSON line per frame pair out.
#[derive(Debug, Args)]
pub struct LiveArgs {
    /// The radars and their UDP addresses.
    #[command(flatten)]
    pub link: RadarLinkArgs,
    /// Allow addresses that are not loopback.
    #[arg(long)]
    pub listen_any: bool,
    /// Replay two DCA1000 captures (.bin) to the two addresses at --fps, through the same
    /// sockets, reassembly and pairing as live packets.
    #[arg(long, num_args = 2, value_names = ["HOR", "VER"])]
    pub replay: Option<Vec<PathBuf>>,
    /// The replay's frame rate.
    #[arg(long, default_value_t = 20.0, value_name = "FPS", requires = "replay")]
    pub fps: f64,
    /// Stop after this many frame pairs (default: when the replay ends, or never).
    #[arg(long, value_name = "N")]
    pub frames: Option<u64>,
    /// Stop when no frame pair arrives for this many seconds.
    #[arg(long, default_value_t = 10.0, value_name = "SECONDS")]
    pub idle_timeout: f64,
    /// The first pair's two frames must arrive within this many milliseconds of each other.
    #[arg(long, default_value_t = ALIGN_TOLERANCE.as_secs_f64() * 1e3, value_name = "MS")]
    pub align_tolerance: f64,
    /// The grid: `mmvr` or `hiber` (default: the calibration's axes at the model's map shapes).
    #[arg(long, value_name = "NAME")]
    pub grid: Option<String>,
    /// Infer the window of every frame pair, however far behind; without it, pairs that queued
    /// up while the model ran are added to the window and only the newest is inferred.
    #[arg(long)]
    pub every_frame: bool,
    /// Where the lines go; `-` for standard output (the default).
    #[arg(short, long, value_name = "FILE")]
    pub output: Option<PathBuf>,
    /// The model and how to run it.
    #[command(flatten)]
    pub model: ModelArgs,
}

#[cfg(feature = "radar")]
/// Two radars' descriptions and the UDP addresses their DCA1000s send to (`live`, `send`).
#[derive(Debug, Args)]
pub struct RadarLinkArgs {
    /// Radar description JSON (both radars, unless --ver-radar).
    #[arg(long, value_name = "FILE")]
    pub radar: PathBuf,
    /// The vertical radar's description, when it differs.
    #[arg(long, value_name = "FILE")]
    pub ver_radar: Option<PathBuf>,
    /// The address the horizontal radar's DCA1000 sends its data packets to.
    #[arg(long, default_value = "127.0.0.1:4098", value_name = "HOST:PORT")]
    pub hor_udp: String,
    /// The address the vertical radar's DCA1000 sends its data packets to.
    #[arg(long, default_value = "127.0.0.1:4099", value_name = "HOST:PORT")]
    pub ver_udp: String,
    /// Bytes of one UDP packet at most, header included.
    #[arg(long, default_value_t = UDP_PACKET_BYTES, value_name = "N")]
    pub packet_bytes: usize,
}

#[cfg(feature = "radar")]
/// `send`: two captures as DCA1000 UDP packets, paced.
#[derive(Debug, Args)]
pub struct SendArgs {
    /// The horizontal radar's capture (.bin).
    #[arg(value_name = "HOR.bin")]
    pub hor: PathBuf,
    /// The vertical radar's capture (.bin).
    #[arg(value_name = "VER.bin")]
    pub ver: PathBuf,
    /// The radars and their UDP addresses.
    #[command(flatten)]
    pub link: RadarLinkArgs,
    /// Allow addresses that are not loopback.
    #[arg(long)]
    pub remote: bool,
    /// Frame pairs per second.
    #[arg(long, default_value_t = 20.0, value_name = "FPS")]
    pub fps: f64,
    /// No summary line.
    #[arg(short, long)]
    pub quiet: bool,
}

#[cfg(feature = "radar")]
/// `simulate-raw`: DCA1000 captures of moving point reflectors.
#[derive(Debug, Args)]
pub struct SimulateRawArgs {
    /// Radar description JSON (both radars, unless --ver-radar).
    #[arg(long, value_name = "FILE")]
    pub radar: PathBuf,
    /// The vertical radar's description, when it differs.
    #[arg(long, value_name = "FILE")]
    pub ver_radar: Option<PathBuf>,
    /// Reflectors JSON: `[{"position": [x, y, z], "velocity": [vx, vy, vz], "amplitude": A}]`
    /// in metric radar coordinates (m, m/s, ADC counts).
    #[arg(
        long,
        value_name = "FILE",
        conflicts_with = "person",
        required_unless_present = "person"
    )]
    pub targets: Option<PathBuf>,
    /// Instead of --targets: one synthetic person of `raptr-infer synth` (scene SEED), its
    /// joints and bone middles walking towards the radar at 0.5 m/s.
    #[arg(long, value_name = "SEED")]
    pub person: Option<u64>,
    /// Frames to write.
    #[arg(long, default_value_t = 8)]
    pub frames: usize,
    /// Frames per second.
    #[arg(long, default_value_t = 15.0)]
    pub fps: f64,
    /// Standard deviation of the complex Gaussian noise per I and Q value, ADC counts.
    #[arg(long, default_value_t = 2.0, value_name = "COUNTS")]
    pub noise: f64,
    /// Seed of the noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output capture of the horizontal radar.
    #[arg(long, value_name = "FILE")]
    pub hor: PathBuf,
    /// Output capture of the vertical radar.
    #[arg(long, value_name = "FILE")]
    pub ver: PathBuf,
}

#[cfg(feature = "render")]
/// `render`: the figure of one sample.
#[derive(Debug, Args)]
pub struct RenderArgs {
    /// The input .npz the poses were estimated from.
    #[arg(value_name = "INPUT")]
    pub input: PathBuf,
    /// The poses: a raptr-infer report (--format json or jsonl) of INPUT, whose header gives
    /// the config and calibration. Without it, INPUT and its labels are drawn alone.
    #[arg(long, value_name = "FILE")]
    pub poses: Option<PathBuf>,
    /// Without --poses: the weight file whose config reads INPUT (default: the bundled model).
    #[arg(long, value_name = "FILE", conflicts_with = "poses")]
    pub weights: Option<PathBuf>,
    /// Without --poses: the calibration to draw with (default: the bundled one).
    #[arg(long, value_name = "FILE", conflicts_with = "poses")]
    pub calib: Option<PathBuf>,
    /// The figure: .png or .svg.
    #[arg(short, long, value_name = "FILE")]
    pub output: PathBuf,
    /// Which sample of INPUT to draw.
    #[arg(long, default_value_t = 0, value_name = "N")]
    pub sample: usize,
    /// Labels to draw: a sample of raptr's layout, or an MMVR frame (`FFFFF_radar.npz`, with
    /// its `_pose.npz` and `_bbox.npz` beside it). Default: INPUT's own labels, if it has any.
    #[arg(long, value_name = "FILE")]
    pub labels: Option<PathBuf>,
}

/// `inspect` options.
#[derive(Debug, Args)]
pub struct InspectArgs {
    /// A safetensors or ONNX weight file.
    #[arg(value_name = "WEIGHTS")]
    pub weights: PathBuf,
    /// The config JSON of an ONNX file without one in its metadata.
    #[arg(long, value_name = "FILE")]
    pub onnx_config: Option<PathBuf>,
}
