//! The report (`poses.json` and its JSON-lines and CSV forms), written as samples come, and
//! atomic writing.
//!
//! The JSON schema of the report is `schema/poses.schema.json` in the repository.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::Context;
use raptr::config::{Config, ViewPreprocess};
use raptr::coords::Calibration;
use raptr::{Joint, Pose, SampleError, SampleOutcome};
use serde::Serialize;

use crate::args::{Format, InputInfo, Settings, WeightsInfo};

/// One input sample's entry: its poses, or its error (never both).
#[derive(Debug, Serialize)]
struct SampleEntry<'a> {
    /// The input file.
    file: &'a str,
    /// Index of the sample inside the file.
    index: usize,
    /// Poses above the threshold, highest score first.
    #[serde(skip_serializing_if = "Option::is_none")]
    poses: Option<&'a [Pose]>,
    /// Why the sample has no poses (with --skip-bad).
    #[serde(skip_serializing_if = "Option::is_none")]
    error: Option<&'a SampleError>,
}

/// How many samples a report holds, and how many of them failed.
#[derive(Debug, Default, Serialize)]
struct Summary {
    samples: usize,
    failed: usize,
}

/// What a run used: enough to reproduce it.
#[derive(Debug, Serialize)]
pub struct Header {
    pub raptr_version: &'static str,
    /// The kernel path that ran the model (`avx512`, `avx2`, `neon`, `portable`).
    pub kernels: String,
    pub weights: WeightsInfo,
    pub inputs: Vec<InputInfo>,
    pub config: Config,
    pub preprocess: ViewPreprocess,
    pub calibration: Calibration,
    pub threshold: f32,
    pub max_people: Option<usize>,
}

impl Header {
    /// What `s` runs with.
    pub fn new(s: &Settings) -> Self {
        Self {
            raptr_version: env!("CARGO_PKG_VERSION"),
            kernels: s.estimator.model().kernels().to_string(),
            weights: s.weights.clone(),
            inputs: s.input_infos.clone(),
            config: s.estimator.model().config().clone(),
            preprocess: s.estimator.preprocess().clone(),
            calibration: s.estimator.calibration().clone(),
            threshold: s.options.threshold,
            max_people: s.options.max_people,
        }
    }
}

/// Writes a report as its samples come: the header first, then each sample, so that memory
/// does not grow with the number of samples. JSON is `{header fields, "samples": [...],
/// "summary": {...}}` (the schema's document), JSON lines `{"header": ...}`, one sample a line,
/// then `{"summary": ...}`; CSV one row a joint, and one row for a failed sample.
pub struct ReportWriter<'a> {
    out: &'a mut dyn Write,
    format: Format,
    summary: Summary,
}

/// The CSV columns, in order.
const CSV_COLUMNS: &str = "file,index,pose,query,score,stage,joint,world_x,world_y,world_z,\
radar_x,radar_y,radar_z,normalized_x,normalized_y,normalized_z,pixel_u,pixel_v,error_kind,error";

impl<'a> ReportWriter<'a> {
    /// Writes the header (or the CSV column names).
    pub fn start(out: &'a mut dyn Write, format: Format, header: &Header) -> anyhow::Result<Self> {
        match format {
            Format::Json => {
                let head = serde_json::to_string_pretty(header)?;
                let open = head.strip_suffix("\n}").expect("a JSON object");
                write!(out, "{open},\n  \"samples\": [")?;
            }
            Format::Jsonl => {
                // Written directly, not through a JSON value (which would widen f32 to f64).
                writeln!(out, "{{\"header\":{}}}", serde_json::to_string(header)?)?;
            }
            Format::Csv => writeln!(out, "{CSV_COLUMNS}")?,
        }
        Ok(Self {
            out,
            format,
            summary: Summary::default(),
        })
    }

