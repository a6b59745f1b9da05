//! Fixed-capacity UTF-8 text for messages that must not own heap memory.

use crate::error::{ProtocolError, Result};
use iceoryx2::prelude::ZeroCopySend;

/// UTF-8 text stored inline: `len` bytes of `bytes` are the text, the rest are zero.
#[repr(C)]
#[derive(Clone, Copy, PartialEq, Eq, ZeroCopySend, bincode::Encode, bincode::Decode)]
pub struct FixedText<const N: usize> {
    /// Number of text bytes (≤ N).
    pub len: u32,
    /// The text's bytes, zero past `len`.
    pub bytes: [u8; N],
}

impl<const N: usize> FixedText<N> {
    /// The empty text.
    pub const fn zeroed() -> Self {
        Self { len: 0, bytes: [0; N] }
    }

    /// Copies `s`; fails if it does not fit.
    pub fn new(s: &str, field: &'static str) -> Result<Self> {
        let mut t = Self::zeroed();
        t.set(s, field)?;
        Ok(t)
    }

    /// Copies as much of `s` as fits, cut at a character boundary.
    pub fn new_truncated(s: &str) -> Self {
        let mut end = s.len().min(N);
        while !s.is_char_boundary(end) {
            end -= 1;
        }
        let mut t = Self::zeroed();
        t.bytes[..end].copy_from_slice(&s.as_bytes()[..end]);
        t.len = end as u32;
        t
    }

    /// Replaces the text; fails (leaving it unchanged) if `s` does not fit.
    pub fn set(&mut self, s: &str, field: &'static str) -> Result<()> {
        if s.len() > N {
            return Err(ProtocolError::TextTooLong { field, len: s.len(), capacity: N });
        }
        self.bytes = [0; N];
        self.bytes[..s.len()].copy_from_slice(s.as_bytes());
        self.len = s.len() as u32;
        Ok(())
    }

    /// `N`, the most bytes it holds.
    pub const fn capacity(&self) -> usize {
        N
    }

    /// Whether the text has no bytes.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The text, checked: the length fits and the bytes are UTF-8.
    pub fn as_str(&self, field: &'static str) -> Result<&str> {
        let len = self.len as usize;
        if len > N {
            return Err(ProtocolError::InvalidCount { field, value: self.len as u64, max: N as u64 });
        }
        std::str::from_utf8(&self.bytes[..len])
            .map_err(|e| ProtocolError::InvalidUtf8 { field, valid_up_to: e.valid_up_to() })
    }

    /// Length and UTF-8 checks, plus zero padding after the text.
    pub fn validate(&self, field: &'static str) -> Result<()> {
        self.as_str(field)?;
        if self.bytes[self.len as usize..].iter().any(|&b| b != 0) {
            return Err(ProtocolError::PaddingNotZero { field: field.to_string() });
        }
        Ok(())
    }
}

impl<const N: usize> core::fmt::Debug for FixedText<N> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self.as_str("text") {
            Ok(s) => write!(f, "{s:?}"),
            Err(_) => write!(f, "<invalid text, len {}>", self.len),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn set_get_and_reject() {
        let t = FixedText::<8>::new("héllo", "t").unwrap();
        assert_eq!(t.as_str("t").unwrap(), "héllo");
        t.validate("t").unwrap();
        assert!(matches!(FixedText::<4>::new("héllo", "t"), Err(ProtocolError::TextTooLong { len: 6, .. })));
        // 'é' is two bytes: truncating at 2 bytes must not split it.
        let cut = FixedText::<2>::new_truncated("hé");
        assert_eq!(cut.as_str("t").unwrap(), "h");
        let mut bad = t;
        bad.bytes[1] = 0xff;
        assert!(matches!(bad.validate("t"), Err(ProtocolError::InvalidUtf8 { valid_up_to: 1, .. })));
        let mut long = t;
        long.len = 9;
        assert!(matches!(long.validate("t"), Err(ProtocolError::InvalidCount { .. })));
        let mut dirty = t;
        dirty.bytes[7] = b'x';
        assert!(matches!(dirty.validate("t"), Err(ProtocolError::PaddingNotZero { .. })));
    }
}
