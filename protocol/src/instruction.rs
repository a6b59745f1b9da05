//! [`OperatorInstruction`]: a command typed or spoken by a human operator.

use crate::error::{ProtocolError, Result, check_range};
use crate::limits::MAX_COMMAND_DISTANCE_M;
use iceoryx2::prelude::ZeroCopySend;

/// What the operator asks for. The wire carries the `u32` code.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum OperatorCommand {
    /// Withdraw the previous command and follow the route again.
    Clear = 0,
    Stop = 1,
    TurnLeft = 2,
    TurnRight = 3,
    GoStraight = 4,
}

impl OperatorCommand {
    pub const ALL: [OperatorCommand; 5] = [
        OperatorCommand::Clear,
        OperatorCommand::Stop,
        OperatorCommand::TurnLeft,
        OperatorCommand::TurnRight,
        OperatorCommand::GoStraight,
    ];

    pub const fn code(self) -> u32 {
        self as u32
    }

    pub fn from_code(code: u32) -> Option<Self> {
        Self::ALL.into_iter().find(|c| c.code() == code)
    }
}

/// Bits of [`OperatorInstruction::flags`].
pub mod instruction_flags {
    /// `distance_m` is set: the command applies that far ahead.
    pub const HAS_DISTANCE: u32 = 1 << 0;
    pub const ALL: u32 = HAS_DISTANCE;
}

#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, bincode::Encode, bincode::Decode)]
#[type_name("AsyncDriverOperatorInstructionV1")]
pub struct OperatorInstruction {
    pub seq: u64,
    /// Wall-clock time the command was given (µs since the UNIX epoch).
    pub timestamp_us: u64,
    /// [`OperatorCommand`] code.
    pub command: u32,
    /// [`instruction_flags`] bits.
    pub flags: u32,
    /// Distance ahead at which the command applies (m); 0 unless flagged.
    pub distance_m: f32,
    _reserved: u32,
}

pub const OPERATOR_INSTRUCTION_BYTES: usize = 32;
const _: () = assert!(core::mem::size_of::<OperatorInstruction>() == OPERATOR_INSTRUCTION_BYTES);

impl OperatorInstruction {
    pub const fn zeroed() -> Self {
        Self { seq: 0, timestamp_us: 0, command: 0, flags: 0, distance_m: 0.0, _reserved: 0 }
    }

    pub fn new(seq: u64, timestamp_us: u64, command: OperatorCommand, distance_m: Option<f32>) -> Self {
        Self {
            seq,
            timestamp_us,
            command: command.code(),
            flags: if distance_m.is_some() { instruction_flags::HAS_DISTANCE } else { 0 },
            distance_m: distance_m.unwrap_or(0.0),
            _reserved: 0,
        }
    }

    /// The decoded command (checked).
    pub fn command(&self) -> Result<OperatorCommand> {
        OperatorCommand::from_code(self.command)
            .ok_or(ProtocolError::UnknownCode { field: "command", value: self.command })
    }

    pub fn distance(&self) -> Option<f32> {
        (self.flags & instruction_flags::HAS_DISTANCE != 0).then_some(self.distance_m)
    }

    pub fn validate(&self) -> Result<()> {
        self.command()?;
        if self.flags & !instruction_flags::ALL != 0 {
            return Err(ProtocolError::UnknownCode { field: "flags", value: self.flags });
        }
        let max = if self.distance().is_some() { MAX_COMMAND_DISTANCE_M } else { 0.0 };
        check_range(self.distance_m as f64, 0.0, max, || "distance_m".into())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_and_validation() {
        for c in OperatorCommand::ALL {
            assert_eq!(OperatorCommand::from_code(c.code()), Some(c));
        }
        let i = OperatorInstruction::new(1, 2, OperatorCommand::TurnLeft, Some(25.0));
        i.validate().unwrap();
        assert_eq!(i.command().unwrap(), OperatorCommand::TurnLeft);
        assert_eq!(i.distance(), Some(25.0));
        OperatorInstruction::new(1, 2, OperatorCommand::Stop, None).validate().unwrap();
        let mut bad = i;
        bad.command = 9;
        assert!(matches!(bad.validate(), Err(ProtocolError::UnknownCode { field: "command", value: 9 })));
        let mut far = i;
        far.distance_m = 5000.0;
        assert!(matches!(far.validate(), Err(ProtocolError::OutOfRange { .. })));
        let mut unflagged = OperatorInstruction::new(1, 2, OperatorCommand::Stop, None);
        unflagged.distance_m = 3.0;
        assert!(unflagged.validate().is_err());
        let mut nan = i;
        nan.distance_m = f32::NAN;
        assert!(matches!(nan.validate(), Err(ProtocolError::NonFinite { .. })));
    }
}
