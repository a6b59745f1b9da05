//! `ego_lat_jerk`: derivative of the smoothed lateral acceleration of the box centre. nuPlan
//! configures it without thresholds, so it reports MAX, MIN, MEAN and P90 and no BOOLEAN; it is
//! not one of the comfort checks of `ego_is_comfortable`.

use super::savgol::SavgolError;
use super::within_bound::{AccelerationComponent, Bounds, WithinBoundResult, extract_jerk};
use crate::state::{EgoState, VehicleParameters};

/// nuPlan's metric name; prefixes the statistic names (`max_ego_lat_jerk`, …).
pub const NAME: &str = "ego_lat_jerk";

/// `states`: the ego history `[n]`; values in m/s³. `bounds`: nuPlan's configuration leaves
/// both unset (`Bounds::new(None, None)`).
pub fn ego_lat_jerk(
    states: &[EgoState],
    vehicle: &VehicleParameters,
    bounds: Bounds,
) -> Result<WithinBoundResult, SavgolError> {
    let values = extract_jerk(states, AccelerationComponent::Lateral, vehicle)?;
    Ok(WithinBoundResult::new(NAME, values, bounds))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Pose;
    use crate::metrics::statistics::StatisticType;

    /// Straight driving at 10 m/s whose lateral acceleration ramps linearly at `rate` m/s³.
    fn ramp(rate: f64) -> Vec<EgoState> {
        (0..60)
            .map(|i| {
                let t = i as f64 * 0.1;
                EgoState {
                    time_s: t,
                    rear_axle: Pose::new(t * 10.0, 0.0, 0.0),
                    velocity: [10.0, 0.0],
                    acceleration: [0.0, rate * t],
                    ..Default::default()
                }
            })
            .collect()
    }

    #[test]
    fn a_linear_lateral_ramp_has_its_slope_as_jerk() {
        let r = ego_lat_jerk(&ramp(0.5), &VehicleParameters::PACIFICA, Bounds::new(None, None)).unwrap();
        assert_eq!(r.values.len(), 60);
        // Away from the ends (where the even acceleration window and scipy's `interp` edge fit
        // bend the line) a quadratic Savitzky–Golay derivative of a straight line is exact.
        assert!(r.values[12..48].iter().all(|v| (v - 0.5).abs() < 1e-6), "{:?}", r.values);
        assert!(r.values.iter().all(|v| (v - 0.5).abs() < 0.1), "{:?}", r.values);
        assert_eq!(r.within_bound, None);
        let kinds: Vec<StatisticType> = r.statistics().iter().map(|s| s.kind).collect();
        assert_eq!(kinds, [StatisticType::Max, StatisticType::Min, StatisticType::Mean, StatisticType::P90]);
    }

    #[test]
    fn longitudinal_changes_do_not_enter_the_lateral_jerk() {
        let mut states = ramp(0.0);
        for (i, s) in states.iter_mut().enumerate() {
            s.acceleration[0] = if i < 30 { 0.0 } else { -4.0 };
        }
        let r = ego_lat_jerk(&states, &VehicleParameters::PACIFICA, Bounds::abs(1.0)).unwrap();
        assert!(r.values.iter().all(|v| v.abs() < 1e-9), "{:?}", r.values);
        assert_eq!(r.within_bound, Some(true));
    }
}
