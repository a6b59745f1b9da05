//! Typed errors for message validation and recording, plus the small checks every
//! `validate()` is built from.

/// A message whose content breaks the contract. `field` names the offending element with its
/// indices, e.g. `neighbor_agents_past[3][20][5]`.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ProtocolError {
    /// A value is NaN or infinite.
    #[error("{field} is not finite ({value})")]
    NonFinite {
        /// The element, with indices.
        field: String,
        /// What it held.
        value: f64,
    },
    /// A finite value outside its plausible range ([`crate::limits`]).
    #[error("{field} = {value} is outside [{min}, {max}]")]
    OutOfRange {
        /// The element, with indices.
        field: String,
        /// What it held.
        value: f64,
        /// Smallest accepted value.
        min: f64,
        /// Largest accepted value.
        max: f64,
    },
    /// A count larger than the array it counts.
    #[error("{field} = {value} exceeds its capacity {max}")]
    InvalidCount {
        /// The count field.
        field: &'static str,
        /// What it held.
        value: u64,
        /// The array's capacity.
        max: u64,
    },
    /// A text field whose bytes are not UTF-8.
    #[error("{field} is not valid UTF-8 (valid up to byte {valid_up_to})")]
    InvalidUtf8 {
        /// The text field.
        field: &'static str,
        /// Length of the valid prefix (bytes).
        valid_up_to: usize,
    },
    /// Text longer than its fixed field.
    #[error("{field}: text of {len} bytes does not fit in {capacity} bytes")]
    TextTooLong {
        /// The text field.
        field: &'static str,
        /// The text's length (bytes).
        len: usize,
        /// The field's capacity (bytes).
        capacity: usize,
    },
    /// An enum code no variant has.
    #[error("{field} = {value} is not a known code")]
    UnknownCode {
        /// The code field.
        field: &'static str,
        /// What it held.
        value: u32,
    },
    /// A one-hot block (agent type, light state) without exactly one 1 and zeros elsewhere.
    #[error("{field} is not a one-hot vector")]
    InvalidOneHot {
        /// The block, with indices.
        field: String,
    },
    /// Data past a count, which must be zero so that stale content cannot leak.
    #[error("{field} lies past the valid count but is not zero")]
    PaddingNotZero {
        /// The element, with indices.
        field: String,
    },
    /// A recording's bytes are not a message (bincode's reason).
    #[error("recording could not be decoded: {0}")]
    Decode(String),
    /// A message could not be encoded (bincode's reason).
    #[error("recording could not be encoded: {0}")]
    Encode(String),
    /// Bytes left over after the message (the count).
    #[error("recording has {0} trailing bytes after the message")]
    TrailingBytes(usize),
}

/// The crate's result type.
pub type Result<T, E = ProtocolError> = std::result::Result<T, E>;

/// Checks that `v` is finite and within `[min, max]`; `field` is only evaluated on failure.
#[inline]
pub(crate) fn check_range(v: f64, min: f64, max: f64, field: impl FnOnce() -> String) -> Result<()> {
    if !v.is_finite() {
        return Err(ProtocolError::NonFinite { field: field(), value: v });
    }
    if v < min || v > max {
        return Err(ProtocolError::OutOfRange { field: field(), value: v, min, max });
    }
    Ok(())
}

/// Checks `|v| <= bound` (and finiteness).
#[inline]
pub(crate) fn check_abs(v: f64, bound: f64, field: impl FnOnce() -> String) -> Result<()> {
    check_range(v, -bound, bound, field)
}

/// Checks that a count does not exceed its capacity.
#[inline]
pub(crate) fn check_count(value: u32, max: usize, field: &'static str) -> Result<()> {
    if value as usize > max {
        return Err(ProtocolError::InvalidCount { field, value: value as u64, max: max as u64 });
    }
    Ok(())
}

/// Checks that a slice of channels is a one-hot vector (exactly one 1, the rest 0).
#[inline]
pub(crate) fn check_one_hot(values: &[f32], field: impl FnOnce() -> String) -> Result<()> {
    let ones = values.iter().filter(|&&v| v == 1.0).count();
    let zeros = values.iter().filter(|&&v| v == 0.0).count();
    if ones == 1 && ones + zeros == values.len() {
        Ok(())
    } else {
        Err(ProtocolError::InvalidOneHot { field: field() })
    }
}

/// Checks that a padded region is all zero (so stale data cannot leak past a count).
#[inline]
pub(crate) fn check_zero(values: &[f32], field: impl FnOnce() -> String) -> Result<()> {
    if values.iter().all(|&v| v == 0.0) { Ok(()) } else { Err(ProtocolError::PaddingNotZero { field: field() }) }
}

/// Flattens a nested fixed array of `f32` into one slice.
#[inline]
pub(crate) fn flat<const N: usize>(rows: &[[f32; N]]) -> &[f32] {
    rows.as_flattened()
}
