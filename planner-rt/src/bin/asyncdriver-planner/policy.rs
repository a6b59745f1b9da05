//! The injection policy: which instruction feature, if any, a tick uses.
//!
//! The planner never waits for the LLM. Each tick takes its own copy of the newest *valid*
//! feature (an invalid sample, e.g. one with NaN, is counted by the subscriber and never
//! replaces the copy) and injects it only when all of these hold:
//! 1. a feature has been received at all;
//! 2. the loaded network has Adaptive Injection Blocks (a GameFormer-only checkpoint loaded
//!    without `injection = true` has none: the feature is kept but cannot be used), and at
//!    least one of their gates is non-zero (with every gate at zero, as a GameFormer-only
//!    checkpoint loaded with `injection = true` has them, the injected term is exactly zero:
//!    such a tick does not count as injected);
//! 3. its `model_fingerprint` equals the configured `expected_fingerprint` (when one is set;
//!    by default every fingerprint is accepted, including 0 = unknown);
//! 4. the feature width the network was built for is the wire width
//!    ([`asyncdriver_protocol::dims::FEATURE_DIM`]); a checkpoint trained for another width
//!    never gets one;
//! 5. its age is at most `max_feature_age_ms`. The age is the larger of the time since this
//!    process received it and the wall-clock time since it was published: the first keeps
//!    counting after the LLM daemon dies, the second catches an old sample handed over from a
//!    publisher's history to a planner that just (re)started.
//!
//! Otherwise the tick plans without injection (GameFormer alone) and the first failing
//! condition is counted as the reason.

use asyncdriver_protocol::InstructionFeature;
use asyncdriver_protocol::dims::FEATURE_DIM;
use std::time::Duration;

/// Why a tick did not inject.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rejection {
    /// No valid feature has arrived yet.
    NoFeature,
    /// The network has no Adaptive Injection Block to take a feature.
    NoInjection,
    /// Every injection gate of the network is zero: the injected term would be zero.
    ZeroGates,
    /// From a model other than the expected one.
    Fingerprint,
    /// The network takes features of another width.
    FeatureSize,
    /// Older than the maximum age.
    Stale,
}

impl Rejection {
    pub const ALL: [Rejection; 6] = [
        Rejection::NoFeature,
        Rejection::NoInjection,
        Rejection::ZeroGates,
        Rejection::Fingerprint,
        Rejection::FeatureSize,
        Rejection::Stale,
    ];

    /// Whether the reason is the configuration rather than the feature (no LLM yet, or a
    /// network that takes no feature): such ticks are not degraded ones.
    pub fn is_by_design(self) -> bool {
        matches!(self, Rejection::NoFeature | Rejection::NoInjection | Rejection::ZeroGates)
    }

    pub fn name(self) -> &'static str {
        match self {
            Rejection::NoFeature => "no_feature",
            Rejection::NoInjection => "network_has_no_injection",
            Rejection::ZeroGates => "injection_gates_zero",
            Rejection::Fingerprint => "fingerprint",
            Rejection::FeatureSize => "feature_size",
            Rejection::Stale => "stale",
        }
    }

    pub fn index(self) -> usize {
        self as usize
    }
}

/// The policy's settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FeaturePolicy {
    pub max_age: Duration,
    pub expected_fingerprint: Option<u64>,
    /// The feature width of the loaded network.
    pub network_feature_dim: usize,
    /// Whether the loaded network has Adaptive Injection Blocks.
    pub network_has_injection: bool,
    /// Its largest |tanh(gate)| (0 without blocks).
    pub network_max_gate: f32,
}

/// A feature the tick may use, with its age.
#[derive(Debug, Clone, Copy)]
pub struct Candidate<'a> {
    pub feature: &'a InstructionFeature,
    /// Since this process received it.
    pub received_age: Duration,
    /// Wall clock now (µs since the UNIX epoch).
    pub now_us: u64,
}

impl Candidate<'_> {
    /// See the module docs, item 4.
    pub fn age(&self) -> Duration {
        let since_publish = Duration::from_micros(self.now_us.saturating_sub(self.feature.timestamp_us));
        self.received_age.max(since_publish)
    }
}

