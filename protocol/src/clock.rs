//! The clock of the messages' `timestamp_us` fields.

use std::time::{SystemTime, UNIX_EPOCH};

/// Microseconds since the UNIX epoch, as every message's `timestamp_us` counts them (0 if the
/// clock is before the epoch).
pub fn unix_time_us() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_micros().min(u64::MAX as u128) as u64)
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_clock_is_after_2020_and_does_not_run_backwards_within_a_call() {
        let a = super::unix_time_us();
        let b = super::unix_time_us();
        assert!(a > 1_577_836_800_000_000, "{a}");
        assert!(b >= a);
    }
}
