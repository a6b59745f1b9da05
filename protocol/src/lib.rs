//! The contract between AsyncDriver processes.
//!
//! Every message is `#[repr(C)]`, fixed size, `Copy`, owns no heap memory and derives iceoryx2's
//! `ZeroCopySend` with an explicit, versioned `type_name`, so that separately built binaries
//! agree on the type and a layout change is a new version. Each message has a `zeroed()`
//! constructor (large arrays have no `Default`) and a `validate()` that rejects non-finite,
//! implausible or inconsistent content with a [`ProtocolError`] naming the field.
//!
//! | message | topic | bytes |
//! |---|---|---|
//! | [`SceneFrame`] | `asyncdriver/scene` | [`SCENE_FRAME_BYTES`] |
//! | [`PlannedTrajectory`] | `asyncdriver/trajectory` | [`PLANNED_TRAJECTORY_BYTES`] |
//! | [`InstructionFeature`] | `asyncdriver/feature` | [`INSTRUCTION_FEATURE_BYTES`] |
//! | [`InstructionCommand`] | `asyncdriver/instruction` (ordered queue) | [`INSTRUCTION_COMMAND_BYTES`] |
//! | [`Health`] | `asyncdriver/health` | [`HEALTH_BYTES`] |
//!
//! Dimensions live in [`dims`], service names in [`services`], plausibility bounds in
//! [`limits`]; [`transport`] has newest-value pub/sub, the lossless command queue, stale-node
//! cleanup and the SIGTERM-aware wait, and [`record`] the bincode recording format. The
//! routing-instruction generator, which reads scenes but is no part of the contract, is the
//! crate `asyncdriver-routing`.

#![warn(missing_docs)]

pub mod clock;
pub mod dims;
pub mod error;
pub mod feature;
pub mod health;
pub mod instruction;
pub mod limits;
pub mod record;
pub mod scene;
pub mod services;
pub mod text;
pub mod trajectory;
pub mod transport;

pub use clock::unix_time_us;
pub use error::ProtocolError;
pub use feature::{AlignmentTelemetry, INSTRUCTION_FEATURE_BYTES, InstructionFeature, feature_flags};
pub use health::{Component, HEALTH_BYTES, Health, HealthState, health_flags};
pub use instruction::{INSTRUCTION_COMMAND_BYTES, InstructionCommand, InstructionKind, command_flags};
pub use scene::{RoutePoint, SCENE_FRAME_BYTES, SceneFrame, scene_flags};
pub use services::Topic;
pub use text::FixedText;
pub use trajectory::{PLANNED_TRAJECTORY_BYTES, PlanTiming, PlannedPose, PlannedTrajectory, plan_flags};

use iceoryx2::prelude::ZeroCopySend;

/// What every wire message provides: its topic, its checks, and the traits the transport and
/// the recorder need.
pub trait Message:
    Copy + core::fmt::Debug + ZeroCopySend + bincode::Encode + bincode::Decode<()> + Send + 'static
{
    /// The topic this message travels on.
    const TOPIC: Topic;
    /// The publisher's sequence number.
    fn seq(&self) -> u64;
    /// Wall-clock publish time (µs since the UNIX epoch).
    fn timestamp_us(&self) -> u64;
    /// See each message's `validate`.
    fn validate(&self) -> Result<(), ProtocolError>;
}

macro_rules! impl_message {
    ($t:ty, $topic:expr) => {
        impl Message for $t {
            const TOPIC: Topic = $topic;
            fn seq(&self) -> u64 {
                self.seq
            }
            fn timestamp_us(&self) -> u64 {
                self.timestamp_us
            }
            fn validate(&self) -> Result<(), ProtocolError> {
                <$t>::validate(self)
            }
        }
    };
}

impl_message!(SceneFrame, Topic::Scene);
impl_message!(PlannedTrajectory, Topic::Trajectory);
impl_message!(InstructionFeature, Topic::Feature);
impl_message!(InstructionCommand, Topic::Instruction);
impl_message!(Health, Topic::Health);
