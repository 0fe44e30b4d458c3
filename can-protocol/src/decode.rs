//! The one error type of every CANopen message decoder.
//!
//! Decoders take a [`CanFrame`](crate::CanFrame) that came off the bus and either return a
//! typed message or say exactly what was wrong with it. They never panic.

use crate::frame::CanId;

/// Why a frame is not the message a decoder expected.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    /// The frame's id is not this message's COB-ID.
    #[error("{what}: CAN id {got} is not COB-ID 0x{expected:03X}")]
    WrongId {
        /// Which message was being decoded.
        what: &'static str,
        /// The COB-ID it lives on.
        expected: u16,
        /// The id the frame had.
        got: CanId,
    },
    /// The frame does not have the number of data bytes this message has.
    #[error("{what}: {got} data bytes, expected {expected}")]
    WrongLength {
        /// Which message was being decoded.
        what: &'static str,
        /// The allowed length(s), as text (`"8"`, `"0 or 1"`).
        expected: &'static str,
        /// The frame's length.
        got: u8,
    },
    /// A remote frame where a data frame was expected.
    #[error("{what}: remote frame where a data frame was expected")]
    Remote {
        /// Which message was being decoded.
        what: &'static str,
    },
    /// A field holds a value the protocol does not define.
    #[error("{what}: {field} = 0x{value:X} is not defined")]
    BadValue {
        /// Which message was being decoded.
        what: &'static str,
        /// The field.
        field: &'static str,
        /// Its value.
        value: u32,
    },
}

/// Checks id, data-frame-ness and the allowed lengths; returns the data on success.
pub(crate) fn expect<'a>(
    frame: &'a crate::CanFrame,
    what: &'static str,
    cob_id: u16,
    lengths: &[u8],
    expected: &'static str,
) -> Result<&'a [u8], DecodeError> {
    if frame.id() != CanId::Standard(cob_id) {
        return Err(DecodeError::WrongId {
            what,
            expected: cob_id,
            got: frame.id(),
        });
    }
    if frame.is_remote() {
        return Err(DecodeError::Remote { what });
    }
    if !lengths.contains(&frame.dlc()) {
        return Err(DecodeError::WrongLength {
            what,
            expected,
            got: frame.dlc(),
        });
    }
    Ok(frame.data())
}