    /// Writes sample `index` of `file`: its poses or its error.
    pub fn sample(
        &mut self,
        file: &str,
        index: usize,
        outcome: &SampleOutcome,
    ) -> anyhow::Result<()> {
        let entry = SampleEntry {
            file,
            index,
            poses: outcome.as_deref().ok(),
            error: outcome.as_ref().err(),
        };
        let out = &mut *self.out;
        match self.format {
            Format::Json => {
                let separator = if self.summary.samples == 0 { "" } else { "," };
                let text = serde_json::to_string_pretty(&entry)?.replace('\n', "\n    ");
                write!(out, "{separator}\n    {text}")?;
            }
            Format::Jsonl => {
                serde_json::to_writer(&mut *out, &entry)?;
                writeln!(out)?;
            }
            Format::Csv => write_csv_rows(out, &entry)?,
        }
        self.summary.samples += 1;
        self.summary.failed += usize::from(outcome.is_err());
        Ok(())
    }

    /// Closes the document with its summary; returns how many samples failed.
    pub fn finish(self) -> anyhow::Result<usize> {
        let summary = serde_json::to_string(&self.summary)?;
        match self.format {
            Format::Json => {
                let close = if self.summary.samples == 0 {
                    "]"
                } else {
                    "\n  ]"
                };
                writeln!(self.out, "{close},\n  \"summary\": {summary}\n}}")?;
            }
            Format::Jsonl => writeln!(self.out, "{{\"summary\":{summary}}}")?,
            Format::Csv => {}
        }
        Ok(self.summary.failed)
    }
}

/// A sample's CSV rows: one a joint of every pose (its refined joints, then its initial ones
/// when asked for), one row with the error, or one row with empty pose columns for a sample
/// without poses.
fn write_csv_rows(out: &mut dyn Write, entry: &SampleEntry) -> std::io::Result<()> {
    let sample = format!("{},{}", csv_field(entry.file), entry.index);
    if let Some(e) = entry.error {
        let kind = serde_json::to_value(e.kind).expect("a kind serialises");
        let kind = kind.as_str().unwrap_or_default();
        let empty = ",".repeat(16);
        return writeln!(out, "{sample}{empty},{kind},{}", csv_field(&e.message));
    }
    if entry.poses.is_none_or(<[Pose]>::is_empty) {
        // Processed, nobody found: one row, so that it does not read as not processed.
        return writeln!(out, "{sample}{},,", ",".repeat(16));
    }
    for (p, pose) in entry.poses.unwrap_or_default().iter().enumerate() {
        let stages = [
            ("refined", Some(&pose.joints)),
            ("initial", pose.initial_joints.as_ref()),
        ];
        for (stage, joints) in stages {
            for j in joints.into_iter().flatten() {
                let pose_columns = format!("{p},{},{},{stage}", pose.query, pose.score);
                writeln!(out, "{sample},{pose_columns},{},,", joint_columns(j))?;
            }
        }
    }
    Ok(())
}

/// A joint's CSV columns from `joint` to `pixel_v`.
fn joint_columns(j: &Joint) -> String {
    let [wx, wy, wz] = j.world;
    let [rx, ry, rz] = j.radar;
    let [nx, ny, nz] = j.normalized;
    let (u, v) = j.pixel.map_or((String::new(), String::new()), |[u, v]| {
        (u.to_string(), v.to_string())
    });
    let name = csv_field(&j.name);
    format!("{name},{wx},{wy},{wz},{rx},{ry},{rz},{nx},{ny},{nz},{u},{v}")
}

/// Quotes a CSV field when it holds a comma, quote or newline.
fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

/// Writes what `render` produces to `path`:
/// - `-`: standard output (a closed pipe ends the output quietly);
/// - an existing file that is not a regular one (a device such as `/dev/null`, a FIFO): written
///   in place, as atomicity is impossible there (a failure says the output may be incomplete);
/// - a symbolic link: followed, and its target replaced as a regular file is;
/// - a directory: an error;
/// - a regular file, or a new one: through a temporary file in the same folder, renamed into
///   place only when complete, so that a failed run leaves nothing.
pub fn write_atomic(
    path: &Path,
    render: impl FnOnce(&mut dyn Write) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    if path == Path::new("-") {
        let stdout = std::io::stdout();
        let mut lock = stdout.lock();
        return match render(&mut lock).and_then(|_| Ok(lock.flush()?)) {
            Err(e) if is_broken_pipe(&e) => Ok(()),
            Err(e) => Err(name_output(e, "standard output".into())),
            ok => ok,
        };
    }
    let target = match destination(path)? {
        Destination::InPlace(target) => {
            let file = std::fs::OpenOptions::new()
                .write(true)
                .open(&target)
                .with_context(|| format!("cannot write to {}", path.display()))?;
            let mut buf = std::io::BufWriter::new(file);
            let what = || {
                format!(
                    "{} (written in place, not atomically: it may be incomplete)",
                    path.display()
                )
            };
            render(&mut buf).map_err(|e| name_output(e, what()))?;
            return buf.flush().with_context(|| format!("writing {}", what()));
        }
        Destination::Replace(target) => target,
    };
    replace_file(path, &target, |file| {
        let mut buf = std::io::BufWriter::new(file);
        render(&mut buf)?;
        Ok(buf.flush()?)
    })
}

