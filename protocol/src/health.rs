//! [`Health`]: a process's periodic status report.

use crate::dims::HEALTH_TEXT_BYTES;
use crate::error::{ProtocolError, Result};
use crate::text::FixedText;
use iceoryx2::prelude::ZeroCopySend;

/// Which process reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum Component {
    /// The closed-loop simulator (`asyncdriver-sim`).
    Simulator = 0,
    /// The real-time planner daemon (`asyncdriver-planner`).
    Planner = 1,
    /// The LLM feature daemon (`asyncdriver-llm`).
    LlmDaemon = 2,
    /// The operator's command line (`asyncdriver-ctl`).
    Operator = 3,
    /// The simulator-to-daemons bridge.
    Bridge = 4,
}

impl Component {
    /// Every component, in code order.
    pub const ALL: [Component; 5] =
        [Component::Simulator, Component::Planner, Component::LlmDaemon, Component::Operator, Component::Bridge];

    /// The component with this wire code.
    pub fn from_code(code: u32) -> Option<Self> {
        Self::ALL.into_iter().find(|c| *c as u32 == code)
    }
}

/// Overall condition of the reporting process.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum HealthState {
    /// Working normally.
    Ok = 0,
    /// Working, but on a fallback (stale feature, missed deadlines).
    Degraded = 1,
    /// Not working (the last error says why).
    Failed = 2,
    /// Shutting down (SIGTERM received).
    Stopping = 3,
}

impl HealthState {
    /// Every state, in code order.
    pub const ALL: [HealthState; 4] =
        [HealthState::Ok, HealthState::Degraded, HealthState::Failed, HealthState::Stopping];

    /// The state with this wire code.
    pub fn from_code(code: u32) -> Option<Self> {
        Self::ALL.into_iter().find(|c| *c as u32 == code)
    }
}

/// Bits of [`Health::flags`].
pub mod health_flags {
    /// `feature_age_us` is meaningful (a feature has been received).
    pub const HAS_FEATURE: u32 = 1 << 0;
    /// The planner's stop guard holds an operator's `stop` in force.
    pub const STOP_GUARD_ACTIVE: u32 = 1 << 1;
    /// Every defined bit; a flags word with any other bit set is rejected.
    pub const ALL: u32 = HAS_FEATURE | STOP_GUARD_ACTIVE;
}

/// Counters since the process started, and its last error.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, bincode::Encode, bincode::Decode)]
#[type_name("AsyncDriverHealthV2")]
pub struct Health {
    /// Publisher's sequence number, increasing by one per report.
    pub seq: u64,
    /// Wall-clock publish time (µs since the UNIX epoch).
    pub timestamp_us: u64,
    /// Time since the process started (µs).
    pub uptime_us: u64,
    /// Ticks (planning cycles, scenes, LLM runs) completed.
    pub ticks: u64,
    /// Ticks that missed their deadline.
    pub deadline_misses: u64,
    /// Ticks served by a fallback (last valid trajectory, rule-based plan, stale feature).
    pub fallbacks: u64,
    /// Errors of any kind.
    pub errors: u64,
    /// Received messages that failed `validate()`.
    pub invalid_messages: u64,
    /// Age of the newest instruction feature at the last tick (µs).
    pub feature_age_us: u64,
    /// Duration of the last tick (µs).
    pub last_tick_us: u32,
    /// [`Component`] code.
    pub component: u32,
    /// [`HealthState`] code.
    pub state: u32,
    /// [`health_flags`] bits.
    pub flags: u32,
    /// The last error message (may be empty).
    pub last_error: FixedText<HEALTH_TEXT_BYTES>,
    /// The planner's largest injection gate, max |tanh(g)| over its Adaptive Injection Blocks
    /// (0: no block, or every gate zero, so an injected feature changes nothing); 0 for other
    /// components.
    pub injection_gate: f32,
}

/// Size of a [`Health`] on the wire (checked at compile time).
pub const HEALTH_BYTES: usize = 224;
const _: () = assert!(core::mem::size_of::<Health>() == HEALTH_BYTES);

