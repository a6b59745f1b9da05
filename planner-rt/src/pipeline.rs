//! [`FramePlanner`]: network → post-processing → validation for one [`SceneFrame`].

use std::path::Path;
use std::time::{Duration, Instant};

use asyncdriver_protocol::{PlanTiming, PlannedTrajectory, SceneFrame, plan_flags, scene_flags};
use serde::{Deserialize, Serialize};

use crate::network::{NetworkTiming, PlanningNetwork};
use crate::postprocess::{Outcome, PostProcessConfig, PostProcessCounters, PostProcessor};
use crate::validator::{TrajectoryValidator, ValidatorConfig, ValidatorCounters, Verdict};

/// Everything of the planner that a TOML file can set; missing tables and fields take their
/// defaults.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlannerConfig {
    /// The `[postprocess]` table: path projection and the speed QP.
    pub postprocess: PostProcessConfig,
    /// The `[validator]` table: checks and what a failed check sends.
    pub validator: ValidatorConfig,
}

impl PlannerConfig {
    /// Parses a planner TOML document; unknown tables or fields are an error.
    pub fn from_toml_str(text: &str) -> Result<Self, toml::de::Error> {
        toml::from_str(text)
    }

    /// Reads and parses a planner TOML file; the error names the file.
    pub fn from_toml_file(path: &Path) -> anyhow::Result<Self> {
        use anyhow::Context;
        let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        Self::from_toml_str(&text).with_context(|| format!("parsing {}", path.display()))
    }
}

/// An instruction feature offered to the planner for one tick.
#[derive(Debug, Clone, Copy)]
pub struct FeatureInput<'a> {
    /// The feature vector; its length must equal the network's `feature_dim`, or the tick is a
    /// network error.
    pub values: &'a [f32],
    /// `seq` of the feature message.
    pub seq: u64,
    /// Its age when the tick started (µs).
    pub age_us: u64,
}

/// Counts of the whole pipeline.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct PlannerCounters {
    /// Frames planned.
    pub ticks: u64,
    /// Ticks where the network failed (the validator's stop was sent).
    pub network_errors: u64,
    /// Ticks whose frame was built with a different observation than the weights expect
    /// (static-object rows present for weights trained without them, or missing for weights
    /// trained with them). Such frames are planned as they are.
    pub observation_mismatches: u64,
    /// Counts of the post-processing stage.
    pub postprocess: PostProcessCounters,
    /// Counts of the validator.
    pub validator: ValidatorCounters,
}

impl PlannerCounters {
    /// Adds `other` into `self`.
    pub fn accumulate(&mut self, other: &PlannerCounters) {
        self.ticks += other.ticks;
        self.network_errors += other.network_errors;
        self.observation_mismatches += other.observation_mismatches;
        let (p, q) = (&mut self.postprocess, &other.postprocess);
        p.raw += q.raw;
        p.no_path += q.no_path;
        p.optimised += q.optimised;
        p.fallbacks += q.fallbacks;
        p.slack_active += q.slack_active;
        p.lane_paths += q.lane_paths;
        p.stop_intents += q.stop_intents;
        let (v, w) = (&mut self.validator, &other.validator);
        v.checked += w.checked;
        v.passed += w.passed;
        for (a, b) in v.failures.iter_mut().zip(w.failures) {
            *a += b;
        }
        v.republished += w.republished;
        v.stopped += w.stopped;
    }
}

/// The planner of one stream of frames (keeps the last valid plan between ticks).
#[derive(Debug, Clone)]
pub struct FramePlanner {
    network: PlanningNetwork,
    postprocess: PostProcessor,
    validator: TrajectoryValidator,
    ticks: u64,
    network_errors: u64,
    observation_mismatches: u64,
}

fn us(d: std::time::Duration) -> u32 {
    d.as_micros().min(u32::MAX as u128) as u32
}

impl FramePlanner {
    /// A planner around `network`, with no last valid plan and zero counters.
    pub fn new(network: PlanningNetwork, config: &PlannerConfig) -> Self {
        Self {
            network,
            postprocess: PostProcessor::new(config.postprocess.clone()),
            validator: TrajectoryValidator::new(config.validator.clone()),
            ticks: 0,
            network_errors: 0,
            observation_mismatches: 0,
        }
    }

