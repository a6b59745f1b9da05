//! [`InstructionCommand`]: a command typed or spoken by a human operator.
//!
//! Commands are events, not state: they travel on a lossless ordered queue
//! ([`crate::transport::QueuePublisher`]), and the receiver detects gaps in `seq`.

use crate::dims::COMMAND_TEXT_BYTES;
use crate::error::{ProtocolError, Result, check_range};
use crate::limits::{MAX_COMMAND_DISTANCE_M, MAX_COMMAND_SPEED_MPS, MAX_COMMAND_TTL_S};
use crate::text::FixedText;
use iceoryx2::prelude::ZeroCopySend;

/// What the operator asks for. The wire carries the `u32` code.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum InstructionKind {
    /// Withdraw every earlier command and follow the route again.
    Clear = 0,
    /// Come to a stop and stay stopped until resumed.
    Stop = 1,
    /// Turn left at the next junction (or `distance_m` ahead).
    TurnLeft = 2,
    /// Turn right at the next junction (or `distance_m` ahead).
    TurnRight = 3,
    /// Go straight through the next junction (or `distance_m` ahead).
    GoStraight = 4,
    /// Drive on after a stop.
    Resume = 5,
    /// Change to the lane on the left (now, or `distance_m` ahead).
    LaneChangeLeft = 6,
    /// Change to the lane on the right (now, or `distance_m` ahead).
    LaneChangeRight = 7,
    /// Free text for the LLM, nothing else.
    Say = 8,
    /// Drive at a target speed (`target_speed_mps`), within the speed limit.
    SetSpeed = 9,
}

impl InstructionKind {
    /// Every kind, in code order.
    pub const ALL: [InstructionKind; 10] = [
        InstructionKind::Clear,
        InstructionKind::Stop,
        InstructionKind::TurnLeft,
        InstructionKind::TurnRight,
        InstructionKind::GoStraight,
        InstructionKind::Resume,
        InstructionKind::LaneChangeLeft,
        InstructionKind::LaneChangeRight,
        InstructionKind::Say,
        InstructionKind::SetSpeed,
    ];

    /// The wire code.
    pub const fn code(self) -> u32 {
        self as u32
    }

    /// The kind with this wire code.
    pub fn from_code(code: u32) -> Option<Self> {
        Self::ALL.into_iter().find(|c| c.code() == code)
    }

    /// Whether a distance ahead ("in 30 m") makes sense for this kind.
    pub const fn takes_distance(self) -> bool {
        matches!(
            self,
            InstructionKind::TurnLeft
                | InstructionKind::TurnRight
                | InstructionKind::LaneChangeLeft
                | InstructionKind::LaneChangeRight
        )
    }

    /// Stable lower-case name (JSON views, logs, command line).
    pub const fn name(self) -> &'static str {
        match self {
            InstructionKind::Clear => "clear",
            InstructionKind::Stop => "stop",
            InstructionKind::TurnLeft => "turn-left",
            InstructionKind::TurnRight => "turn-right",
            InstructionKind::GoStraight => "straight",
            InstructionKind::Resume => "resume",
            InstructionKind::LaneChangeLeft => "lane-change-left",
            InstructionKind::LaneChangeRight => "lane-change-right",
            InstructionKind::Say => "say",
            InstructionKind::SetSpeed => "set-speed",
        }
    }
}

/// Bits of [`InstructionCommand::flags`].
pub mod command_flags {
    /// `distance_m` is set: the command applies that far ahead.
    pub const HAS_DISTANCE: u32 = 1 << 0;
    /// `target_speed_mps` is set ([`super::InstructionKind::SetSpeed`] only, and always there).
    pub const HAS_TARGET_SPEED: u32 = 1 << 1;
    /// Every defined bit; a flags word with any other bit set is rejected.
    pub const ALL: u32 = HAS_DISTANCE | HAS_TARGET_SPEED;
}

