//! Heatmap input files: `.npz` archives (stored or deflate) with the two views.
//!
//! Accepted keys: `hor` and `ver`, or MMVR's `hm_hori` and `hm_vert`. Each array is `[T, D, L]`
//! (one sample) or `[B, T, D, L]`, f32, f64 or f16, C order. Values are raw: the preprocessing of
//! the config (log, NaN fill, mean/std) is applied later, by the [`crate::Estimator`].

use std::io::{Read, Seek};
use std::path::Path;

use ndarray::Array4;
use npyz::npz::NpzArchive;
use npyz::{DType, NpyFile, TypeChar};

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

/// Refuse arrays larger than this (a hostile header could claim any size).
const MAX_ARRAY_BYTES: u64 = 2 << 30;

/// Reads an `.npz` input file and checks both views against the model's config.
pub fn read_npz(path: &Path, cfg: &Config) -> Result<Heatmaps> {
    let fail = |msg: String| Error::Input(format!("{}: {msg}", path.display()));
    require_file(path)?;
    let mut npz =
        NpzArchive::open(path).map_err(|e| fail(format!("not a readable .npz (zip) file: {e}")))?;
    let names: Vec<String> = npz.array_names().map(str::to_string).collect();
    let Some((hk, vk)) = VIEW_KEYS
        .iter()
        .find(|(h, v)| names.iter().any(|n| n == h) && names.iter().any(|n| n == v))
    else {
        return Err(fail(format!(
            "no heatmap keys: expected `hor` and `ver`, or `hm_hori` and `hm_vert`; found {names:?}"
        )));
    };
    let hor = read_view(&mut npz, hk, cfg.num_frames, cfg.hor_shape).map_err(&fail)?;
    let ver = read_view(&mut npz, vk, cfg.num_frames, cfg.ver_shape).map_err(&fail)?;
    if hor.shape()[0] != ver.shape()[0] {
        return Err(fail(format!(
            "`{hk}` has {} samples, `{vk}` has {}",
            hor.shape()[0],
            ver.shape()[0]
        )));
    }
    Ok(Heatmaps { hor, ver })
}

/// One view as `[B, T, D, L]` f32; the error text names the key and what was expected.
fn read_view<R: Read + Seek>(
    npz: &mut NpzArchive<R>,
    key: &str,
    frames: usize,
    map: [usize; 2],
) -> std::result::Result<Array4<f32>, String> {
    let expected = format!(
        "[{frames}, {}, {}] or [B, {frames}, {}, {}]",
        map[0], map[1], map[0], map[1]
    );
    let batch_of = |shape: &[usize]| match *shape {
        [t, d, l] if t == frames && [d, l] == map => Some(1),
        [b, t, d, l] if t == frames && [d, l] == map && b > 0 => Some(b),
        _ => None,
    };
    let (shape, data) = read_float_array(npz, key, |shape| match batch_of(shape) {
        Some(_) => Ok(()),
        None => Err(format!("has shape {shape:?}, expected {expected}")),
    })?;
    let batch = batch_of(&shape).expect("checked before reading");
    Array4::from_shape_vec((batch, frames, map[0], map[1]), data)
        .map_err(|e| format!("key `{key}`: {e}"))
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
    let bytes = shape
        .iter()
        .try_fold(item, |acc, &d| acc.checked_mul(d as u64))
        .unwrap_or(u64::MAX);
    if bytes > MAX_ARRAY_BYTES || bytes > stored_size {
        return Err(format!(
            "key `{key}` claims {bytes} bytes of data but the archive holds {stored_size}"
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
