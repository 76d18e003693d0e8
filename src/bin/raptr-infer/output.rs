//! The report (`poses.json` and its JSON-lines and CSV forms) and atomic writing.
//!
//! The JSON schema of the report is `schema/poses.schema.json` in the repository.

use std::io::Write;
use std::path::Path;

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

/// The whole report.
#[derive(Debug, Serialize)]
pub struct Report {
    #[serde(flatten)]
    pub header: Header,
    pub samples: Vec<SampleResult>,
}

impl Report {
    pub fn new(s: &Settings, samples: Vec<SampleResult>) -> Self {
        let header = Header {
            raptr_version: env!("CARGO_PKG_VERSION"),
            kernels: s.estimator.model().kernels().to_string(),
            weights: s.weights.clone(),
            config: s.estimator.model().config().clone(),
            preprocess: s.estimator.preprocess().clone(),
            calibration: s.estimator.calibration().clone(),
            threshold: s.options.threshold,
            max_people: s.options.max_people,
        };
        Self { header, samples }
    }
}

fn render(report: &Report, format: Format, out: &mut dyn Write) -> anyhow::Result<()> {
    match format {
        Format::Json => {
            serde_json::to_writer_pretty(&mut *out, report)?;
            writeln!(out)?;
        }
        Format::Jsonl => {
            serde_json::to_writer(&mut *out, &serde_json::json!({"header": &report.header}))?;
            writeln!(out)?;
            for sample in &report.samples {
                serde_json::to_writer(&mut *out, sample)?;
                writeln!(out)?;
            }
        }
        Format::Csv => {
            writeln!(
                out,
                "file,index,pose,score,joint,world_x,world_y,world_z,radar_x,radar_y,radar_z,pixel_u,pixel_v"
            )?;
            for s in &report.samples {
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
    }
    Ok(())
}

/// Quotes a CSV field when it holds a comma, quote or newline.
fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

/// Writes the report to `path` (`-`: standard output) atomically: a failed run leaves no
/// partial file.
pub fn write(report: &Report, format: Format, path: &Path) -> anyhow::Result<()> {
    write_atomic(path, |out| render(report, format, out))
}

/// Writes what `render` produces to `path` (`-`: standard output) through a temporary file in
/// the same folder, renamed into place only when complete.
pub fn write_atomic(
    path: &Path,
    render: impl FnOnce(&mut dyn Write) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    if path == Path::new("-") {
        let stdout = std::io::stdout();
        let mut lock = stdout.lock();
        return match render(&mut lock).and_then(|_| Ok(lock.flush()?)) {
            Err(e) if is_broken_pipe(&e) => Ok(()),
            other => other,
        };
    }
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    let mut tmp = tempfile::NamedTempFile::new_in(dir)
        .with_context(|| format!("cannot write into {}", dir.display()))?;
    let mut buf = std::io::BufWriter::new(tmp.as_file_mut());
    render(&mut buf).with_context(|| format!("writing {}", path.display()))?;
    buf.flush()?;
    drop(buf);
    #[cfg(unix)]
    {
        // NamedTempFile is private (0600); a report is an ordinary file.
        use std::os::unix::fs::PermissionsExt;
        tmp.as_file()
            .set_permissions(std::fs::Permissions::from_mode(0o644))?;
    }
    tmp.persist(path)
        .with_context(|| format!("cannot create {}", path.display()))?;
    Ok(())
}

fn is_broken_pipe(e: &anyhow::Error) -> bool {
    e.downcast_ref::<std::io::Error>()
        .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
        || e.downcast_ref::<serde_json::Error>()
            .and_then(|j| j.io_error_kind())
            == Some(std::io::ErrorKind::BrokenPipe)
}