/// One operator command.
///
/// Invariants checked by [`InstructionCommand::validate`]: a known `kind`; a distance only on
/// turns and lane changes; `ttl_s` finite in `[0, MAX_COMMAND_TTL_S]`; text only on
/// [`InstructionKind::Say`], which must carry some; the text valid UTF-8 with zero padding.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, bincode::Encode, bincode::Decode)]
#[type_name("AsyncDriverInstructionCommandV2")]
pub struct InstructionCommand {
    /// Strictly increasing per issuer; the receiver counts gaps.
    pub seq: u64,
    /// Wall-clock time the command was issued and published (µs since the UNIX epoch).
    pub timestamp_us: u64,
    /// [`InstructionKind`] code.
    pub kind: u32,
    /// [`command_flags`] bits.
    pub flags: u32,
    /// Distance ahead at which the command applies (m); 0 unless flagged.
    pub distance_m: f32,
    /// How long the command holds (s); 0 = until replaced, cleared or resumed.
    pub ttl_s: f32,
    /// The operator's words ([`InstructionKind::Say`] only).
    pub text: FixedText<COMMAND_TEXT_BYTES>,
    /// Target speed (m/s) of [`InstructionKind::SetSpeed`]; 0 unless flagged.
    pub target_speed_mps: f32,
}

/// Size of an [`InstructionCommand`] on the wire (checked at compile time).
pub const INSTRUCTION_COMMAND_BYTES: usize = 296;
const _: () = assert!(core::mem::size_of::<InstructionCommand>() == INSTRUCTION_COMMAND_BYTES);

const US_PER_S: f64 = 1e6;

impl InstructionCommand {
    /// All fields zero (a `Clear` with seq 0).
    pub const fn zeroed() -> Self {
        Self {
            seq: 0,
            timestamp_us: 0,
            kind: 0,
            flags: 0,
            distance_m: 0.0,
            ttl_s: 0.0,
            text: FixedText::zeroed(),
            target_speed_mps: 0.0,
        }
    }

    /// A checked `set-speed` command: drive at `target_mps` (m/s).
    pub fn set_speed(seq: u64, timestamp_us: u64, target_mps: f32, ttl_s: f32) -> Result<Self> {
        let mut c = Self::zeroed();
        c.seq = seq;
        c.timestamp_us = timestamp_us;
        c.kind = InstructionKind::SetSpeed.code();
        c.flags = command_flags::HAS_TARGET_SPEED;
        c.target_speed_mps = target_mps;
        c.ttl_s = ttl_s;
        c.validate()?;
        Ok(c)
    }

    /// The target speed of a `set-speed` command (m/s).
    pub fn target_speed(&self) -> Option<f32> {
        (self.flags & command_flags::HAS_TARGET_SPEED != 0).then_some(self.target_speed_mps)
    }

    /// A checked command. `text` longer than [`COMMAND_TEXT_BYTES`] is an error
    /// ([`ProtocolError::TextTooLong`]), never cut; so is every breach of the invariants.
    pub fn new(
        seq: u64,
        timestamp_us: u64,
        kind: InstructionKind,
        distance_m: Option<f32>,
        ttl_s: f32,
        text: Option<&str>,
    ) -> Result<Self> {
        let mut c = Self::zeroed();
        c.seq = seq;
        c.timestamp_us = timestamp_us;
        c.kind = kind.code();
        if let Some(d) = distance_m {
            c.flags |= command_flags::HAS_DISTANCE;
            c.distance_m = d;
        }
        c.ttl_s = ttl_s;
        if let Some(t) = text {
            c.text.set(t, "text")?;
        }
        c.validate()?;
        Ok(c)
    }

    /// The decoded kind (checked).
    pub fn kind(&self) -> Result<InstructionKind> {
        InstructionKind::from_code(self.kind).ok_or(ProtocolError::UnknownCode { field: "kind", value: self.kind })
    }

    /// The distance ahead (m) when flagged.
    pub fn distance(&self) -> Option<f32> {
        (self.flags & command_flags::HAS_DISTANCE != 0).then_some(self.distance_m)
    }

    /// The free text (checked); empty for every kind but `Say`.
    pub fn text(&self) -> Result<&str> {
        self.text.as_str("text")
    }

