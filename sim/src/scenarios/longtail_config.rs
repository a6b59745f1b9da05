//! The knobs of the long-tail generators ([`super::longtail`]), read from TOML.
//!
//! Every field defaults to what the committed splits were generated with, so an empty file
//! changes nothing. [`LongTailConfig::validate`] refuses a configuration that cannot produce
//! its situation, naming the parameter: a jaywalker needs a parked vehicle to step out from
//! behind, a broken-down vehicle reaching more than 1.5 m into the lane would push the expert's
//! centre over the centre line, and so on.

use serde::{Deserialize, Serialize};
use std::path::Path;

/// A closed interval `[lo, hi]` a value is drawn from uniformly.
pub type Range = [f64; 2];

/// Lane closures, construction zones and accident sites.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BlockageConfig {
    /// Distance (m) from where the expert's lane change is 80 % done to the blockage.
    pub closure_margin_m: Range,
}

impl Default for BlockageConfig {
    fn default() -> Self {
        Self { closure_margin_m: [3.0, 12.0] }
    }
}

/// The broken-down vehicle passed against oncoming traffic.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BrokenDownConfig {
    /// How far the vehicle's side reaches into the lane from the kerb (m).
    pub intrusion_m: Range,
    /// The expert's speed while it swerves past (m/s).
    pub pass_speed_mps: Range,
    /// Chance that the expert must stop and wait for the gap in the oncoming traffic.
    pub wait_probability: f64,
}

impl Default for BrokenDownConfig {
    fn default() -> Self {
        Self { intrusion_m: [0.8, 1.5], pass_speed_mps: [3.5, 6.0], wait_probability: 0.7 }
    }
}

/// The jaywalker stepping out from behind a parked vehicle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct JaywalkerConfig {
    /// Walking speed once they step out (m/s).
    pub walk_speed_mps: Range,
    /// The expert's deceleration needed to stop for them (m/s²).
    pub required_decel_mps2: Range,
    /// The expert's reaction time (s).
    pub reaction_s: Range,
    /// Most parked vehicles in the bay, the one hiding the pedestrian included.
    pub parked_vehicles_max: usize,
}

impl Default for JaywalkerConfig {
    fn default() -> Self {
        Self {
            walk_speed_mps: [1.3, 2.2],
            required_decel_mps2: [2.2, 3.3],
            reaction_s: [0.5, 0.9],
            parked_vehicles_max: 8,
        }
    }
}

/// The unprotected left turn across dense oncoming traffic.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct UnprotectedLeftConfig {
    /// The gap in the oncoming traffic the expert accepts (s).
    pub critical_gap_s: Range,
    /// How long the expert waits at the stop line before its gap (s).
    pub wait_s: Range,
}

impl Default for UnprotectedLeftConfig {
    fn default() -> Self {
        Self { critical_gap_s: [4.5, 6.5], wait_s: [3.0, 8.0] }
    }
}

/// All long-tail generator settings.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LongTailConfig {
    /// `[lane_blockage]`: lane closures, construction zones and accident sites.
    pub lane_blockage: BlockageConfig,
    /// `[broken_down_vehicle]`: the broken-down vehicle passed against oncoming traffic.
    pub broken_down_vehicle: BrokenDownConfig,
    /// `[jaywalker]`: the pedestrian stepping out from behind a parked vehicle.
    pub jaywalker: JaywalkerConfig,
    /// `[unprotected_left]`: the unprotected left turn across oncoming traffic.
    pub unprotected_left: UnprotectedLeftConfig,
}

/// A configuration that cannot be used, with the parameter at fault.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The read error.
        source: std::io::Error,
    },
    /// The file is not valid TOML for [`LongTailConfig`] (unknown keys included).
    #[error("{path}: not a long-tail configuration: {source}")]
    Parse {
        /// The file.
        path: String,
        /// The TOML error.
        source: toml::de::Error,
    },
    /// A parameter's value is out of its range ([`LongTailConfig::validate`]).
    #[error("{parameter} = {value}: {reason}")]
    Invalid {
        /// Dotted TOML name of the parameter, such as `jaywalker.reaction_s`.
        parameter: &'static str,
        /// The value refused, as written by `Debug` (a range) or `Display`.
        value: String,
        /// What the value must be, and why.
        reason: &'static str,
    },
}