impl FeaturePolicy {
    /// `Ok(age)` to inject, or the reason not to.
    pub fn decide(&self, candidate: Option<&Candidate>) -> Result<Duration, Rejection> {
        let Some(c) = candidate else { return Err(Rejection::NoFeature) };
        if !self.network_has_injection {
            return Err(Rejection::NoInjection);
        }
        if self.network_max_gate <= 0.0 {
            return Err(Rejection::ZeroGates);
        }
        if self.expected_fingerprint.is_some_and(|fp| fp != c.feature.model_fingerprint) {
            return Err(Rejection::Fingerprint);
        }
        if self.network_feature_dim != FEATURE_DIM {
            return Err(Rejection::FeatureSize);
        }
        let age = c.age();
        if age > self.max_age {
            return Err(Rejection::Stale);
        }
        Ok(age)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const NOW_US: u64 = 1_000_000_000;

    fn feature(published_us_ago: u64, fingerprint: u64) -> InstructionFeature {
        let mut f = InstructionFeature::zeroed();
        f.timestamp_us = NOW_US - published_us_ago;
        f.model_fingerprint = fingerprint;
        f
    }

    fn policy() -> FeaturePolicy {
        FeaturePolicy {
            max_age: Duration::from_millis(500),
            expected_fingerprint: None,
            network_feature_dim: FEATURE_DIM,
            network_has_injection: true,
            network_max_gate: 0.03,
        }
    }

    #[test]
    fn each_condition_is_its_own_reason() {
        let p = policy();
        assert_eq!(p.decide(None), Err(Rejection::NoFeature));
        let fresh = feature(10_000, 7);
        let c = Candidate { feature: &fresh, received_age: Duration::from_millis(5), now_us: NOW_US };
        assert_eq!(p.decide(Some(&c)), Ok(Duration::from_millis(10)));
        let pinned = FeaturePolicy { expected_fingerprint: Some(8), ..p };
        assert_eq!(pinned.decide(Some(&c)), Err(Rejection::Fingerprint));
        let pinned_ok = FeaturePolicy { expected_fingerprint: Some(7), ..p };
        assert!(pinned_ok.decide(Some(&c)).is_ok());
        let narrow = FeaturePolicy { network_feature_dim: 12, ..p };
        assert_eq!(narrow.decide(Some(&c)), Err(Rejection::FeatureSize));
        let plain = FeaturePolicy { network_has_injection: false, network_max_gate: 0.0, ..p };
        assert_eq!(plain.decide(Some(&c)), Err(Rejection::NoInjection));
        let closed = FeaturePolicy { network_max_gate: 0.0, ..p };
        assert_eq!(closed.decide(Some(&c)), Err(Rejection::ZeroGates));
        assert!(Rejection::ZeroGates.is_by_design());
        assert_eq!(plain.decide(None), Err(Rejection::NoFeature));
    }

    #[test]
    fn age_is_the_older_of_receipt_and_publish_time() {
        let p = policy();
        // Received long ago (the LLM died), published "recently" by the clock: stale.
        let f = feature(1_000, 0);
        let c = Candidate { feature: &f, received_age: Duration::from_millis(600), now_us: NOW_US };
        assert_eq!(c.age(), Duration::from_millis(600));
        assert_eq!(p.decide(Some(&c)), Err(Rejection::Stale));
        // Just received from a history sample published 3 s ago: stale too.
        let old = feature(3_000_000, 0);
        let c = Candidate { feature: &old, received_age: Duration::ZERO, now_us: NOW_US };
        assert_eq!(p.decide(Some(&c)), Err(Rejection::Stale));
        // A publish time in the future (clock step) does not make it younger than its receipt.
        let future = feature(0, 0);
        let c = Candidate { feature: &future, received_age: Duration::from_millis(3), now_us: NOW_US - 50 };
        assert_eq!(c.age(), Duration::from_millis(3));
        // Exactly the maximum age is still injected.
        let edge = feature(500_000, 0);
        let c = Candidate { feature: &edge, received_age: Duration::ZERO, now_us: NOW_US };
        assert_eq!(p.decide(Some(&c)), Ok(Duration::from_millis(500)));
    }
}
