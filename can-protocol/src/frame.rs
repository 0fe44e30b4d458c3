//! Classic CAN frames (ISO 11898-1): 11- or 29-bit identifier, data or remote, 0-8 bytes.
//!
//! [`CanFrame`] is the one frame type the whole workspace passes around. It is `Copy`, holds
//! its bytes inline and never allocates, so the cycle thread can use it freely. Conversion to
//! and from the `socketcan` crate's frames lives here too, so that only the SocketCAN backend
//! and this module know that crate's types.

use std::fmt;

use socketcan::{EmbeddedFrame, ExtendedId, Id, StandardId};

/// The largest 11-bit identifier.
pub const STANDARD_ID_MAX: u16 = 0x7FF;
/// The largest 29-bit identifier.
pub const EXTENDED_ID_MAX: u32 = 0x1FFF_FFFF;

/// A CAN identifier: 11-bit (base frame format) or 29-bit (extended frame format).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum CanId {
    /// 11-bit identifier, 0..=0x7FF.
    Standard(u16),
    /// 29-bit identifier, 0..=0x1FFF_FFFF.
    Extended(u32),
}

impl CanId {
    /// An 11-bit identifier, or an error if it does not fit in 11 bits.
    pub fn standard(raw: u16) -> Result<Self, FrameError> {
        if raw > STANDARD_ID_MAX {
            return Err(FrameError::StandardIdOutOfRange(raw.into()));
        }
        Ok(Self::Standard(raw))
    }

    /// A 29-bit identifier, or an error if it does not fit in 29 bits.
    pub fn extended(raw: u32) -> Result<Self, FrameError> {
        if raw > EXTENDED_ID_MAX {
            return Err(FrameError::ExtendedIdOutOfRange(raw));
        }
        Ok(Self::Extended(raw))
    }

    /// The raw identifier value, without any format flag.
    pub fn raw(self) -> u32 {
        match self {
            Self::Standard(id) => id.into(),
            Self::Extended(id) => id,
        }
    }

    /// True for a 29-bit identifier.
    pub fn is_extended(self) -> bool {
        matches!(self, Self::Extended(_))
    }
}

/// Short ASCII text built on the stack: a frame's `cansend` form (at most eight id
/// digits, '#', sixteen data digits) or an id. The text of every logged frame is built
/// here; `write!` with `{:02X}` per byte was a tenth of a logged lockstep cycle.
pub(crate) struct Text {
    bytes: [u8; 25],
    len: usize,
}

impl Text {
    fn new() -> Self {
        Self {
            bytes: [0; 25],
            len: 0,
        }
    }

    fn push(&mut self, byte: u8) {
        self.bytes[self.len] = byte;
        self.len += 1;
    }

    /// `value`'s low `digits` nibbles as upper-case hex, most significant first.
    fn hex(&mut self, value: u64, digits: usize) {
        const DIGITS: &[u8; 16] = b"0123456789ABCDEF";
        for i in (0..digits).rev() {
            self.push(DIGITS[((value >> (4 * i)) & 0xF) as usize]);
        }
    }

    /// The text (only ASCII is ever pushed, so it is always a `str`).
    pub(crate) fn as_str(&self) -> &str {
        std::str::from_utf8(&self.bytes[..self.len]).unwrap_or_default()
    }
}

impl CanId {
    /// can-utils style: three hex digits for 11-bit ids, eight for 29-bit ids.
    fn push_to(self, text: &mut Text) {
        let digits = if self.is_extended() { 8 } else { 3 };
        text.hex(u64::from(self.raw()), digits);
    }
}

impl fmt::Display for CanId {
    /// can-utils style: three hex digits for 11-bit ids, eight for 29-bit ids.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let mut text = Text::new();
        self.push_to(&mut text);
        f.write_str(text.as_str())
    }
}

