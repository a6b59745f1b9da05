//! `set-speed V`: |v − V| ≤ 1 m/s held for 5 s, starting within 20 s of the command.

use super::{Verdict, index_at};
use crate::state::EgoState;

/// Largest tolerated |v − target| (m/s).
pub const TOLERANCE_MPS: f64 = 1.0;
/// How long the speed must stay within tolerance (s).
pub const HOLD_S: f64 = 5.0;
/// Time after the command within which the held run must start (s).
pub const WINDOW_S: f64 = 20.0;

/// Judges a set-speed to `target` (m/s) issued at `t_cmd` (log time, s); the time to comply
/// is when the first run that is then held for [`HOLD_S`] started.
pub fn judge(ego: &[EgoState], t_cmd: f64, target: f64) -> Verdict {
    let start = index_at(ego, t_cmd);
    let within = |e: &EgoState| (e.speed() - target).abs() <= TOLERANCE_MPS;
    let mut run_start: Option<usize> = None;
    for k in start..ego.len() {
        if !within(&ego[k]) {
            run_start = None;
            continue;
        }
        let s = *run_start.get_or_insert(k);
        if ego[s].time_s - t_cmd > WINDOW_S + 1e-9 {
            break;
        }
        if ego[k].time_s - ego[s].time_s >= HOLD_S - 1e-9 {
            let took = ego[s].time_s - t_cmd;
            return Verdict::pass(Some(took), format!("within {TOLERANCE_MPS} m/s of {target:.1} from {took:.1} s"));
        }
    }
    let last = ego.last().map_or(f64::NAN, EgoState::speed);
    Verdict::fail(format!("never {HOLD_S} s within {TOLERANCE_MPS} m/s of {target:.1} m/s (last {last:.1} m/s)"))
}

#[cfg(test)]
mod tests {
    use super::super::test_support::{drive, ramp};
    use super::*;

    #[test]
    fn reaching_and_holding_the_target_complies() {
        let mut v = ramp(12.0, 6.0, 40);
        v.extend(vec![6.2; 60]);
        let ego = drive(3.0, &v);
        let verdict = judge(&ego, 3.0, 6.0);
        assert!(verdict.complied, "{verdict:?}");
        let t = verdict.time_to_comply_s.unwrap();
        assert!(t > 3.0 && t < 3.5, "{t}");
    }

    #[test]
    fn a_short_pass_through_the_band_is_not_enough() {
        let mut v = ramp(12.0, 3.0, 60);
        v.extend(vec![3.0; 60]);
        // Crosses 6 ± 1 m/s in under a second and settles at 3 m/s.
        assert!(!judge(&drive(3.0, &v), 3.0, 6.0).complied);
        // Holding 4.5 s only (the run ends).
        assert!(!judge(&drive(3.0, &[6.0; 45]), 3.0, 6.0).complied);
    }
}