/// Refuses an output that is one of the run's inputs (the same file, through links too), which
/// writing would destroy: `raptr-infer same.npz -o same.npz` left JSON where the heatmaps were.
/// `flag` names the output in the message; `-` (standard output) and new files pass.
/// The inputs that are `None` (an optional flag left out) are skipped.
pub fn refuse_input_as_output(
    flag: &str,
    output: &Path,
    inputs: &[Option<&Path>],
) -> Result<(), crate::Failure> {
    if output == Path::new("-") {
        return Ok(());
    }
    let Ok(out) = std::fs::metadata(output) else {
        return Ok(());
    };
    for input in inputs.iter().flatten() {
        if std::fs::metadata(input).is_ok_and(|i| same_file(&i, &out)) {
            return Err(crate::args::usage(format!(
                "{flag} {} is the input {}: writing it would destroy it",
                output.display(),
                input.display()
            )));
        }
    }
    Ok(())
}

/// Whether two files' metadata are of one file.
#[cfg(unix)]
fn same_file(a: &std::fs::Metadata, b: &std::fs::Metadata) -> bool {
    use std::os::unix::fs::MetadataExt;
    a.dev() == b.dev() && a.ino() == b.ino()
}

/// Whether two files' metadata are of one file (without inode numbers: same size and time).
#[cfg(not(unix))]
fn same_file(a: &std::fs::Metadata, b: &std::fs::Metadata) -> bool {
    a.len() == b.len() && a.modified().ok() == b.modified().ok()
}

/// Writes a file that must be a regular one (a seekable format such as `.npz`): through a
/// temporary file beside `path`'s final target, renamed into place only when complete.
#[cfg(feature = "radar")]
pub fn write_regular(
    path: &Path,
    render: impl FnOnce(&mut std::fs::File) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    match destination(path)? {
        Destination::Replace(target) => replace_file(path, &target, render),
        Destination::InPlace(_) => {
            anyhow::bail!("{} is not a regular file", path.display())
        }
    }
}

/// Renders into a temporary file in `target`'s folder and renames it over `target`; `path`
/// (what the user named) names the output in errors.
fn replace_file(
    path: &Path,
    target: &Path,
    render: impl FnOnce(&mut std::fs::File) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    let dir = match target.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    let mut tmp = tempfile::NamedTempFile::new_in(dir)
        .with_context(|| format!("cannot write into {}", dir.display()))?;
    let _pending = Pending::register(tmp.path());
    render(tmp.as_file_mut()).map_err(|e| name_output(e, path.display().to_string()))?;
    #[cfg(unix)]
    {
        // NamedTempFile is private (0600); a report is an ordinary file.
        use std::os::unix::fs::PermissionsExt;
        tmp.as_file()
            .set_permissions(std::fs::Permissions::from_mode(0o644))?;
    }
    tmp.persist(target)
        .with_context(|| format!("cannot create {}", path.display()))?;
    Ok(())
}

/// The temporary files being written, which a signal that ends the run removes.
static PENDING: std::sync::Mutex<Vec<PathBuf>> = std::sync::Mutex::new(Vec::new());

/// A temporary file in [`PENDING`] while it lives.
struct Pending(PathBuf);

impl Pending {
    fn register(path: &Path) -> Self {
        if let Ok(mut pending) = PENDING.lock() {
            pending.push(path.to_path_buf());
        }
        Pending(path.to_path_buf())
    }
}

impl Drop for Pending {
    fn drop(&mut self) {
        if let Ok(mut pending) = PENDING.lock() {
            pending.retain(|p| p != &self.0);
        }
    }
}