    /// Wall-clock expiry (µs since the UNIX epoch); `None` for "until replaced".
    pub fn expires_us(&self) -> Option<u64> {
        (self.ttl_s > 0.0).then(|| self.timestamp_us.saturating_add((self.ttl_s as f64 * US_PER_S) as u64))
    }

    /// Whether the command no longer holds at wall-clock time `now_us`.
    pub fn expired_at(&self, now_us: u64) -> bool {
        self.expires_us().is_some_and(|end| now_us >= end)
    }

    /// The command as an English phrase for the LLM prompt, e.g. `turn left in 30 meters`.
    pub fn phrase(&self) -> Result<String> {
        let kind = self.kind()?;
        let base = match kind {
            InstructionKind::Clear => "follow the route",
            InstructionKind::Stop => "stop",
            InstructionKind::Resume => "resume driving",
            InstructionKind::TurnLeft => "turn left",
            InstructionKind::TurnRight => "turn right",
            InstructionKind::GoStraight => "go straight",
            InstructionKind::LaneChangeLeft => "change to the left lane",
            InstructionKind::LaneChangeRight => "change to the right lane",
            InstructionKind::Say => return Ok(self.text()?.to_string()),
            InstructionKind::SetSpeed => {
                let v = self.target_speed().unwrap_or(self.target_speed_mps);
                return Ok(format!("drive at {v:.1} meters per second"));
            }
        };
        Ok(match self.distance() {
            Some(d) => format!("{base} in {d:.1} meters"),
            None => base.to_string(),
        })
    }

