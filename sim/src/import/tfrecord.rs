//! TFRecord framing with CRC-32C checks.
//!
//! A TFRecord file is a sequence of records, each laid out as
//! `u64 length (LE) | u32 masked CRC-32C of the 8 length bytes | length bytes of data |
//! u32 masked CRC-32C of the data`. Both checksums are verified; a file whose last record is cut
//! short or whose bytes were altered is rejected with the byte offset of the bad record.

/// Bytes of the length field.
const LENGTH_BYTES: usize = 8;
/// Bytes of each checksum field.
const CRC_BYTES: usize = 4;
/// Reflected CRC-32C (Castagnoli) polynomial.
const CASTAGNOLI_REFLECTED: u32 = 0x82F6_3B78;
/// Constant TensorFlow adds after rotating a CRC ("masking"), so that a CRC of data that itself
/// contains CRCs does not look trivially structured.
const MASK_DELTA: u32 = 0xA282_EAD8;

/// A TFRecord stream that is not well formed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum TfRecordError {
    /// Fewer than the 12 header bytes (length and its CRC) remain where a record starts.
    #[error("record {index} at byte {offset}: header cut short ({available} of 12 bytes)")]
    TruncatedHeader {
        /// Index of the record (from 0).
        index: usize,
        /// Byte offset where the record starts.
        offset: usize,
        /// Bytes left in the stream.
        available: usize,
    },
    /// The masked CRC-32C of the length field does not match the stored one.
    #[error(
        "record {index} at byte {offset}: length checksum mismatch (stored {stored:#010x}, computed {computed:#010x})"
    )]
    LengthCrc {
        /// Index of the record (from 0).
        index: usize,
        /// Byte offset where the record starts.
        offset: usize,
        /// Masked CRC read from the file.
        stored: u32,
        /// Masked CRC of the length bytes as read.
        computed: u32,
    },
    /// The payload and its trailing CRC do not fit in what is left of the stream.
    #[error("record {index} at byte {offset}: length {length} exceeds the {available} bytes left")]
    TruncatedData {
        /// Index of the record (from 0).
        index: usize,
        /// Byte offset where the record starts.
        offset: usize,
        /// Payload length from the header (bytes).
        length: u64,
        /// Bytes left after the header, for payload and CRC together.
        available: usize,
    },
    /// The masked CRC-32C of the payload does not match the stored one.
    #[error(
        "record {index} at byte {offset}: data checksum mismatch (stored {stored:#010x}, computed {computed:#010x})"
    )]
    DataCrc {
        /// Index of the record (from 0).
        index: usize,
        /// Byte offset where the record starts.
        offset: usize,
        /// Masked CRC read from the file.
        stored: u32,
        /// Masked CRC of the payload as read.
        computed: u32,
    },
}

/// The 256-entry lookup table of the reflected CRC-32C, built at compile time.
const CRC_TABLE: [u32; 256] = {
    let mut table = [0u32; 256];
    let mut i = 0;
    while i < 256 {
        let mut c = i as u32;
        let mut k = 0;
        while k < 8 {
            c = if c & 1 != 0 { (c >> 1) ^ CASTAGNOLI_REFLECTED } else { c >> 1 };
            k += 1;
        }
        table[i] = c;
        i += 1;
    }
    table
};

/// CRC-32C (Castagnoli) of `data`.
pub fn crc32c(data: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &b in data {
        crc = CRC_TABLE[((crc ^ b as u32) & 0xFF) as usize] ^ (crc >> 8);
    }
    !crc
}

/// TensorFlow's masked CRC: rotate right by 15 bits, then add a constant.
pub fn masked_crc32c(data: &[u8]) -> u32 {
    let crc = crc32c(data);
    crc.rotate_right(15).wrapping_add(MASK_DELTA)
}

fn read_u32(bytes: &[u8]) -> u32 {
    let mut b = [0u8; CRC_BYTES];
    b.copy_from_slice(&bytes[..CRC_BYTES]);
    u32::from_le_bytes(b)
}