/// On SIGINT, SIGTERM or SIGHUP: removes every temporary output file, then exits with 130, so
/// that an interrupted run leaves nothing behind (a SIGKILL, which no process can catch, leaves
/// the hidden `.tmpXXXXXX` file beside the output).
pub fn remove_temporary_files_on_signals() -> anyhow::Result<()> {
    ctrlc::set_handler(|| {
        if let Ok(pending) = PENDING.lock() {
            for path in pending.iter() {
                let _ = std::fs::remove_file(path);
            }
        }
        let _ = writeln!(
            std::io::stderr(),
            "raptr-infer: interrupted; its unfinished output files are removed"
        );
        std::process::exit(130);
    })
    .context("installing the signal handler")
}

/// Where an output path's bytes go.
enum Destination {
    /// An existing file that is not a regular one: written where it is.
    InPlace(PathBuf),
    /// A regular file or a new one (the final target of any symbolic links): replaced.
    Replace(PathBuf),
}

/// Follows `path`'s symbolic links (at most 40, as Linux) to what it names.
fn destination(path: &Path) -> anyhow::Result<Destination> {
    let mut target = path.to_path_buf();
    for _ in 0..40 {
        match std::fs::symlink_metadata(&target) {
            Ok(m) if m.file_type().is_symlink() => {
                let link = std::fs::read_link(&target)
                    .with_context(|| format!("cannot read the link {}", target.display()))?;
                target = match target.parent() {
                    Some(dir) => dir.join(link),
                    None => link,
                };
            }
            Ok(m) if m.is_dir() => anyhow::bail!("{} is a directory", path.display()),
            Ok(m) if m.is_file() => return Ok(Destination::Replace(target)),
            Ok(_) => return Ok(Destination::InPlace(target)),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return Ok(Destination::Replace(target))
            }
            Err(e) => return Err(e).with_context(|| format!("cannot inspect {}", path.display())),
        }
    }
    anyhow::bail!("{}: too many levels of symbolic links", path.display())
}

/// An output error naming what was being written when it is an I/O error (a failed inference
/// keeps its own message).
fn name_output(e: anyhow::Error, what: String) -> anyhow::Error {
    let io = e.downcast_ref::<std::io::Error>().is_some()
        || e.downcast_ref::<serde_json::Error>()
            .is_some_and(|j| j.io_error_kind().is_some());
    if io {
        e.context(format!("writing {what}"))
    } else {
        e
    }
}

/// Whether `e`, or any of its causes, is a closed pipe: the reader went away (`| head`), which
/// ends the output quietly.
pub fn is_broken_pipe(e: &anyhow::Error) -> bool {
    e.chain().any(|cause| {
        cause
            .downcast_ref::<std::io::Error>()
            .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
            || cause
                .downcast_ref::<serde_json::Error>()
                .and_then(|j| j.io_error_kind())
                == Some(std::io::ErrorKind::BrokenPipe)
    })
}

/// The header and sample entries of a raptr-infer report, JSON (`{header fields...,
/// "samples": [...]}`) or JSON lines (a `{"header": ...}` line, then one sample a line).
pub fn report_samples(text: &str) -> Result<(serde_json::Value, Vec<serde_json::Value>), String> {
    if let Ok(json) = serde_json::from_str::<serde_json::Value>(text) {
        let samples = json["samples"]
            .as_array()
            .cloned()
            .ok_or("no `samples` array")?;
        return Ok((json, samples));
    }
    let mut lines = text.lines().filter(|l| !l.trim().is_empty());
    let first: serde_json::Value = serde_json::from_str(lines.next().unwrap_or(""))
        .map_err(|e| format!("neither a JSON report nor JSON lines: {e}"))?;
    let Some(header) = first.get("header").cloned() else {
        return Err("a JSON-lines report starts with its `header` line".into());
    };
    let mut samples = Vec::new();
    for (n, line) in lines.enumerate() {
        let value: serde_json::Value =
            serde_json::from_str(line).map_err(|e| format!("line {}: {e}", n + 2))?;
        if value.get("summary").is_none() {
            samples.push(value);
        }
    }
    Ok((header, samples))
}