    /// Checks the invariants listed on the type.
    pub fn validate(&self) -> Result<()> {
        let kind = self.kind()?;
        if self.flags & !command_flags::ALL != 0 {
            return Err(ProtocolError::UnknownCode { field: "flags", value: self.flags });
        }
        let max = if self.distance().is_some() && kind.takes_distance() { MAX_COMMAND_DISTANCE_M } else { 0.0 };
        check_range(self.distance_m as f64, 0.0, max, || "distance_m".into())?;
        if self.distance().is_some() && !kind.takes_distance() {
            return Err(ProtocolError::OutOfRange {
                field: "flags.has_distance".into(),
                value: 1.0,
                min: 0.0,
                max: 0.0,
            });
        }
        check_range(self.ttl_s as f64, 0.0, MAX_COMMAND_TTL_S, || "ttl_s".into())?;
        self.text.validate("text")?;
        let want_text = kind == InstructionKind::Say;
        if want_text == self.text.is_empty() {
            return Err(ProtocolError::InvalidCount {
                field: "text.len",
                value: self.text.len as u64,
                max: if want_text { COMMAND_TEXT_BYTES as u64 } else { 0 },
            });
        }
        let is_speed = kind == InstructionKind::SetSpeed;
        if self.target_speed().is_some() != is_speed {
            return Err(ProtocolError::OutOfRange {
                field: "flags.has_target_speed".into(),
                value: f64::from(u8::from(self.target_speed().is_some())),
                min: f64::from(u8::from(is_speed)),
                max: f64::from(u8::from(is_speed)),
            });
        }
        let max_speed = if is_speed { MAX_COMMAND_SPEED_MPS } else { 0.0 };
        check_range(self.target_speed_mps as f64, 0.0, max_speed, || "target_speed_mps".into())?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_round_trip_and_names_are_unique() {
        for c in InstructionKind::ALL {
            assert_eq!(InstructionKind::from_code(c.code()), Some(c));
        }
        let mut names: Vec<_> = InstructionKind::ALL.iter().map(|k| k.name()).collect();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), InstructionKind::ALL.len());
        assert_eq!(InstructionKind::from_code(10), None);
    }

    #[test]
    fn constructor_checks_every_field() {
        let i = InstructionCommand::new(1, 2_000_000, InstructionKind::TurnLeft, Some(25.0), 10.0, None).unwrap();
        assert_eq!(i.kind().unwrap(), InstructionKind::TurnLeft);
        assert_eq!(i.distance(), Some(25.0));
        assert_eq!(i.phrase().unwrap(), "turn left in 25.0 meters");
        assert_eq!(i.expires_us(), Some(12_000_000));
        assert!(!i.expired_at(11_999_999) && i.expired_at(12_000_000));
        let stop = InstructionCommand::new(2, 5, InstructionKind::Stop, None, 0.0, None).unwrap();
        assert_eq!((stop.expires_us(), stop.expired_at(u64::MAX)), (None, false));
        let say = InstructionCommand::new(3, 5, InstructionKind::Say, None, 0.0, Some("mind the cyclist")).unwrap();
        assert_eq!(say.text().unwrap(), "mind the cyclist");
        assert_eq!(say.phrase().unwrap(), "mind the cyclist");

        let long = "x".repeat(COMMAND_TEXT_BYTES + 1);
        assert!(matches!(
            InstructionCommand::new(4, 5, InstructionKind::Say, None, 0.0, Some(&long)),
            Err(ProtocolError::TextTooLong { field: "text", len: 257, capacity: 256 })
        ));
        let exact = "y".repeat(COMMAND_TEXT_BYTES);
        assert!(InstructionCommand::new(4, 5, InstructionKind::Say, None, 0.0, Some(&exact)).is_ok());
        // Distances only on turns and lane changes; text only on `say`, which needs some.
        assert!(InstructionCommand::new(5, 5, InstructionKind::Stop, Some(3.0), 0.0, None).is_err());
        assert!(InstructionCommand::new(5, 5, InstructionKind::Stop, None, 0.0, Some("hi")).is_err());
        assert!(InstructionCommand::new(5, 5, InstructionKind::Say, None, 0.0, Some("")).is_err());
        for bad_ttl in [-1.0, f32::NAN, f32::INFINITY, 1e6] {
            assert!(InstructionCommand::new(5, 5, InstructionKind::Stop, None, bad_ttl, None).is_err(), "{bad_ttl}");
        }
        for bad_d in [-1.0, f32::NAN, 5000.0] {
            assert!(InstructionCommand::new(5, 5, InstructionKind::TurnRight, Some(bad_d), 0.0, None).is_err());
        }
    }

    #[test]
    fn validate_names_the_field() {
        let i = InstructionCommand::new(1, 2, InstructionKind::LaneChangeRight, Some(40.0), 0.0, None).unwrap();
        let mut bad = i;
        bad.kind = 99;
        assert!(matches!(bad.validate(), Err(ProtocolError::UnknownCode { field: "kind", value: 99 })));
        let mut unflagged = i;
        unflagged.flags = 0;
        assert!(matches!(unflagged.validate(), Err(ProtocolError::OutOfRange { field, .. }) if field == "distance_m"));
        let mut nan = i;
        nan.ttl_s = f32::NAN;
        assert!(matches!(nan.validate(), Err(ProtocolError::NonFinite { field, .. }) if field == "ttl_s"));
        let mut utf = InstructionCommand::new(1, 2, InstructionKind::Say, None, 0.0, Some("ok")).unwrap();
        utf.text.bytes[0] = 0xff;
        assert!(matches!(utf.validate(), Err(ProtocolError::InvalidUtf8 { field: "text", .. })));
        let mut stray_speed = i;
        stray_speed.target_speed_mps = 3.0;
        assert!(
            matches!(stray_speed.validate(), Err(ProtocolError::OutOfRange { field, .. }) if field == "target_speed_mps")
        );
    }

    #[test]
    fn set_speed_carries_a_checked_target() {
        let c = InstructionCommand::set_speed(7, 5, 5.0, 0.0).unwrap();
        assert_eq!(c.kind().unwrap(), InstructionKind::SetSpeed);
        assert_eq!(c.target_speed(), Some(5.0));
        assert_eq!(c.phrase().unwrap(), "drive at 5.0 meters per second");
        for bad in [-1.0, f32::NAN, f32::INFINITY, 100.0] {
            assert!(InstructionCommand::set_speed(7, 5, bad, 0.0).is_err(), "{bad}");
        }
        // Without its target (the plain constructor) it is refused.
        assert!(InstructionCommand::new(7, 5, InstructionKind::SetSpeed, None, 0.0, None).is_err());
        let mut unflagged = c;
        unflagged.flags = 0;
        assert!(unflagged.validate().is_err());
    }
}