impl Health {
    /// All fields zero.
    pub const fn zeroed() -> Self {
        Self {
            seq: 0,
            timestamp_us: 0,
            uptime_us: 0,
            ticks: 0,
            deadline_misses: 0,
            fallbacks: 0,
            errors: 0,
            invalid_messages: 0,
            feature_age_us: 0,
            last_tick_us: 0,
            component: 0,
            state: 0,
            flags: 0,
            last_error: FixedText::zeroed(),
            injection_gate: 0.0,
        }
    }

    /// A report of `component` in `state`, every counter zero.
    pub fn new(component: Component, state: HealthState) -> Self {
        Self { component: component as u32, state: state as u32, ..Self::zeroed() }
    }

    /// The reporting component; an unknown code is an error.
    pub fn component(&self) -> Result<Component> {
        Component::from_code(self.component)
            .ok_or(ProtocolError::UnknownCode { field: "component", value: self.component })
    }

    /// The reported state; an unknown code is an error.
    pub fn state(&self) -> Result<HealthState> {
        HealthState::from_code(self.state).ok_or(ProtocolError::UnknownCode { field: "state", value: self.state })
    }

    /// Sets the last error, cut to the capacity at a character boundary.
    pub fn set_last_error(&mut self, message: &str) {
        self.last_error = FixedText::new_truncated(message);
    }

    /// Checks codes, counters' consistency (misses and fallbacks cannot exceed ticks) and text.
    pub fn validate(&self) -> Result<()> {
        self.component()?;
        self.state()?;
        if self.flags & !health_flags::ALL != 0 {
            return Err(ProtocolError::UnknownCode { field: "flags", value: self.flags });
        }
        for (field, v) in [("deadline_misses", self.deadline_misses), ("fallbacks", self.fallbacks)] {
            if v > self.ticks {
                return Err(ProtocolError::OutOfRange {
                    field: field.into(),
                    value: v as f64,
                    min: 0.0,
                    max: self.ticks as f64,
                });
            }
        }
        if self.flags & health_flags::HAS_FEATURE == 0 && self.feature_age_us != 0 {
            return Err(ProtocolError::PaddingNotZero { field: "feature_age_us".into() });
        }
        // NaN fails the range check too.
        if !(0.0..=1.0).contains(&self.injection_gate) {
            return Err(ProtocolError::OutOfRange {
                field: "injection_gate".into(),
                value: f64::from(self.injection_gate),
                min: 0.0,
                max: 1.0,
            });
        }
        self.last_error.validate("last_error")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn validation() {
        let mut h = Health::new(Component::Planner, HealthState::Degraded);
        h.ticks = 10;
        h.deadline_misses = 2;
        h.set_last_error("feature stale for 1.2 s");
        h.validate().unwrap();
        assert_eq!(h.component().unwrap(), Component::Planner);
        assert_eq!(h.last_error.as_str("last_error").unwrap(), "feature stale for 1.2 s");
        let mut bad = h;
        bad.state = 17;
        assert!(matches!(bad.validate(), Err(ProtocolError::UnknownCode { field: "state", .. })));
        let mut bad = h;
        bad.fallbacks = 11;
        assert!(matches!(bad.validate(), Err(ProtocolError::OutOfRange { .. })));
        for gate in [f32::NAN, -0.1, 1.5] {
            let mut bad = h;
            bad.injection_gate = gate;
            assert!(matches!(bad.validate(), Err(ProtocolError::OutOfRange { .. })), "gate {gate}");
        }
        let mut gated = h;
        gated.injection_gate = 0.04;
        gated.validate().unwrap();
        let mut bad = h;
        bad.last_error.bytes[0] = 0xff;
        assert!(matches!(bad.validate(), Err(ProtocolError::InvalidUtf8 { .. })));
        let long = "x".repeat(500);
        h.set_last_error(&long);
        assert_eq!(h.last_error.len as usize, HEALTH_TEXT_BYTES);
        h.validate().unwrap();
    }
}
