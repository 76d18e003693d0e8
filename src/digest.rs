//! SHA-256 digests, in lowercase hexadecimal: of bytes, and of files read in blocks (several
//! files as one stream, as a dataset sample read from several files is digested).

use std::io::Read;
use std::path::Path;

use sha2::{Digest, Sha256};

use crate::error::{Error, Result};

/// Bytes (a digest) as lowercase hexadecimal.
pub fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// SHA-256 of `bytes`.
pub fn sha256(bytes: &[u8]) -> String {
    hex(&Sha256::digest(bytes))
}

/// SHA-256 of the files' bytes, one after another (of one file: that file's SHA-256).
pub fn files_sha256<P: AsRef<Path>>(paths: &[P]) -> Result<String> {
    let mut digest = Sha256::new();
    let mut block = vec![0u8; 1 << 16];
    for path in paths {
        let path = path.as_ref();
        let io = |source| Error::Io {
            path: path.to_path_buf(),
            source,
        };
        let mut file = std::fs::File::open(path).map_err(io)?;
        loop {
            match file.read(&mut block).map_err(io)? {
                0 => break,
                n => digest.update(&block[..n]),
            }
        }
    }
    Ok(hex(&digest.finalize()))
}

/// SHA-256 of one file's bytes.
pub fn file_sha256(path: &Path) -> Result<String> {
    files_sha256(&[path])
}
