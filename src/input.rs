//! Heatmap input files: `.npz` archives (stored or deflate) with the two views.
//!
//! Accepted keys: `hor` and `ver`, or MMVR's `hm_hori` and `hm_vert`. Each array is `[T, D, L]`
//! (one sample) or `[B, T, D, L]`, f32, f64 or f16, C order. Values are raw: the preprocessing of
//! the config (log, NaN fill, mean/std) is applied later, by the [`crate::Estimator`].
//!
//! [`HeatmapReader`] streams the samples batch by batch straight from the two archive entries
//! (decompressing as it goes), so memory follows the batch, not the file: any number of
//! samples can be read. [`read_npz`] reads a whole file at once.

use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use ndarray::Array4;
use npyz::npz::NpzArchive;
use npyz::{DType, NpyFile, NpyReader, TypeChar};

use crate::config::Config;
use crate::error::{require_file, Error, Result};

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

/// Refuse label and annotation arrays larger than this, read whole (heatmaps are streamed by
/// [`HeatmapReader`], with no such cap).
const MAX_ARRAY_BYTES: u64 = 2 << 30;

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
        require_file(path)?;
        let npz = NpzArchive::open(path)
            .map_err(|e| fail(format!("not a readable .npz (zip) file: {e}")))?;
        let names: Vec<String> = npz.array_names().map(str::to_string).collect();
        drop(npz);
        let Some((hk, vk)) = VIEW_KEYS
            .iter()
            .find(|(h, v)| names.iter().any(|n| n == h) && names.iter().any(|n| n == v))
        else {
            return Err(fail(format!(
                "no heatmap keys: expected `hor` and `ver`, or `hm_hori` and `hm_vert`; found {names:?}"
            )));
        };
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

    /// Whether the file holds no sample (never: opening refuses that).
    pub fn is_empty(&self) -> bool {
        self.samples == 0
    }

    /// The next (at most) `max` samples, or `None` after the last.
    pub fn next_batch(&mut self, max: usize) -> Result<Option<Heatmaps>> {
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

/// The array's values as f32, whatever their stored float type.
enum FloatStream {
    F16(NpyReader<half::f16, BufReader<EntryReader>>),
    F32(NpyReader<f32, BufReader<EntryReader>>),
    F64(NpyReader<f64, BufReader<EntryReader>>),
}

impl ViewStream {
    /// Opens `key` of the archive at `path` and checks that it is `[T, D, L]` or `[B, T, D, L]`
    /// floats in C order, with no more data claimed than the entry holds.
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
        let batch_of = |shape: &[usize]| match *shape {
            [t, d, l] if t == frames && [d, l] == map => Some(1),
            [b, t, d, l] if t == frames && [d, l] == map && b > 0 => Some(b),
            _ => None,
        };
        let entry = Entry::find(path, key).map_err(|e| format!("key `{key}`: {e}"))?;
        // The overflow check reads the header before npyz parses it (npyz would overflow).
        check_header_shape(&mut entry.open().map_err(|e| format!("key `{key}`: {e}"))?)
            .map_err(|e| format!("key `{key}`: {e}"))?;
        let reader = entry.open().map_err(|e| format!("key `{key}`: {e}"))?;
        let npy = NpyFile::new(BufReader::with_capacity(1 << 16, reader))
            .map_err(|e| format!("key `{key}`: not a readable array: {e}"))?;
        let shape: Vec<usize> = npy.shape().iter().map(|&d| d as usize).collect();
        let samples = batch_of(&shape)
            .ok_or_else(|| format!("key `{key}` has shape {shape:?}, expected {expected}"))?;
        let item = float_item(&npy, key, entry.size)?;
        let values = match item {
            2 => FloatStream::F16(npy.data().map_err(|e| e.to_string())?),
            4 => FloatStream::F32(npy.data().map_err(|e| e.to_string())?),
            _ => FloatStream::F64(npy.data().map_err(|e| e.to_string())?),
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
        let n = count * t * d * l;
        let truncated =
            |e: std::io::Error| format!("key `{}`: truncated or corrupt data: {e}", self.key);
        let data: std::io::Result<Vec<f32>> = match &mut self.values {
            FloatStream::F16(r) => r.take(n).map(|v| v.map(f32::from)).collect(),
            FloatStream::F32(r) => r.take(n).collect(),
            FloatStream::F64(r) => r.take(n).map(|v| v.map(|x| x as f32)).collect(),
        };
        let data = data.map_err(truncated)?;
        if data.len() != n {
            return Err(format!("key `{}`: the data ends early", self.key));
        }
        Array4::from_shape_vec((count, t, d, l), data)
            .map_err(|e| format!("key `{}`: {e}", self.key))
    }
}

/// The size in bytes of one value of a float array (2, 4 or 8), after checking its order and
/// that its data fits in `stored_size` bytes (what the archive entry holds).
fn float_item<R: Read>(
    npy: &NpyFile<R>,
    key: &str,
    stored_size: u64,
) -> std::result::Result<u64, String> {
    if npy.order() != npyz::Order::C {
        return Err(format!(
            "key `{key}` is in Fortran order; save it in C order"
        ));
    }
    let item = match npy.dtype() {
        DType::Plain(ts)
            if ts.type_char() == TypeChar::Float && [2, 4, 8].contains(&ts.size_field()) =>
        {
            ts.size_field()
        }
        other => {
            return Err(format!(
                "key `{key}` has dtype {}, expected f32, f64 or f16",
                other.descr()
            ))
        }
    };
    let bytes = npy
        .shape()
        .iter()
        .try_fold(item, |acc, &d| acc.checked_mul(d))
        .unwrap_or(u64::MAX);
    if bytes > stored_size {
        return Err(format!(
            "key `{key}` claims {bytes} bytes of data but the archive holds {stored_size}"
        ));
    }
    Ok(item)
}

/// Where an archive entry's data lies, and how to decode it.
struct Entry {
    path: PathBuf,
    deflated: bool,
    data_start: u64,
    compressed: u64,
    size: u64,
    crc32: u32,
}

impl Entry {
    /// The entry of array `key` (`key.npy`) in the zip archive at `path`.
    fn find(path: &Path, key: &str) -> std::result::Result<Self, String> {
        let file = File::open(path).map_err(|e| e.to_string())?;
        let mut zip = zip::ZipArchive::new(BufReader::new(file)).map_err(|e| e.to_string())?;
        let entry = zip
            .by_name(&npyz::npz::file_name_from_array_name(key))
            .map_err(|e| e.to_string())?;
        let deflated = match entry.compression() {
            zip::CompressionMethod::Stored => false,
            zip::CompressionMethod::Deflated => true,
            other => return Err(format!("compressed with {other}; use stored or deflate")),
        };
        Ok(Self {
            path: path.to_path_buf(),
            deflated,
            data_start: entry.data_start(),
            compressed: entry.compressed_size(),
            size: entry.size(),
            crc32: entry.crc32(),
        })
    }

    /// A reader of the entry's uncompressed bytes, with its own file handle.
    fn open(&self) -> std::io::Result<EntryReader> {
        let mut file = File::open(&self.path)?;
        file.seek(SeekFrom::Start(self.data_start))?;
        let raw = BufReader::new(file).take(self.compressed);
        let inner: Box<dyn Read + Send> = if self.deflated {
            Box::new(flate2::read::DeflateDecoder::new(raw))
        } else {
            Box::new(raw)
        };
        Ok(EntryReader {
            inner,
            crc: crc32fast::Hasher::new(),
            expected_crc: self.crc32,
            remaining: self.size,
        })
    }
}

/// An archive entry's bytes, checked against the entry's size and CRC-32 as they are read.
struct EntryReader {
    inner: Box<dyn Read + Send>,
    crc: crc32fast::Hasher,
    expected_crc: u32,
    remaining: u64,
}

impl Read for EntryReader {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        use std::io::{Error as IoError, ErrorKind};
        if self.remaining == 0 || buf.is_empty() {
            return Ok(0);
        }
        let want = buf
            .len()
            .min(self.remaining.try_into().unwrap_or(usize::MAX));
        let n = self.inner.read(&mut buf[..want])?;
        if n == 0 {
            return Err(IoError::new(
                ErrorKind::UnexpectedEof,
                "the archive entry ends before its stated size",
            ));
        }
        self.crc.update(&buf[..n]);
        self.remaining -= n as u64;
        if self.remaining == 0 && self.crc.clone().finalize() != self.expected_crc {
            return Err(IoError::new(
                ErrorKind::InvalidData,
                "the archive entry's CRC-32 does not match its data",
            ));
        }
        Ok(n)
    }
}

