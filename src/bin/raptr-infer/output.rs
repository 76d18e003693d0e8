//! Writing outputs safely: atomically (a failed or interrupted run leaves nothing), never over
//! an input, and quietly when the reader of standard output went away.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::Context;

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
) -> Result<(), crate::failure::Failure> {
    if output == Path::new("-") {
        return Ok(());
    }
    let Ok(out) = std::fs::metadata(output) else {
        return Ok(());
    };
    for input in inputs.iter().flatten() {
        if std::fs::metadata(input).is_ok_and(|i| same_file(&i, &out)) {
            return Err(crate::failure::usage(format!(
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