    /// The network it plans with.
    pub fn network(&self) -> &PlanningNetwork {
        &self.network
    }

    /// Counts since [`FramePlanner::new`] ([`FramePlanner::reset`] keeps them).
    pub fn counters(&self) -> PlannerCounters {
        PlannerCounters {
            ticks: self.ticks,
            network_errors: self.network_errors,
            observation_mismatches: self.observation_mismatches,
            postprocess: self.postprocess.counters(),
            validator: self.validator.counters(),
        }
    }

    /// Forgets the last valid plan (a new scenario or a restart of the stream).
    pub fn reset(&mut self) {
        self.validator.reset();
    }

    /// The comfortable stop from the frame's state (what a fallback sends).
    pub fn stop(
        &self,
        frame: &SceneFrame,
    ) -> [asyncdriver_protocol::PlannedPose; asyncdriver_protocol::dims::PLAN_POSES] {
        self.validator.stop(frame)
    }

    /// Plans `frame`. `seq` and `timestamp_us` are the publisher's to fill; `scene_wait_us`
    /// too.
    pub fn plan(&mut self, frame: &SceneFrame, feature: Option<FeatureInput>) -> PlannedTrajectory {
        self.tick(frame, feature).plan
    }

    /// One tick: network → post-processing → validation, the message and what went into it.
    /// The daemon's tick and the in-process evaluation both plan through here, so that what is
    /// scored is what is deployed.
    pub fn tick(&mut self, frame: &SceneFrame, feature: Option<FeatureInput>) -> PlannerTick {
        let _span = tracing::debug_span!("plan_tick", tick = frame.tick).entered();
        let started = Instant::now();
        self.ticks += 1;
        let statics_in_frame = frame.flags & scene_flags::STATIC_OBJECT_ROWS != 0;
        let statics_expected = self.network.config().static_object_rows > 0;
        if statics_in_frame != statics_expected {
            if self.observation_mismatches == 0 {
                tracing::warn!(
                    statics_in_frame,
                    statics_expected,
                    tick = frame.tick,
                    "the frame's observation is not the one these weights were trained on \
                     (static-object rows); planning it as it is"
                );
            }
            self.observation_mismatches += 1;
        }
        let mut out = PlannedTrajectory::zeroed();
        out.scene_seq = frame.seq;
        out.scene_tick = frame.tick;
        let mut tick = PlannerTick {
            plan: PlannedTrajectory::zeroed(),
            network_timing: None,
            postprocess_time: Duration::ZERO,
            validate_time: Duration::ZERO,
            network_error: None,
            postprocess_fallback: false,
            verdict: None,
        };
        let planned = {
            let _s = tracing::debug_span!("network").entered();
            self.network.plan(frame, feature.map(|f| f.values))
        };
        match planned {
            Ok(net) => {
                out.timing.preprocess_us = net.timing.inputs_us;
                out.timing.inference_us = net.timing.forward_us;
                tick.network_timing = Some(net.timing);
                if let (Some(f), true) = (feature, net.used_feature) {
                    out.flags |= plan_flags::USED_FEATURE;
                    out.feature_seq = f.seq;
                    out.feature_age_us = f.age_us;
                }
                let post_started = Instant::now();
                let processed = {
                    let _s = tracing::debug_span!("postprocess").entered();
                    self.postprocess.process(frame, &net)
                };
                tick.postprocess_time = post_started.elapsed();
                tick.postprocess_fallback = processed.outcome == Outcome::Fallback;
                out.poses = processed.poses;
                let validate_started = Instant::now();
                let verdict = {
                    let _s = tracing::debug_span!("validate").entered();
                    self.validator.validate(frame, &mut out.poses)
                };
                tick.validate_time = validate_started.elapsed();
                tick.verdict = Some(verdict);
                out.timing.postprocess_us = us(tick.postprocess_time + tick.validate_time);
            }
            Err(e) => {
                tracing::warn!(error = %e, tick = frame.tick, "network failed; stopping");
                self.network_errors += 1;
                let validate_started = Instant::now();
                out.poses = self.validator.stop(frame);
                tick.validate_time = validate_started.elapsed();
                tick.network_error = Some(e.to_string());
            }
        }
        if tick.fell_back() {
            out.flags |= plan_flags::FALLBACK;
        }
        out.timing = PlanTiming { total_us: us(started.elapsed()), ..out.timing };
        tick.plan = out;
        tick
    }
}