/// Reads the float array `key` (f16, f32 or f64, C order) as f32 after `check` accepts its
/// shape; refuses data larger than the archive holds (or than 2 GiB). Errors name the key.
pub(crate) fn read_float_array<R: Read + Seek>(
    npz: &mut NpzArchive<R>,
    key: &str,
    check: impl FnOnce(&[usize]) -> std::result::Result<(), String>,
) -> std::result::Result<(Vec<usize>, Vec<f32>), String> {
    let stored_size = {
        let mut entry = npz
            .zip_archive()
            .by_name(&npyz::npz::file_name_from_array_name(key))
            .map_err(|e| format!("key `{key}`: {e}"))?;
        check_header_shape(&mut entry).map_err(|e| format!("key `{key}`: {e}"))?;
        entry.size()
    };
    let npy = npz
        .by_name(key)
        .map_err(|e| format!("key `{key}`: not a readable array: {e}"))?
        .ok_or_else(|| format!("key `{key}` is missing"))?;
    decode_array(npy, stored_size, key, check)
}

/// Reads the `.npy` header at the start of `reader` and refuses a shape whose element count
/// overflows (npyz would overflow computing it). Anything else is left to npyz.
pub(crate) fn check_header_shape(reader: &mut impl Read) -> std::result::Result<(), String> {
    let mut head = [0u8; 12];
    if reader.read_exact(&mut head).is_err() || &head[..6] != b"\x93NUMPY" {
        return Ok(());
    }
    let (len, mut text) = match head[6] {
        1 => (
            u16::from_le_bytes([head[8], head[9]]) as usize,
            head[10..].to_vec(),
        ),
        _ => (
            u32::from_le_bytes([head[8], head[9], head[10], head[11]]) as usize,
            Vec::new(),
        ),
    };
    let mut rest = vec![0u8; len.min(1 << 16).saturating_sub(text.len())];
    if reader.read_exact(&mut rest).is_err() {
        return Ok(());
    }
    text.extend(rest);
    let text = String::from_utf8_lossy(&text);
    let Some(dims) = text
        .split("'shape':")
        .nth(1)
        .and_then(|t| t.split(')').next())
    else {
        return Ok(());
    };
    let mut count: u64 = 1;
    for d in dims
        .trim()
        .trim_start_matches('(')
        .split(',')
        .map(str::trim)
        .filter(|d| !d.is_empty())
    {
        let d: u64 = d
            .parse()
            .map_err(|_| format!("the header's shape ({dims}) is not a list of sizes"))?;
        count = count
            .checked_mul(d)
            .ok_or_else(|| format!("the header claims an impossible shape ({dims})"))?;
    }
    Ok(())
}

