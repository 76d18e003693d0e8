//! Heatmap input files: `.npz` archives (stored or deflate) with the two views.
//!
//! Accepted keys: `hor` and `ver`, or MMVR's `hm_hori` and `hm_vert`. Each array is `[T, D, L]`
//! (one sample) or `[B, T, D, L]`, f32, f64 or f16, C order. Values are raw: the preprocessing of
//! the config (log, NaN fill, mean/std) is applied later, by the [`crate::Estimator`].
//!
//! [`HeatmapReader`] streams the samples batch by batch straight from the two archive entries
//! (decompressing as it goes), so memory follows the batch, not the file: any number of
//! samples can be read. [`read_npz`] reads a whole file at once.

use std::path::{Path, PathBuf};

use ndarray::Array4;

use crate::config::Config;
use crate::error::{Error, Result};
use crate::npy::{FloatStream, NpzFile};

/// Raw heatmaps of one input file: `hor` `[B, T, D, W]`, `ver` `[B, T, D, H]`.
#[derive(Clone, Debug, PartialEq)]
pub struct Heatmaps {
    /// Horizontal view.
    pub hor: Array4<f32>,
    /// Vertical view.
    pub ver: Array4<f32>,
}

impl Heatmaps {
    /// Number of samples.
    pub fn len(&self) -> usize {
        self.hor.shape()[0]
    }

    /// Whether there are no samples.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// The key pairs an input file may use, in order of preference.
pub const VIEW_KEYS: [(&str, &str); 2] = [("hor", "ver"), ("hm_hori", "hm_vert")];

/// Reads a whole `.npz` input file and checks both views against the model's config.
pub fn read_npz(path: impl AsRef<Path>, cfg: &Config) -> Result<Heatmaps> {
    let path = path.as_ref();
    let mut reader = HeatmapReader::open(path, cfg)?;
    let all = reader.len();
    Ok(reader
        .next_batch(all)?
        .expect("a reader holds at least one sample"))
}

/// The samples of an `.npz` input file, read batch by batch from the archive: both views'
/// headers are checked against the config when it is opened, and each batch decodes only its
/// own samples.
pub struct HeatmapReader {
    path: PathBuf,
    hor: ViewStream,
    ver: ViewStream,
    samples: usize,
    next: usize,
}

impl std::fmt::Debug for HeatmapReader {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "HeatmapReader({}, sample {} of {})",
            self.path.display(),
            self.next,
            self.samples
        )
    }
}

impl HeatmapReader {
    /// Opens `path` and checks both views (keys, shapes, dtypes, sizes) against `cfg`.
    pub fn open(path: impl AsRef<Path>, cfg: &Config) -> Result<Self> {
        let path = path.as_ref();
        let fail = |msg: String| Error::Input(format!("{}: {msg}", path.display()));
        let names = NpzFile::open(path)?.names();
        let mut pairs = VIEW_KEYS
            .iter()
            .filter(|(h, v)| names.iter().any(|n| n == h) && names.iter().any(|n| n == v));
        let Some(&(hk, vk)) = pairs.next() else {
            return Err(fail(format!(
                "no heatmap keys: expected `hor` and `ver`, or `hm_hori` and `hm_vert`; found {names:?}"
            )));
        };
        if let Some((other_h, other_v)) = pairs.next() {
            return Err(fail(format!(
                "holds both `{hk}`/`{vk}` and `{other_h}`/`{other_v}`: which pair to read is \
                 ambiguous (keep one pair in the file)"
            )));
        }
        let hor = ViewStream::open(path, hk, cfg.num_frames, cfg.hor_shape).map_err(&fail)?;
        let ver = ViewStream::open(path, vk, cfg.num_frames, cfg.ver_shape).map_err(&fail)?;
        if hor.samples != ver.samples {
            return Err(fail(format!(
                "`{hk}` has {} samples, `{vk}` has {}",
                hor.samples, ver.samples
            )));
        }
        Ok(Self {
            path: path.to_path_buf(),
            samples: hor.samples,
            hor,
            ver,
            next: 0,
        })
    }

    /// Number of samples in the file.
    pub fn len(&self) -> usize {
        self.samples
    }

    /// The archive keys the views are read from: `[horizontal, vertical]`.
    pub fn keys(&self) -> [&str; 2] {
        [&self.hor.key, &self.ver.key]
    }

    /// Whether the file holds no sample (never: opening refuses that).
    pub fn is_empty(&self) -> bool {
        self.samples == 0
    }

    /// The next (at most) `max` samples ([`check_batch_size`]), or `None` after the last.
    pub fn next_batch(&mut self, max: usize) -> Result<Option<Heatmaps>> {
        check_batch_size(max)?;
        let count = max.min(self.samples - self.next);
        if count == 0 {
            return Ok(None);
        }
        let fail = |msg: String| Error::Input(format!("{}: {msg}", self.path.display()));
        let hor = self.hor.read(count).map_err(fail)?;
        let ver = self.ver.read(count).map_err(fail)?;
        self.next += count;
        Ok(Some(Heatmaps { hor, ver }))
    }
}

/// One view's array, streamed sample by sample.
struct ViewStream {
    key: String,
    /// `[T, D, L]` of one sample.
    sample: [usize; 3],
    samples: usize,
    values: FloatStream,
}

impl ViewStream {
    /// Opens `key` of the archive at `path` and checks that it is `[T, D, L]` or `[B, T, D, L]`.
    fn open(
        path: &Path,
        key: &str,
        frames: usize,
        map: [usize; 2],
    ) -> std::result::Result<Self, String> {
        let expected = format!(
            "[{frames}, {}, {}] or [B, {frames}, {}, {}]",
            map[0], map[1], map[0], map[1]
        );
        let (shape, values) = FloatStream::open(path, key)?;
        let samples = match *shape.as_slice() {
            [t, d, l] if t == frames && [d, l] == map => 1,
            [b, t, d, l] if t == frames && [d, l] == map && b > 0 => b,
            [0, t, d, l] if t == frames && [d, l] == map => {
                return Err(format!(
                    "key `{key}` has shape {shape:?}: a batch of B = 0 samples (B must be at \
                     least 1)"
                ))
            }
            _ => {
                return Err(format!(
                    "key `{key}` has shape {shape:?}, expected {expected}"
                ))
            }
        };
        Ok(Self {
            key: key.to_string(),
            sample: [frames, map[0], map[1]],
            samples,
            values,
        })
    }

    /// The next `count` samples as `[count, T, D, L]`.
    fn read(&mut self, count: usize) -> std::result::Result<Array4<f32>, String> {
        let [t, d, l] = self.sample;
        let in_key = |e: String| format!("key `{}`: {e}", self.key);
        let data = self.values.read(count * t * d * l).map_err(in_key)?;
        Array4::from_shape_vec((count, t, d, l), data).map_err(|e| in_key(e.to_string()))
    }
}

/// `Ok` for a batch size of at least 1 (samples per forward pass, of a file or a dataset);
/// else [`Error::Options`] naming `batch_size`.
pub fn check_batch_size(n: usize) -> Result<()> {
    if n == 0 {
        return Err(Error::Options(format!("batch_size {n} must be at least 1")));
    }
    Ok(())
}