/// One tick of [`FramePlanner::tick`]: the message and how it came about.
#[derive(Debug, Clone)]
pub struct PlannerTick {
    /// The trajectory message (`seq` and `timestamp_us` are the publisher's to fill).
    pub plan: PlannedTrajectory,
    /// The network's stage times (`None`: it failed).
    pub network_timing: Option<NetworkTiming>,
    /// Path projection and the speed QP.
    pub postprocess_time: Duration,
    /// The validator (or, after a network error, the stop it made).
    pub validate_time: Duration,
    /// The network's error; the validator's comfortable stop was sent.
    pub network_error: Option<String>,
    /// Post-processing could not optimise and sent its comfortable stop.
    pub postprocess_fallback: bool,
    /// The validator's verdict on the post-processed plan (`None` after a network error).
    pub verdict: Option<Verdict>,
}

impl PlannerTick {
    /// Whether the sent trajectory is not the network's own, post-processed.
    pub fn fell_back(&self) -> bool {
        self.network_error.is_some() || self.postprocess_fallback || self.verdict.is_some_and(|v| v != Verdict::Passed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use asyncdriver_model::gameformer::GameFormerConfig;

    #[test]
    fn fresh_network_plans_a_valid_message_and_counts_ticks() {
        let net = PlanningNetwork::fresh(&GameFormerConfig::tiny()).unwrap();
        let mut p = FramePlanner::new(net, &PlannerConfig::default());
        let mut f = SceneFrame::boxed_zeroed();
        f.ego_speed = 3.0;
        let feature = vec![0.1f32; 12];
        let plan = p.plan(&f, Some(FeatureInput { values: &feature, seq: 7, age_us: 1000 }));
        plan.validate().unwrap();
        assert!(plan.used_feature());
        assert_eq!(plan.feature_seq, 7);
        // A feature of the wrong width is a network error: the stop is sent and flagged.
        let plan = p.plan(&f, Some(FeatureInput { values: &[0.0; 3], seq: 8, age_us: 0 }));
        assert!(plan.flags & plan_flags::FALLBACK != 0);
        assert_eq!(plan.poses[79].speed, 0.0);
        let c = p.counters();
        assert_eq!((c.ticks, c.network_errors), (2, 1));
    }

    #[test]
    fn frames_of_another_observation_are_counted_and_planned() {
        let f = SceneFrame::boxed_zeroed();
        let mut flagged = f.clone();
        flagged.flags |= scene_flags::STATIC_OBJECT_ROWS;
        for (rows, frame, mismatches) in [(0, &f, 0), (0, &flagged, 1), (6, &f, 1), (6, &flagged, 0)] {
            let cfg = GameFormerConfig { static_object_rows: rows, ..GameFormerConfig::tiny() };
            let mut p = FramePlanner::new(PlanningNetwork::fresh(&cfg).unwrap(), &PlannerConfig::default());
            let plan = p.plan(frame, None);
            plan.validate().unwrap();
            assert_eq!(p.counters().network_errors, 0);
            assert_eq!(p.counters().observation_mismatches, mismatches, "rows {rows}, flags {}", frame.flags);
        }
    }

    #[test]
    fn planner_config_toml_takes_partial_tables() {
        let cfg =
            PlannerConfig::from_toml_str("[postprocess]\nmode = \"raw\"\n[validator]\naction = \"comfortable_stop\"\n")
                .unwrap();
        assert_eq!(cfg.postprocess.mode, crate::PostProcessMode::Raw);
        assert_eq!(cfg.validator.action, crate::FailureAction::ComfortableStop);
        assert_eq!(PlannerConfig::from_toml_str("").unwrap(), PlannerConfig::default());
        assert!(PlannerConfig::from_toml_str("[other]\n").is_err());
    }
}
