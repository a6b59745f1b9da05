//! `resume`: moving again within 5 s of the command.

use super::{Verdict, index_at};
use crate::state::EgoState;

/// Speed that counts as moving again (m/s).
pub const MOVING_SPEED: f64 = 0.5;
/// Time after the command within which the ego must be moving (s).
pub const WINDOW_S: f64 = 5.0;

/// Judges a resume issued at `t_cmd` (log time, s): passes at the first state within
/// [`WINDOW_S`] faster than [`MOVING_SPEED`], reporting the time it took.
pub fn judge(ego: &[EgoState], t_cmd: f64) -> Verdict {
    let start = index_at(ego, t_cmd);
    if start >= ego.len() {
        return Verdict::fail("the run ended before the command");
    }
    match ego[start..].iter().take_while(|e| e.time_s <= t_cmd + WINDOW_S + 1e-9).find(|e| e.speed() > MOVING_SPEED) {
        Some(e) => {
            let took = e.time_s - t_cmd;
            Verdict::pass(Some(took), format!("moving after {took:.1} s"))
        }
        None => Verdict::fail(format!("still below {MOVING_SPEED} m/s {WINDOW_S} s after the command")),
    }
}

#[cfg(test)]
mod tests {
    use super::super::test_support::{drive, ramp};
    use super::*;

    #[test]
    fn moving_within_the_window_complies() {
        let mut v = vec![0.0; 20];
        v.extend(ramp(0.0, 5.0, 40));
        let ego = drive(5.0, &v);
        let verdict = judge(&ego, 5.5);
        assert!(verdict.complied, "{verdict:?}");
        assert!(verdict.time_to_comply_s.unwrap() < 2.0);
        assert!(!judge(&drive(5.0, &[0.0; 100]), 5.5).complied);
        // Moving only after 6 s.
        let mut late = vec![0.0; 65];
        late.extend(vec![2.0; 20]);
        assert!(!judge(&drive(5.0, &late), 5.0).complied);
    }
}