/// Splits a TFRecord stream into its records' payloads, verifying both checksums of each.
pub fn read_records(bytes: &[u8]) -> Result<Vec<&[u8]>, TfRecordError> {
    let mut out = Vec::new();
    let mut offset = 0usize;
    while offset < bytes.len() {
        let index = out.len();
        let rest = &bytes[offset..];
        if rest.len() < LENGTH_BYTES + CRC_BYTES {
            return Err(TfRecordError::TruncatedHeader { index, offset, available: rest.len() });
        }
        let len_bytes = &rest[..LENGTH_BYTES];
        let stored = read_u32(&rest[LENGTH_BYTES..]);
        let computed = masked_crc32c(len_bytes);
        if stored != computed {
            return Err(TfRecordError::LengthCrc { index, offset, stored, computed });
        }
        let mut lb = [0u8; LENGTH_BYTES];
        lb.copy_from_slice(len_bytes);
        let length = u64::from_le_bytes(lb);
        let body = &rest[LENGTH_BYTES + CRC_BYTES..];
        // The data and its trailing checksum must both fit in what is left.
        let needed = usize::try_from(length).ok().and_then(|l| l.checked_add(CRC_BYTES));
        let Some(needed) = needed.filter(|&n| n <= body.len()) else {
            return Err(TfRecordError::TruncatedData { index, offset, length, available: body.len() });
        };
        let data_len = needed - CRC_BYTES;
        let data = &body[..data_len];
        let stored = read_u32(&body[data_len..]);
        let computed = masked_crc32c(data);
        if stored != computed {
            return Err(TfRecordError::DataCrc { index, offset, stored, computed });
        }
        out.push(data);
        offset += LENGTH_BYTES + CRC_BYTES + needed;
    }
    Ok(out)
}

/// Frames payloads as a TFRecord stream (used by tests and by anyone re-exporting records).
pub fn write_records<'a>(records: impl IntoIterator<Item = &'a [u8]>) -> Vec<u8> {
    let mut out = Vec::new();
    for r in records {
        let len = (r.len() as u64).to_le_bytes();
        out.extend_from_slice(&len);
        out.extend_from_slice(&masked_crc32c(&len).to_le_bytes());
        out.extend_from_slice(r);
        out.extend_from_slice(&masked_crc32c(r).to_le_bytes());
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32c_known_vectors() {
        // RFC 3720 (iSCSI) test vectors for CRC-32C.
        assert_eq!(crc32c(b""), 0);
        assert_eq!(crc32c(b"123456789"), 0xE306_9283);
        assert_eq!(crc32c(&[0u8; 32]), 0x8A91_36AA);
        assert_eq!(crc32c(&[0xFFu8; 32]), 0x62A8_AB43);
    }

    #[test]
    fn round_trip_and_corruption() {
        let payloads: [&[u8]; 3] = [b"first", b"", b"third record"];
        let bytes = write_records(payloads);
        let back = read_records(&bytes).unwrap();
        assert_eq!(back, payloads.to_vec());

        // Flip one bit of the first payload: the data checksum must catch it.
        let mut bad = bytes.clone();
        bad[LENGTH_BYTES + CRC_BYTES] ^= 0x01;
        assert!(matches!(read_records(&bad), Err(TfRecordError::DataCrc { index: 0, .. })));

        // Corrupt the length field: the length checksum must catch it.
        let mut bad = bytes.clone();
        bad[0] ^= 0x80;
        assert!(matches!(read_records(&bad), Err(TfRecordError::LengthCrc { index: 0, .. })));

        // Cut inside the last record and inside a header.
        assert!(matches!(read_records(&bytes[..bytes.len() - 2]), Err(TfRecordError::TruncatedData { index: 2, .. })));
        let second = LENGTH_BYTES + 2 * CRC_BYTES + 5;
        assert!(matches!(
            read_records(&bytes[..second + 3]),
            Err(TfRecordError::TruncatedHeader { index: 1, available: 3, .. })
        ));
    }
}
