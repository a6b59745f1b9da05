//! Counters and latency histograms of the daemon, and the `--stats-out` JSON.
//!
//! Latencies go into fixed log-spaced histograms (bounded memory however long the daemon
//! runs): bins 2 % wide from 1 µs to 100 s, so a percentile is within 2 % of the true value;
//! the maximum is exact.

use crate::policy::Rejection;
use serde_json::{Value, json};
use std::time::Duration;

/// Relative width of a histogram bin.
const BIN_RATIO: f64 = 1.02;
/// Smallest resolved value (s); everything below lands in bin 0.
const MIN_S: f64 = 1e-6;
/// Bins up to 100 s: ln(1e8) / ln(1.02) ≈ 930.
const BINS: usize = 931;

/// A log-spaced latency histogram; see the module docs.
#[derive(Debug, Clone)]
pub struct Histogram {
    counts: Vec<u64>,
    n: u64,
    max_s: f64,
}

impl Default for Histogram {
    fn default() -> Self {
        Self { counts: vec![0; BINS], n: 0, max_s: 0.0 }
    }
}

impl Histogram {
    pub fn record(&mut self, d: Duration) {
        let s = d.as_secs_f64();
        let bin = if s <= MIN_S { 0 } else { ((s / MIN_S).ln() / BIN_RATIO.ln()).ceil() as usize };
        self.counts[bin.min(BINS - 1)] += 1;
        self.n += 1;
        self.max_s = self.max_s.max(s);
    }

    /// The `q` quantile (0–1) in ms: the geometric middle of its bin, capped at the maximum;
    /// 0 when empty.
    pub fn quantile_ms(&self, q: f64) -> f64 {
        if self.n == 0 {
            return 0.0;
        }
        let rank = ((q.clamp(0.0, 1.0) * self.n as f64).ceil() as u64).max(1);
        let mut seen = 0;
        for (bin, &c) in self.counts.iter().enumerate() {
            seen += c;
            if seen >= rank {
                let upper = MIN_S * BIN_RATIO.powi(bin as i32);
                let middle = if bin == 0 { upper } else { upper / BIN_RATIO.sqrt() };
                return middle.min(self.max_s) * 1e3;
            }
        }
        self.max_s * 1e3
    }

    pub fn max_ms(&self) -> f64 {
        self.max_s * 1e3
    }

    /// `{p50, p99, max, n}` in ms.
    pub fn summary(&self) -> Value {
        json!({
            "p50": self.quantile_ms(0.5),
            "p99": self.quantile_ms(0.99),
            "max": self.max_ms(),
            "n": self.n,
        })
    }
}

/// The stages of one tick, in order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    /// Polling the feature subscriber and applying the policy.
    FeatureRead,
    /// SceneFrame (and feature) → tensors.
    Inputs,
    /// The network's scene encoder.
    Encode,
    /// The network's decoder levels and planning head.
    Decode,
    /// Path projection and speed profile.
    PostProcess,
    /// The trajectory validator and the protocol check.
    Validate,
    /// Writing the sample into shared memory.
    Publish,
}

impl Stage {
    pub const ALL: [Stage; 7] = [
        Stage::FeatureRead,
        Stage::Inputs,
        Stage::Encode,
        Stage::Decode,
        Stage::PostProcess,
        Stage::Validate,
        Stage::Publish,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Stage::FeatureRead => "feature_read",
            Stage::Inputs => "inputs",
            Stage::Encode => "encode",
            Stage::Decode => "decode",
            Stage::PostProcess => "postprocess",
            Stage::Validate => "validate",
            Stage::Publish => "publish",
        }
    }
}

/// Why a published trajectory is not the network's own post-processed plan.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fallback {
    /// The network failed; the validator's comfortable stop was sent.
    NetworkError,
    /// The post-processing could not optimise and sent its comfortable stop.
    PostProcess,
    /// The validator rejected the plan and republished the last valid one, shifted.
    Republished,
    /// The validator rejected the plan and sent a comfortable stop.
    Stopped,
    /// The validated plan still failed the protocol's check; a comfortable stop was sent.
    ProtocolCheck,
}

impl Fallback {
    pub const ALL: [Fallback; 5] = [
        Fallback::NetworkError,
        Fallback::PostProcess,
        Fallback::Republished,
        Fallback::Stopped,
        Fallback::ProtocolCheck,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Fallback::NetworkError => "network_error",
            Fallback::PostProcess => "postprocess",
            Fallback::Republished => "republished_last",
            Fallback::Stopped => "comfortable_stop",
            Fallback::ProtocolCheck => "protocol_check",
        }
    }
}

