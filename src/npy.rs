//! NumPy arrays, the one place raptr reads and writes them: `.npy` files and `.npz` archives
//! (stored or deflate) of float arrays (f16, f32 or f64, C order), read as f32.
//!
//! Reading never trusts a header: a shape whose element count overflows, data larger than the
//! archive entry or file holds, and (for arrays read whole) more than [`MAX_ARRAY_BYTES`] are
//! refused before anything of that size is allocated. Entries streamed (heatmaps) are
//! checked against their size and CRC-32 as they are read.

use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use npyz::npz::NpzArchive;
use npyz::{DType, NpyFile, NpyReader, TypeChar, WriterBuilder};

use crate::error::{require_file, Error, Result};

/// The most bytes of one array read whole (heatmaps are streamed, with no
/// such cap).
pub const MAX_ARRAY_BYTES: u64 = 2 << 30;

/// A `.npz` archive opened for reading whole float arrays.
pub struct NpzFile {
    path: PathBuf,
    archive: NpzArchive<BufReader<File>>,
}

impl std::fmt::Debug for NpzFile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "NpzFile({})", self.path.display())
    }
}

impl NpzFile {
    /// Opens the archive at `path`.
    pub fn open(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        require_file(path)?;
        let archive = NpzArchive::open(path).map_err(|e| {
            Error::Input(format!(
                "{}: not a readable .npz (zip) file: {e}",
                path.display()
            ))
        })?;
        Ok(Self {
            path: path.to_path_buf(),
            archive,
        })
    }

    /// The archive's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The names of the arrays in the archive.
    pub fn names(&self) -> Vec<String> {
        self.archive.array_names().map(str::to_string).collect()
    }

    /// Whether the archive holds array `key`.
    pub fn has(&self, key: &str) -> bool {
        self.archive.array_names().any(|n| n == key)
    }

    /// Reads array `key` as f32 after `check` accepts its shape (its message follows the key's
    /// name). Errors name the file and the key.
    pub fn read(
        &mut self,
        key: &str,
        check: impl FnOnce(&[usize]) -> std::result::Result<(), String>,
    ) -> Result<(Vec<usize>, Vec<f32>)> {
        self.read_entry(key, check)
            .map_err(|m| Error::Input(format!("{}: {m}", self.path.display())))
    }

    fn read_entry(
        &mut self,
        key: &str,
        check: impl FnOnce(&[usize]) -> std::result::Result<(), String>,
    ) -> std::result::Result<(Vec<usize>, Vec<f32>), String> {
        let stored_size = {
            let mut entry = self
                .archive
                .zip_archive()
                .by_name(&npyz::npz::file_name_from_array_name(key))
                .map_err(|e| format!("key `{key}`: {e}"))?;
            check_header_shape(&mut entry).map_err(|e| format!("key `{key}`: {e}"))?;
            entry.size()
        };
        let npy = self
            .archive
            .by_name(key)
            .map_err(|e| format!("key `{key}`: not a readable array: {e}"))?
            .ok_or_else(|| format!("key `{key}` is missing"))?;
        decode_whole(npy, stored_size, key, check)
    }
}

/// Reads a standalone `.npy` float array as f32, refusing data larger than the file.
pub fn read_npy(path: impl AsRef<Path>) -> Result<(Vec<usize>, Vec<f32>)> {
    let path = path.as_ref();
    require_file(path)?;
    let fail = |m: String| Error::Input(format!("{}: {m}", path.display()));
    let open = || {
        File::open(path).map_err(|source| Error::Io {
            path: path.to_path_buf(),
            source,
        })
    };
    let size = open()?.metadata().map(|m| m.len()).unwrap_or(0);
    check_header_shape(&mut open()?).map_err(fail)?;
    let npy = NpyFile::new(BufReader::new(open()?))
        .map_err(|e| fail(format!("not a readable .npy: {e}")))?;
    decode_whole(npy, size, "array", |_| Ok(())).map_err(fail)
}

/// A float array of a `.npz` archive, decoded value by value straight from the archive entry
/// (decompressing as it goes), with its own file handle.
pub(crate) struct FloatStream {
    values: FloatValues,
}

/// The array's values, whatever their stored float type.
enum FloatValues {
    F16(NpyReader<half::f16, BufReader<EntryReader>>),
    F32(NpyReader<f32, BufReader<EntryReader>>),
    F64(NpyReader<f64, BufReader<EntryReader>>),
}

impl FloatStream {
    /// Opens array `key` of the archive at `path`: its shape and a stream of its values, after
    /// checking that it is floats in C order with no more data claimed than the entry holds.
    /// Errors name the key.
    pub(crate) fn open(path: &Path, key: &str) -> std::result::Result<(Vec<usize>, Self), String> {
        let in_key = |e: String| format!("key `{key}`: {e}");
        let entry = Entry::find(path, key).map_err(in_key)?;
        // The overflow check reads the header before npyz parses it (npyz would overflow).
        check_header_shape(&mut entry.open().map_err(|e| in_key(e.to_string()))?)
            .map_err(in_key)?;
        let reader = entry.open().map_err(|e| in_key(e.to_string()))?;
        let npy = NpyFile::new(BufReader::with_capacity(1 << 16, reader))
            .map_err(|e| in_key(format!("not a readable array: {e}")))?;
        let shape: Vec<usize> = npy.shape().iter().map(|&d| d as usize).collect();
        let values = match float_item(&npy, key, entry.size)? {
            2 => FloatValues::F16(npy.data().map_err(|e| e.to_string())?),
            4 => FloatValues::F32(npy.data().map_err(|e| e.to_string())?),
            _ => FloatValues::F64(npy.data().map_err(|e| e.to_string())?),
        };
        Ok((shape, Self { values }))
    }

