//! The report (`poses.json` and its JSON-lines and CSV forms), written as samples come, and
//! atomic writing.
//!
//! The JSON schema of the report is `schema/poses.schema.json` in the repository.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::Context;
use raptr::config::{Config, ViewPreprocess};
use raptr::coords::Calibration;
use raptr::Pose;
use serde::Serialize;

use crate::args::{Format, Settings, WeightsInfo};

/// The poses of one input sample.
#[derive(Debug, Serialize)]
pub struct SampleResult {
    /// The input file.
    pub file: String,
    /// Index of the sample inside the file.
    pub index: usize,
    /// Poses above the threshold, highest score first.
    pub poses: Vec<Pose>,
}

/// What a run used: enough to reproduce it.
#[derive(Debug, Serialize)]
pub struct Header {
    pub raptr_version: &'static str,
    /// The kernel path that ran the model (`avx512`, `avx2`, `neon`, `portable`).
    pub kernels: String,
    pub weights: WeightsInfo,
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
            config: s.estimator.model().config().clone(),
            preprocess: s.estimator.preprocess().clone(),
            calibration: s.estimator.calibration().clone(),
            threshold: s.options.threshold,
            max_people: s.options.max_people,
        }
    }
}

/// Writes a report as its samples come: the header first, then each sample, so that memory
/// does not grow with the number of samples. JSON is `{header fields, "samples": [...]}` (the
/// schema's document), JSON lines `{"header": ...}` then one sample a line, CSV one row a joint.
pub struct ReportWriter<'a> {
    out: &'a mut dyn Write,
    format: Format,
    samples: usize,
}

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
                serde_json::to_writer(&mut *out, &serde_json::json!({ "header": header }))?;
                writeln!(out)?;
            }
            Format::Csv => writeln!(
                out,
                "file,index,pose,score,joint,world_x,world_y,world_z,radar_x,radar_y,radar_z,pixel_u,pixel_v"
            )?,
        }
        Ok(Self {
            out,
            format,
            samples: 0,
        })
    }

    /// Writes one sample.
    pub fn sample(&mut self, s: &SampleResult) -> anyhow::Result<()> {
        let out = &mut *self.out;
        match self.format {
            Format::Json => {
                let separator = if self.samples == 0 { "" } else { "," };
                let text = serde_json::to_string_pretty(s)?.replace('\n', "\n    ");
                write!(out, "{separator}\n    {text}")?;
            }
            Format::Jsonl => {
                serde_json::to_writer(&mut *out, s)?;
                writeln!(out)?;
            }
            Format::Csv => {
                for (p, pose) in s.poses.iter().enumerate() {
                    for j in &pose.joints {
                        let [wx, wy, wz] = j.world;
                        let [rx, ry, rz] = j.radar;
                        let (u, v) = j.pixel.map_or((String::new(), String::new()), |[u, v]| {
                            (u.to_string(), v.to_string())
                        });
                        writeln!(
                            out,
                            "{},{},{p},{},{},{wx},{wy},{wz},{rx},{ry},{rz},{u},{v}",
                            csv_field(&s.file),
                            s.index,
                            pose.score,
                            j.name
                        )?;
                    }
                }
            }
        }
        self.samples += 1;
        Ok(())
    }

    /// Closes the document.
    pub fn finish(self) -> anyhow::Result<()> {
        if self.format == Format::Json {
            let close = if self.samples == 0 { "]" } else { "\n  ]" };
            writeln!(self.out, "{close}\n}}")?;
        }
        Ok(())
    }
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
    let dir = match target.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    let mut tmp = tempfile::NamedTempFile::new_in(dir)
        .with_context(|| format!("cannot write into {}", dir.display()))?;
    let mut buf = std::io::BufWriter::new(tmp.as_file_mut());
    render(&mut buf).map_err(|e| name_output(e, path.display().to_string()))?;
    buf.flush()
        .with_context(|| format!("writing {}", path.display()))?;
    drop(buf);
    #[cfg(unix)]
    {
        // NamedTempFile is private (0600); a report is an ordinary file.
        use std::os::unix::fs::PermissionsExt;
        tmp.as_file()
            .set_permissions(std::fs::Permissions::from_mode(0o644))?;
    }
    tmp.persist(&target)
        .with_context(|| format!("cannot create {}", path.display()))?;
    Ok(())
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

fn is_broken_pipe(e: &anyhow::Error) -> bool {
    e.downcast_ref::<std::io::Error>()
        .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
        || e.downcast_ref::<serde_json::Error>()
            .and_then(|j| j.io_error_kind())
            == Some(std::io::ErrorKind::BrokenPipe)
}