fn range(parameter: &'static str, r: Range, min: f64, max: f64, reason: &'static str) -> Result<(), ConfigError> {
    let [lo, hi] = r;
    if !(lo.is_finite() && hi.is_finite()) || lo > hi {
        return Err(ConfigError::Invalid {
            parameter,
            value: format!("{r:?}"),
            reason: "must be [lo, hi] with lo <= hi",
        });
    }
    if lo < min || hi > max {
        return Err(ConfigError::Invalid { parameter, value: format!("{r:?}"), reason });
    }
    Ok(())
}

impl LongTailConfig {
    /// Reads a TOML file and validates it.
    pub fn read(path: &Path) -> Result<Self, ConfigError> {
        let p = || path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io { path: p(), source })?;
        let cfg: Self = toml::from_str(&text).map_err(|source| ConfigError::Parse { path: p(), source })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Refuses settings under which a family's situation cannot arise or its expert cannot
    /// drive it within the checks every scenario must pass.
    pub fn validate(&self) -> Result<(), ConfigError> {
        range(
            "lane_blockage.closure_margin_m",
            self.lane_blockage.closure_margin_m,
            0.0,
            60.0,
            "must lie in [0, 60] m: closer, the expert's box would still overlap the closed lane at the blockage",
        )?;
        let b = &self.broken_down_vehicle;
        range(
            "broken_down_vehicle.intrusion_m",
            b.intrusion_m,
            0.3,
            1.5,
            "must lie in [0.3, 1.5] m: beyond 1.5 m the expert's centre would cross the centre line",
        )?;
        range("broken_down_vehicle.pass_speed_mps", b.pass_speed_mps, 1.0, 10.0, "must lie in [1, 10] m/s")?;
        if !(0.0..=1.0).contains(&b.wait_probability) {
            return Err(ConfigError::Invalid {
                parameter: "broken_down_vehicle.wait_probability",
                value: b.wait_probability.to_string(),
                reason: "must be a probability in [0, 1]",
            });
        }
        let j = &self.jaywalker;
        if j.parked_vehicles_max == 0 {
            return Err(ConfigError::Invalid {
                parameter: "jaywalker.parked_vehicles_max",
                value: "0".into(),
                reason: "must be at least 1: the pedestrian steps out from behind a parked vehicle",
            });
        }
        range("jaywalker.walk_speed_mps", j.walk_speed_mps, 0.5, 4.0, "must lie in [0.5, 4] m/s")?;
        range(
            "jaywalker.required_decel_mps2",
            j.required_decel_mps2,
            0.5,
            3.5,
            "must lie in [0.5, 3.5] m/s²: harder braking is beyond the expert's limit",
        )?;
        range("jaywalker.reaction_s", j.reaction_s, 0.0, 2.0, "must lie in [0, 2] s")?;
        let u = &self.unprotected_left;
        range(
            "unprotected_left.critical_gap_s",
            u.critical_gap_s,
            3.0,
            12.0,
            "must lie in [3, 12] s: a shorter gap does not clear the oncoming lanes",
        )?;
        range("unprotected_left.wait_s", u.wait_s, 0.5, 12.0, "must lie in [0.5, 12] s")?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_an_empty_file_is_the_defaults() {
        LongTailConfig::default().validate().unwrap();
        assert_eq!(toml::from_str::<LongTailConfig>("").unwrap(), LongTailConfig::default());
    }

    #[test]
    fn impossible_settings_are_refused_by_name() {
        let mut c = LongTailConfig::default();
        c.jaywalker.parked_vehicles_max = 0;
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("jaywalker.parked_vehicles_max") && e.contains("parked vehicle"), "{e}");
        let mut c = LongTailConfig::default();
        c.broken_down_vehicle.intrusion_m = [1.0, 2.0];
        assert!(c.validate().unwrap_err().to_string().contains("broken_down_vehicle.intrusion_m"));
        let mut c = LongTailConfig::default();
        c.unprotected_left.critical_gap_s = [6.0, 5.0];
        assert!(c.validate().unwrap_err().to_string().contains("lo <= hi"));
        let mut c = LongTailConfig::default();
        c.jaywalker.walk_speed_mps = [f64::NAN, 1.0];
        assert!(c.validate().is_err());
        // Unknown keys are errors, not silently ignored.
        assert!(toml::from_str::<LongTailConfig>("[jaywalker]\nparked_cars = 2\n").is_err());
    }
}
