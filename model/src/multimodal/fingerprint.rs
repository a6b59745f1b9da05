//! [`ModelFingerprint`]: which LLM and which adapter weights produced a feature.

use std::fs::File;
use std::io::{BufReader, Read};
use std::path::Path;

use candle_core::quantized::gguf_file;

use crate::llm::LlmError;

/// FNV-1a, 64 bit: tiny, and stable across Rust versions and platforms (unlike `DefaultHasher`),
/// which a value published to other processes must be.
#[derive(Debug, Clone)]
pub struct Fnv64(u64);

impl Fnv64 {
    const OFFSET: u64 = 0xcbf2_9ce4_8422_2325;
    const PRIME: u64 = 0x0000_0100_0000_01b3;

    /// A hasher at the FNV-1a 64 offset basis (the hash of no bytes).
    pub fn new() -> Self {
        Self(Self::OFFSET)
    }

    /// Feeds `bytes`; the result depends on the concatenation of all writes only, not on how
    /// the bytes were split between calls.
    pub fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 ^= u64::from(b);
            self.0 = self.0.wrapping_mul(Self::PRIME);
        }
    }

    /// The hash of every byte written so far (the hasher can keep going).
    pub fn finish(&self) -> u64 {
        self.0
    }
}

impl Default for Fnv64 {
    fn default() -> Self {
        Self::new()
    }
}

/// Identifies the weights behind a feature.
///
/// `hash` covers the LLM file's size and its GGUF header (metadata and tensor table, everything
/// before the tensor data: hashing all of a large file at every start would cost seconds), then
/// every byte of the adapter checkpoint, or the seed of fresh adapters.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ModelFingerprint {
    /// FNV-1a 64 of the LLM file's size and header, then the adapter weights' identity.
    pub hash: u64,
    /// Short human-readable name: `<llm file stem>+<checkpoint file stem | fresh-SEED>`.
    pub name: String,
}

/// The part of the hash that comes from the LLM file: its size and its header bytes.
pub fn hash_llm_file(path: &Path, hash: &mut Fnv64) -> Result<(), LlmError> {
    let open = || File::open(path).map_err(|source| LlmError::Open { path: path.to_path_buf(), source });
    let size = open()?.metadata().map_err(|source| LlmError::Read { path: path.to_path_buf(), source })?.len();
    let content = gguf_file::Content::read(&mut BufReader::new(open()?))
        .map_err(|e| LlmError::InvalidGguf { path: path.to_path_buf(), reason: e.to_string() })?;
    let header_len = content.tensor_data_offset.min(size);
    let mut header = Vec::with_capacity(header_len as usize);
    open()?
        .take(header_len)
        .read_to_end(&mut header)
        .map_err(|source| LlmError::Read { path: path.to_path_buf(), source })?;
    hash.write(&size.to_le_bytes());
    hash.write(&header);
    Ok(())
}

/// File stem of `path`, or `?` when it has none.
pub fn stem(path: &Path) -> String {
    path.file_stem().map_or_else(|| "?".into(), |s| s.to_string_lossy().into_owned())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fnv_reference_values() {
        // Published FNV-1a 64 test vectors.
        let h = |s: &str| {
            let mut f = Fnv64::new();
            f.write(s.as_bytes());
            f.finish()
        };
        assert_eq!(h(""), 0xcbf2_9ce4_8422_2325);
        assert_eq!(h("a"), 0xaf63_dc4c_8601_ec8c);
        assert_eq!(h("foobar"), 0x8594_4171_f739_67e8);
    }
}