    /// The next `count` values as f32; fewer values left, or corrupt data, is an error.
    pub(crate) fn read(&mut self, count: usize) -> std::result::Result<Vec<f32>, String> {
        let data: std::io::Result<Vec<f32>> = match &mut self.values {
            FloatValues::F16(r) => r.take(count).map(|v| v.map(f32::from)).collect(),
            FloatValues::F32(r) => r.take(count).collect(),
            FloatValues::F64(r) => r.take(count).map(|v| v.map(|x| x as f32)).collect(),
        };
        let data = data.map_err(|e| format!("truncated or corrupt data: {e}"))?;
        if data.len() != count {
            return Err("the data ends early".into());
        }
        Ok(data)
    }
}

/// Writes f32 arrays into a `.npz` archive, deflated, with a fixed timestamp so that the same
/// arrays give the same bytes.
pub struct NpzWriter<W: Write + Seek> {
    npz: npyz::npz::NpzWriter<W>,
    compression: zip::CompressionMethod,
}

impl<W: Write + Seek> std::fmt::Debug for NpzWriter<W> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("NpzWriter")
    }
}

impl NpzWriter<BufWriter<File>> {
    /// Creates (or truncates) the archive at `path`.
    pub fn create(path: impl AsRef<Path>) -> std::io::Result<Self> {
        Ok(Self::new(BufWriter::new(File::create(path)?)))
    }
}

impl<W: Write + Seek> NpzWriter<W> {
    /// An archive written to `writer`, each array deflated (as `numpy.savez_compressed`).
    pub fn new(writer: W) -> Self {
        Self {
            npz: npyz::npz::NpzWriter::new(writer),
            compression: zip::CompressionMethod::Deflated,
        }
    }

    /// An archive written to `writer`, each array stored as it is (as `numpy.savez`): for
    /// arrays that barely compress, such as raw radar power.
    pub fn stored(writer: W) -> Self {
        Self {
            compression: zip::CompressionMethod::Stored,
            ..Self::new(writer)
        }
    }

    /// Adds array `name` of `shape`, its values in C order.
    pub fn put(
        &mut self,
        name: &str,
        shape: &[usize],
        values: impl IntoIterator<Item = f32>,
    ) -> std::io::Result<()> {
        // An entry of 4 GiB or more needs ZIP64 (numpy reads it).
        let bytes = shape.iter().product::<usize>().saturating_mul(4);
        let options = zip::write::FileOptions::default()
            .compression_method(self.compression)
            .large_file(bytes >= u32::MAX as usize - 4096)
            .last_modified_time(zip::DateTime::default());
        let shape: Vec<u64> = shape.iter().map(|&d| d as u64).collect();
        let zip = self.npz.zip_writer();
        zip.start_file(npyz::npz::file_name_from_array_name(name), options)?;
        // Values reach the archive in blocks, not one 4-byte write (and checksum) each.
        let mut block = BufWriter::with_capacity(1 << 16, zip);
        let mut writer = npyz::WriteOptions::<f32>::new()
            .default_dtype()
            .shape(&shape)
            .writer(&mut block)
            .begin_nd()?;
        writer.extend(values)?;
        writer.finish()?;
        block.flush()
    }

    /// Writes the archive's directory and flushes; returns the writer.
    pub fn finish(mut self) -> std::io::Result<W> {
        let mut writer = self.npz.zip_writer().finish()?;
        writer.flush()?;
        Ok(writer)
    }
}

/// The size in bytes of one value of a float array (2, 4 or 8), after checking its order and
/// that its data fits in `stored_size` bytes (what the archive entry or file holds).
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

/// Decodes an opened float array whole after `check` accepts its shape, refusing data larger
/// than `stored_size` bytes (what the container holds) or than [`MAX_ARRAY_BYTES`].
fn decode_whole<R: Read>(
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
    let data = match item {
        2 => npy
            .into_vec::<half::f16>()
            .map(|v| v.into_iter().map(f32::from).collect()),
        4 => npy.into_vec::<f32>(),
        _ => npy
            .into_vec::<f64>()
            .map(|v| v.into_iter().map(|x| x as f32).collect()),
    }
    .map_err(|e| format!("key `{key}`: truncated or corrupt data: {e}"))?;
    Ok((shape, data))
}

/// Reads the `.npy` header at the start of `reader` and refuses a shape whose element count
/// overflows (npyz would overflow computing it). Anything else is left to npyz.
fn check_header_shape(reader: &mut impl Read) -> std::result::Result<(), String> {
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
