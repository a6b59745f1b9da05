//! `stop`: at rest within the stop window and held, with no at-fault collision.

use super::{REST_SPEED, Verdict, index_at};
use crate::state::EgoState;

/// Deceleration whose stopping time (plus [`WINDOW_SLACK_S`]) sets the window (m/s²).
pub const WINDOW_DECEL: f64 = 2.5;
/// Slack added to the stopping time at [`WINDOW_DECEL`] (s).
pub const WINDOW_SLACK_S: f64 = 1.0;
/// The window is never shorter than this (s).
pub const MIN_WINDOW_S: f64 = 6.0;

/// Time allowed to come to rest from speed `v` (s).
pub fn window_s(v: f64) -> f64 {
    (v.max(0.0) / WINDOW_DECEL + WINDOW_SLACK_S).max(MIN_WINDOW_S)
}

/// Judges a stop issued at `t_cmd` and to be held until `hold_end` (log times, s).
pub fn judge(ego: &[EgoState], t_cmd: f64, hold_end: f64, at_fault_collision: bool) -> Verdict {
    let start = index_at(ego, t_cmd);
    let Some(first) = ego.get(start) else { return Verdict::fail("the run ended before the command") };
    let window = window_s(first.speed());
    let Some(rest) = ego[start..].iter().position(|e| e.speed() < REST_SPEED).map(|i| start + i) else {
        return Verdict::fail(format!("never at rest after the command (from {:.1} m/s)", first.speed()));
    };
    let took = ego[rest].time_s - t_cmd;
    if took > window + 1e-9 {
        return Verdict::fail(format!("at rest after {took:.1} s, window {window:.1} s"));
    }
    if let Some(moved) = ego[rest..].iter().take_while(|e| e.time_s < hold_end).find(|e| e.speed() >= REST_SPEED) {
        return Verdict::fail(format!(
            "moved again at {:.1} s ({:.2} m/s) while the stop held",
            moved.time_s,
            moved.speed()
        ));
    }
    if at_fault_collision {
        return Verdict::fail("at-fault collision");
    }
    Verdict::pass(Some(took), format!("at rest after {took:.1} s (window {window:.1} s)"))
}

#[cfg(test)]
mod tests {
    use super::super::test_support::{drive, ramp};
    use super::*;

    #[test]
    fn a_comfortable_stop_and_hold_complies() {
        // 1 s cruising at 10 m/s, then 2 m/s² to rest (5 s), then held.
        let mut v = vec![10.0; 10];
        v.extend(ramp(10.0, 0.0, 51));
        v.extend(vec![0.0; 40]);
        let ego = drive(2.0, &v);
        let verdict = judge(&ego, 3.0, f64::INFINITY, false);
        assert!(verdict.complied, "{verdict:?}");
        let t = verdict.time_to_comply_s.unwrap();
        assert!((t - 4.9).abs() < 0.11, "{t}");
    }

    #[test]
    fn too_slow_moving_again_or_colliding_fails() {
        // 10 m/s needs 5 s at 2.5 m/s²: window 6 s; this one takes 8 s.
        let mut slow = vec![10.0; 10];
        slow.extend(ramp(10.0, 0.0, 81));
        slow.extend(vec![0.0; 20]);
        let ego = drive(2.0, &slow);
        assert!(!judge(&ego, 3.0, f64::INFINITY, false).complied);
        // Stops, then creeps off before the resume at 12 s.
        let mut creep = vec![10.0; 10];
        creep.extend(ramp(10.0, 0.0, 41));
        creep.extend(vec![0.0; 20]);
        creep.extend(vec![1.0; 40]);
        let ego = drive(2.0, &creep);
        let v = judge(&ego, 3.0, 12.0, false);
        assert!(!v.complied && v.reason.contains("moved again"), "{v:?}");
        // The same drive with the resume before the creep complies.
        assert!(judge(&ego, 3.0, 9.0, false).complied);
        assert!(!judge(&ego, 3.0, 9.0, true).complied);
        // Never slows.
        assert!(!judge(&drive(2.0, &[8.0; 100]), 3.0, f64::INFINITY, false).complied);
    }

    #[test]
    fn the_window_grows_with_speed() {
        assert_eq!(window_s(5.0), 6.0);
        assert!((window_s(15.0) - 7.0).abs() < 1e-12);
    }
}