/// Everything the daemon counts.
#[derive(Debug, Clone, Default)]
pub struct DaemonStats {
    /// Planning ticks (one published or withheld answer each).
    pub ticks: u64,
    pub deadline_misses: u64,
    /// Ticks whose trajectory was a fallback of any kind.
    pub fallback_ticks: u64,
    /// Per [`Fallback`] (a tick may count in more than one).
    pub fallbacks: [u64; 5],
    /// Validator failures by kind (the library's names).
    pub validator_failures: Vec<(&'static str, u64)>,
    pub injected: u64,
    /// Per [`Rejection`].
    pub not_injected: [u64; Rejection::ALL.len()],
    pub frames_received: u64,
    pub frames_invalid: u64,
    pub features_received: u64,
    pub features_invalid: u64,
    pub published: u64,
    /// Ticks whose answer was withheld because not even the stop passed the protocol check.
    pub withheld: u64,
    pub errors: u64,
    pub publish_errors: u64,
    pub receive_errors: u64,
    pub health_published: u64,
    pub health_errors: u64,
    /// Real-time mode: timer slots without a new frame, and slots lost to overruns.
    pub idle_slots: u64,
    pub skipped_slots: u64,
    /// Real-time slots moved earlier to follow the frames' phase.
    pub phase_shifts: u64,
    pub tick: Histogram,
    pub stages: [Histogram; Stage::ALL.len()],
    /// Age of the injected feature.
    pub feature_age: Histogram,
    pub last_error: String,
}

impl DaemonStats {
    pub fn stage(&mut self, s: Stage, d: Duration) {
        self.stages[s as usize].record(d);
    }

    pub fn not_injected_total(&self) -> u64 {
        self.not_injected.iter().sum()
    }

    pub fn error(&mut self, message: String) {
        self.errors += 1;
        self.last_error = message;
    }

    /// The `--stats-out` object.
    pub fn to_json(&self, mode: &str, weights: &str, budget_ms: u64, uptime_s: f64) -> Value {
        let mut stage_ms = serde_json::Map::new();
        for s in Stage::ALL {
            let h = &self.stages[s as usize];
            stage_ms.insert(s.name().into(), json!({ "p50": h.quantile_ms(0.5), "p99": h.quantile_ms(0.99) }));
        }
        let mut by_fallback = serde_json::Map::new();
        for f in Fallback::ALL {
            by_fallback.insert(f.name().into(), json!(self.fallbacks[f as usize]));
        }
        by_fallback.insert("ticks".into(), json!(self.fallback_ticks));
        let mut not_injected = serde_json::Map::new();
        for r in Rejection::ALL {
            not_injected.insert(r.name().into(), json!(self.not_injected[r.index()]));
        }
        not_injected.insert("total".into(), json!(self.not_injected_total()));
        let validator: serde_json::Map<String, Value> =
            self.validator_failures.iter().map(|(k, n)| ((*k).to_string(), json!(n))).collect();
        json!({
            "mode": mode,
            "weights": weights,
            "uptime_s": uptime_s,
            "tick_budget_ms": budget_ms,
            "ticks": self.ticks,
            "deadline_misses": self.deadline_misses,
            "published": self.published,
            "withheld": self.withheld,
            "fallbacks": by_fallback,
            "validator_failures": validator,
            "injected": self.injected,
            "not_injected": not_injected,
            "frames": { "received": self.frames_received, "invalid": self.frames_invalid },
            "features": { "received": self.features_received, "invalid": self.features_invalid },
            "real_time": {
                "idle_slots": self.idle_slots,
                "skipped_slots": self.skipped_slots,
                "phase_shifts": self.phase_shifts,
            },
            "tick_ms": self.tick.summary(),
            "stage_ms": stage_ms,
            "feature_age_ms": { "p50": self.feature_age.quantile_ms(0.5), "p99": self.feature_age.quantile_ms(0.99) },
            "errors": {
                "total": self.errors,
                "publish": self.publish_errors,
                "receive": self.receive_errors,
                "health": self.health_errors,
                "last": self.last_error,
            },
            "health_published": self.health_published,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_quantiles_are_within_a_bin() {
        let mut h = Histogram::default();
        assert_eq!((h.quantile_ms(0.5), h.max_ms()), (0.0, 0.0));
        for ms in 1..=100u64 {
            h.record(Duration::from_millis(ms));
        }
        let p50 = h.quantile_ms(0.5);
        assert!((p50 - 50.0).abs() <= 50.0 * 0.02, "{p50}");
        let p99 = h.quantile_ms(0.99);
        assert!((p99 - 99.0).abs() <= 99.0 * 0.02, "{p99}");
        assert_eq!(h.max_ms(), 100.0);
        assert!(h.quantile_ms(1.0) <= 100.0);
        // Out of range both ways lands in the end bins without panicking.
        h.record(Duration::ZERO);
        h.record(Duration::from_secs(1000));
        assert_eq!(h.n, 102);
        assert_eq!(h.max_ms(), 1e6);
    }

    #[test]
    fn json_has_every_reason_and_stage() {
        let mut s = DaemonStats { ticks: 3, injected: 1, ..DaemonStats::default() };
        s.not_injected[Rejection::Stale.index()] = 2;
        s.fallbacks[Fallback::Stopped as usize] = 1;
        s.stage(Stage::Encode, Duration::from_millis(4));
        let v = s.to_json("lock-step", "fresh", 100, 1.0);
        assert_eq!(v["not_injected"]["stale"], 2);
        assert_eq!(v["not_injected"]["total"], 2);
        assert_eq!(v["fallbacks"]["comfortable_stop"], 1);
        assert!(v["stage_ms"]["encode"]["p50"].as_f64().unwrap() > 3.9);
        for st in Stage::ALL {
            assert!(v["stage_ms"][st.name()].is_object());
        }
    }
}