/// Decodes an opened float array after `check` accepts its shape, refusing data larger than
/// `stored_size` bytes (what the container holds) or than 2 GiB.
pub(crate) fn decode_array<R: Read>(
    npy: NpyFile<R>,
    stored_size: u64,
    key: &str,
    check: impl FnOnce(&[usize]) -> std::result::Result<(), String>,
) -> std::result::Result<(Vec<usize>, Vec<f32>), String> {
    let shape: Vec<usize> = npy.shape().iter().map(|&d| d as usize).collect();
    check(&shape).map_err(|e| format!("key `{key}` {e}"))?;
    let item = float_item(&npy, key, stored_size)?;
    let bytes = shape.iter().fold(item, |acc, &d| acc * d as u64);
    if bytes > MAX_ARRAY_BYTES {
        return Err(format!(
            "key `{key}` holds {bytes} bytes, more than the {MAX_ARRAY_BYTES} raptr reads whole"
        ));
    }
    let data = read_floats(npy, item)
        .map_err(|e| format!("key `{key}`: truncated or corrupt data: {e}"))?;
    Ok((shape, data))
}

fn read_floats<R: Read>(npy: NpyFile<R>, item: u64) -> std::io::Result<Vec<f32>> {
    Ok(match item {
        2 => npy
            .into_vec::<half::f16>()?
            .into_iter()
            .map(f32::from)
            .collect(),
        4 => npy.into_vec::<f32>()?,
        _ => npy
            .into_vec::<f64>()?
            .into_iter()
            .map(|x| x as f32)
            .collect(),
    })
}