/// Why a frame could not be built or converted.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    /// An 11-bit identifier above 0x7FF.
    #[error("11-bit CAN id 0x{0:X} is above 0x7FF")]
    StandardIdOutOfRange(u32),
    /// A 29-bit identifier above 0x1FFFFFFF.
    #[error("29-bit CAN id 0x{0:X} is above 0x1FFFFFFF")]
    ExtendedIdOutOfRange(u32),
    /// More than 8 data bytes, or a remote frame DLC above 8.
    #[error("a classic CAN frame carries at most 8 data bytes, not {0}")]
    TooLong(usize),
    /// The socket delivered an error frame, which is not a data or remote frame.
    #[error("SocketCAN error frame (class 0x{0:08X})")]
    ErrorFrame(u32),
}

/// One classic CAN frame. Remote frames carry a DLC but no data.
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
pub struct CanFrame {
    id: CanId,
    rtr: bool,
    len: u8,
    data: [u8; 8],
}

impl CanFrame {
    /// A data frame with up to 8 bytes.
    pub fn new(id: CanId, data: &[u8]) -> Result<Self, FrameError> {
        if data.len() > 8 {
            return Err(FrameError::TooLong(data.len()));
        }
        let mut buf = [0u8; 8];
        buf[..data.len()].copy_from_slice(data);
        Ok(Self {
            id,
            rtr: false,
            len: data.len() as u8,
            data: buf,
        })
    }

    /// A data frame on an 11-bit id that the caller knows is valid (CANopen COB-IDs).
    ///
    /// The id is masked to 11 bits and the data truncated to 8 bytes, so this never fails;
    /// use [`CanFrame::new`] for values that come from outside the process.
    pub fn standard(id: u16, data: &[u8]) -> Self {
        let n = data.len().min(8);
        let mut buf = [0u8; 8];
        buf[..n].copy_from_slice(&data[..n]);
        Self {
            id: CanId::Standard(id & STANDARD_ID_MAX),
            rtr: false,
            len: n as u8,
            data: buf,
        }
    }

    /// A remote (RTR) frame requesting `dlc` bytes.
    pub fn remote(id: CanId, dlc: u8) -> Result<Self, FrameError> {
        if dlc > 8 {
            return Err(FrameError::TooLong(dlc.into()));
        }
        Ok(Self {
            id,
            rtr: true,
            len: dlc,
            data: [0; 8],
        })
    }

    /// The identifier.
    pub fn id(&self) -> CanId {
        self.id
    }

    /// The raw 11-bit id if this is a base-format frame; CANopen only uses those.
    pub fn standard_id(&self) -> Option<u16> {
        match self.id {
            CanId::Standard(id) => Some(id),
            CanId::Extended(_) => None,
        }
    }

    /// True for a remote transmission request.
    pub fn is_remote(&self) -> bool {
        self.rtr
    }

    /// Data length code: the number of data bytes (or requested bytes, for RTR).
    pub fn dlc(&self) -> u8 {
        self.len
    }

    /// The data bytes (empty for a remote frame).
    pub fn data(&self) -> &[u8] {
        if self.rtr {
            &[]
        } else {
            &self.data[..usize::from(self.len)]
        }
    }
}

impl fmt::Debug for CanFrame {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "CanFrame({self})")
    }
}

impl CanFrame {
    /// The `cansend` form, e.g. `123#DEADBEEF`, `123#R` (remote), `123#R8` (remote, DLC 8).
    pub(crate) fn text(&self) -> Text {
        let mut text = Text::new();
        self.id().push_to(&mut text);
        text.push(b'#');
        if self.is_remote() {
            text.push(b'R');
            if self.dlc() > 0 {
                text.hex(u64::from(self.dlc()), 1);
            }
        } else {
            for &b in self.data() {
                text.hex(u64::from(b), 2);
            }
        }
        text
    }
}

impl fmt::Display for CanFrame {
    /// The `cansend` form, e.g. `123#DEADBEEF`, `123#R` (remote), `123#R8` (remote, DLC 8);
    /// `crate::text` parses it.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.text().as_str())
    }
}

impl From<&CanFrame> for socketcan::CanFrame {
    fn from(frame: &CanFrame) -> Self {
        let id: Id = match frame.id {
            // Both constructors only fail above the maximum, which CanId already excludes.
            CanId::Standard(raw) => Id::Standard(StandardId::new(raw).unwrap_or(StandardId::MAX)),
            CanId::Extended(raw) => Id::Extended(ExtendedId::new(raw).unwrap_or(ExtendedId::MAX)),
        };
        let built = if frame.rtr {
            socketcan::CanFrame::new_remote(id, frame.len.into())
        } else {
            socketcan::CanFrame::new(id, frame.data())
        };
        // A CanFrame always has a valid id and at most 8 bytes, so construction cannot fail.
        built.unwrap_or_else(|| unreachable!("valid classic frame rejected by socketcan"))
    }
}

impl TryFrom<&socketcan::CanFrame> for CanFrame {
    type Error = FrameError;

    fn try_from(frame: &socketcan::CanFrame) -> Result<Self, FrameError> {
        if let socketcan::CanFrame::Error(err) = frame {
            let class = match err.id() {
                Id::Standard(id) => u32::from(id.as_raw()),
                Id::Extended(id) => id.as_raw(),
            };
            return Err(FrameError::ErrorFrame(class));
        }
        let id = match frame.id() {
            Id::Standard(id) => CanId::Standard(id.as_raw()),
            Id::Extended(id) => CanId::Extended(id.as_raw()),
        };
        if frame.is_remote_frame() {
            Self::remote(id, frame.dlc().min(8) as u8)
        } else {
            Self::new(id, frame.data())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_are_range_checked() {
        assert_eq!(CanId::standard(0x7FF), Ok(CanId::Standard(0x7FF)));
        assert_eq!(
            CanId::standard(0x800),
            Err(FrameError::StandardIdOutOfRange(0x800))
        );
        assert_eq!(
            CanId::extended(0x2000_0000),
            Err(FrameError::ExtendedIdOutOfRange(0x2000_0000))
        );
        assert!(CanId::extended(0x1FFF_FFFF).is_ok());
    }

    #[test]
    fn data_longer_than_eight_bytes_is_rejected() {
        assert_eq!(
            CanFrame::new(CanId::Standard(1), &[0; 9]),
            Err(FrameError::TooLong(9))
        );
        assert_eq!(
            CanFrame::remote(CanId::Standard(1), 9),
            Err(FrameError::TooLong(9))
        );
    }

    #[test]
    fn remote_frames_have_a_dlc_and_no_data() {
        let f = CanFrame::remote(CanId::Standard(0x701), 1).unwrap();
        assert!(f.is_remote());
        assert_eq!(f.dlc(), 1);
        assert!(f.data().is_empty());
    }

    #[test]
    fn socketcan_round_trip_keeps_every_field() {
        let frames = [
            CanFrame::new(CanId::Standard(0x181), &[1, 2, 3, 4, 5, 6, 7, 8]).unwrap(),
            CanFrame::new(CanId::Standard(0x080), &[]).unwrap(),
            CanFrame::new(CanId::Extended(0x1234_5678), &[0xAA]).unwrap(),
            CanFrame::remote(CanId::Standard(0x701), 1).unwrap(),
            CanFrame::remote(CanId::Extended(0x1FFF_FFFF), 8).unwrap(),
        ];
        for f in frames {
            let sc = socketcan::CanFrame::from(&f);
            assert_eq!(CanFrame::try_from(&sc), Ok(f));
        }
    }

    proptest::proptest! {
        #[test]
        fn socketcan_conversion_round_trips(f in crate::arbitrary::frame()) {
            let sc = socketcan::CanFrame::from(&f);
            proptest::prop_assert_eq!(CanFrame::try_from(&sc), Ok(f));
        }
    }
}
