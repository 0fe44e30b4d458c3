//! SDO frames (CiA 301 v4.2, 7.2.4.3): expedited and segmented transfer, upload and
//! download, and abort. Block transfer is not implemented; a server answers it with
//! [`SdoAbortCode::InvalidCommand`].
//!
//! Byte 0 is the command specifier; bytes 1-2 the index (little endian), byte 3 the
//! sub-index, bytes 4-7 data, size or abort code. The same specifier values mean different
//! things in each direction, so requests (client to server, `0x600+n`) and responses
//! (server to client, `0x580+n`) are separate types.

use super::abort::SdoAbortCode;
use crate::decode::DecodeError;
use crate::frame::CanFrame;

/// Data of an initiate message: expedited bytes, or the size of a segmented transfer.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum InitiateData {
    /// Expedited: 1-4 bytes in the frame (`e = 1`).
    Expedited {
        /// The bytes; only `len` are meaningful.
        bytes: [u8; 4],
        /// 1..=4.
        len: u8,
    },
    /// Segmented (`e = 0`), with the size indicated (`s = 1`) or not.
    Segmented {
        /// Total size in bytes, when indicated.
        size: Option<u32>,
    },
}

impl InitiateData {
    /// Expedited data for up to 4 bytes; `None` for longer (or empty) data.
    pub fn expedited(data: &[u8]) -> Option<Self> {
        if data.is_empty() || data.len() > 4 {
            return None;
        }
        let mut bytes = [0; 4];
        bytes[..data.len()].copy_from_slice(data);
        Some(Self::Expedited {
            bytes,
            len: data.len() as u8,
        })
    }

    fn flags_and_payload(&self) -> (u8, [u8; 4]) {
        match *self {
            // n (bits 3-2) = bytes not containing data; e = 1; s = 1.
            Self::Expedited { bytes, len } => (((4 - len) << 2) | 0b11, bytes),
            Self::Segmented { size: Some(s) } => (0b01, s.to_le_bytes()),
            Self::Segmented { size: None } => (0b00, [0; 4]),
        }
    }

    fn parse(cs: u8, payload: [u8; 4]) -> Self {
        let e = cs & 0b10 != 0;
        let s = cs & 0b01 != 0;
        match (e, s) {
            (true, true) => Self::Expedited {
                bytes: payload,
                len: 4 - ((cs >> 2) & 0b11),
            },
            // Expedited without size: all four bytes (CiA 301: "unspecified number of bytes").
            (true, false) => Self::Expedited {
                bytes: payload,
                len: 4,
            },
            (false, true) => Self::Segmented {
                size: Some(u32::from_le_bytes(payload)),
            },
            (false, false) => Self::Segmented { size: None },
        }
    }

    /// The expedited bytes, if expedited.
    pub fn expedited_bytes(&self) -> Option<&[u8]> {
        match self {
            Self::Expedited { bytes, len } => Some(&bytes[..usize::from(*len)]),
            Self::Segmented { .. } => None,
        }
    }
}

/// Up to 7 bytes of one segment.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Segment {
    /// Toggle bit (0 for the first segment, then alternating).
    pub toggle: bool,
    /// The bytes; only `len` are meaningful.
    pub bytes: [u8; 7],
    /// 0..=7.
    pub len: u8,
    /// `c = 1`: no more segments.
    pub last: bool,
}

impl Segment {
    /// A segment from at most 7 bytes (longer input is cut at 7).
    pub fn new(toggle: bool, data: &[u8], last: bool) -> Self {
        let n = data.len().min(7);
        let mut bytes = [0; 7];
        bytes[..n].copy_from_slice(&data[..n]);
        Self {
            toggle,
            bytes,
            len: n as u8,
            last,
        }
    }

    /// The data bytes.
    pub fn data(&self) -> &[u8] {
        &self.bytes[..usize::from(self.len)]
    }

    fn header(&self) -> u8 {
        (u8::from(self.toggle) << 4) | ((7 - self.len) << 1) | u8::from(self.last)
    }

    fn parse(d: &[u8]) -> Self {
        let cs = d[0];
        let mut bytes = [0; 7];
        bytes.copy_from_slice(&d[1..8]);
        Self {
            toggle: cs & 0x10 != 0,
            bytes,
            len: 7 - ((cs >> 1) & 0b111),
            last: cs & 1 != 0,
        }
    }
}

/// A client-to-server SDO message.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SdoRequest {
    /// Initiate download (ccs = 1).
    InitiateDownload {
        /// Object index.
        index: u16,
        /// Sub-index.
        sub: u8,
        /// Expedited data or segmented size.
        data: InitiateData,
    },
    /// Download segment (ccs = 0).
    DownloadSegment(Segment),
    /// Initiate upload (ccs = 2).
    InitiateUpload {
        /// Object index.
        index: u16,
        /// Sub-index.
        sub: u8,
    },
    /// Upload segment (ccs = 3): request the next segment.
    UploadSegment {
        /// Toggle bit.
        toggle: bool,
    },
    /// Abort transfer (cs = 4).
    Abort {
        /// Object index.
        index: u16,
        /// Sub-index.
        sub: u8,
        /// Why.
        code: SdoAbortCode,
    },
}

/// A server-to-client SDO message.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SdoResponse {
    /// Initiate download response (scs = 3).
    InitiateDownload {
        /// Object index.
        index: u16,
        /// Sub-index.
        sub: u8,
    },
    /// Download segment response (scs = 1).
    DownloadSegment {
        /// Toggle bit, echoing the request's.
        toggle: bool,
    },
    /// Initiate upload response (scs = 2).
    InitiateUpload {
        /// Object index.
        index: u16,
        /// Sub-index.
        sub: u8,
        /// Expedited data or segmented size.
        data: InitiateData,
    },
    /// Upload segment response (scs = 0).
    UploadSegment(Segment),
    /// Abort transfer (cs = 4).
    Abort {
        /// Object index.
        index: u16,
        /// Sub-index.
        sub: u8,
        /// Why.
        code: SdoAbortCode,
    },
}

fn multiplexed(cs: u8, index: u16, sub: u8, payload: [u8; 4]) -> [u8; 8] {
    let [il, ih] = index.to_le_bytes();
    [
        cs, il, ih, sub, payload[0], payload[1], payload[2], payload[3],
    ]
}

fn split(d: &[u8]) -> (u16, u8, [u8; 4]) {
    (
        u16::from_le_bytes([d[1], d[2]]),
        d[3],
        [d[4], d[5], d[6], d[7]],
    )
}

fn check(frame: &CanFrame, what: &'static str, cob_id: u16) -> Result<[u8; 8], DecodeError> {
    let d = crate::decode::expect(frame, what, cob_id, &[8], "8")?;
    let mut out = [0; 8];
    out.copy_from_slice(d);
    Ok(out)
}

impl SdoRequest {
    /// The 8 data bytes.
    pub fn to_bytes(&self) -> [u8; 8] {
        match *self {
            Self::InitiateDownload { index, sub, data } => {
                let (flags, payload) = data.flags_and_payload();
                multiplexed(0x20 | flags, index, sub, payload)
            }
            Self::DownloadSegment(seg) => segment_bytes(seg.header(), &seg),
            Self::InitiateUpload { index, sub } => multiplexed(0x40, index, sub, [0; 4]),
            Self::UploadSegment { toggle } => {
                let mut b = [0; 8];
                b[0] = 0x60 | (u8::from(toggle) << 4);
                b
            }
            Self::Abort { index, sub, code } => {
                multiplexed(0x80, index, sub, code.code().to_le_bytes())
            }
        }
    }

    /// Encodes on `cob_id` (normally `0x600 + node`).
    pub fn encode(&self, cob_id: u16) -> CanFrame {
        CanFrame::standard(cob_id, &self.to_bytes())
    }

    /// Decodes a request received on `cob_id`.
    pub fn decode(frame: &CanFrame, cob_id: u16) -> Result<Self, DecodeError> {
        let d = check(frame, "SDO request", cob_id)?;
        Self::from_bytes(&d)
    }

    /// Decodes the 8 data bytes of a request.
    pub fn from_bytes(d: &[u8; 8]) -> Result<Self, DecodeError> {
        let cs = d[0];
        let (index, sub, payload) = split(d);
        Ok(match cs >> 5 {
            0 => Self::DownloadSegment(Segment::parse(d)),
            1 => Self::InitiateDownload {
                index,
                sub,
                data: InitiateData::parse(cs, payload),
            },
            2 => Self::InitiateUpload { index, sub },
            3 => Self::UploadSegment {
                toggle: cs & 0x10 != 0,
            },
            4 => Self::Abort {
                index,
                sub,
                code: SdoAbortCode::from_code(u32::from_le_bytes(payload)),
            },
            _ => {
                return Err(DecodeError::BadValue {
                    what: "SDO request",
                    field: "command specifier",
                    value: (cs >> 5).into(),
                });
            }
        })
    }
}

fn segment_bytes(header: u8, seg: &Segment) -> [u8; 8] {
    let mut b = [0; 8];
    b[0] = header;
    b[1..].copy_from_slice(&seg.bytes);
    b
}

impl SdoResponse {
    /// The 8 data bytes.
    pub fn to_bytes(&self) -> [u8; 8] {
        match *self {
            Self::InitiateDownload { index, sub } => multiplexed(0x60, index, sub, [0; 4]),
            Self::DownloadSegment { toggle } => {
                let mut b = [0; 8];
                b[0] = 0x20 | (u8::from(toggle) << 4);
                b
            }
            Self::InitiateUpload { index, sub, data } => {
                let (flags, payload) = data.flags_and_payload();
                multiplexed(0x40 | flags, index, sub, payload)
            }
            Self::UploadSegment(seg) => segment_bytes(seg.header(), &seg),
            Self::Abort { index, sub, code } => {
                multiplexed(0x80, index, sub, code.code().to_le_bytes())
            }
        }
    }

    /// Encodes on `cob_id` (normally `0x580 + node`).
    pub fn encode(&self, cob_id: u16) -> CanFrame {
        CanFrame::standard(cob_id, &self.to_bytes())
    }

    /// Decodes a response received on `cob_id`.
    pub fn decode(frame: &CanFrame, cob_id: u16) -> Result<Self, DecodeError> {
        let d = check(frame, "SDO response", cob_id)?;
        Self::from_bytes(&d)
    }

    /// Decodes the 8 data bytes of a response.
    pub fn from_bytes(d: &[u8; 8]) -> Result<Self, DecodeError> {
        let cs = d[0];
        let (index, sub, payload) = split(d);
        Ok(match cs >> 5 {
            0 => Self::UploadSegment(Segment::parse(d)),
            1 => Self::DownloadSegment {
                toggle: cs & 0x10 != 0,
            },
            2 => Self::InitiateUpload {
                index,
                sub,
                data: InitiateData::parse(cs, payload),
            },
            3 => Self::InitiateDownload { index, sub },
            4 => Self::Abort {
                index,
                sub,
                code: SdoAbortCode::from_code(u32::from_le_bytes(payload)),
            },
            _ => {
                return Err(DecodeError::BadValue {
                    what: "SDO response",
                    field: "command specifier",
                    value: (cs >> 5).into(),
                });
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::text::parse_frame;
    use proptest::prelude::*;

    #[test]
    fn issue_example_device_type_upload() {
        // Upload of 0x1000:00 from node 2 and the drive's answer, device type 0x00020192
        // (CiA 402 drive); the bytes as a CANopen analyser shows them.
        let req = SdoRequest::decode(&parse_frame("602#4000100000000000").unwrap(), 0x602).unwrap();
        assert_eq!(
            req,
            SdoRequest::InitiateUpload {
                index: 0x1000,
                sub: 0
            }
        );
        let resp =
            SdoResponse::decode(&parse_frame("582#4300100092010200").unwrap(), 0x582).unwrap();
        let SdoResponse::InitiateUpload {
            index: 0x1000,
            sub: 0,
            data,
        } = resp
        else {
            panic!("{resp:?}")
        };
        let bytes = data.expedited_bytes().unwrap();
        assert_eq!(u32::from_le_bytes(bytes.try_into().unwrap()), 0x0002_0192);
        assert_eq!(
            resp.encode(0x582),
            parse_frame("582#4300100092010200").unwrap()
        );
    }

    #[test]
    fn expedited_download_of_modes_of_operation() {
        // 0x6060:00 = 10 (CST), one byte: 0x2F = ccs 1, n = 3, e = 1, s = 1 (CiA 301 7.2.4.3.3).
        let req = SdoRequest::InitiateDownload {
            index: 0x6060,
            sub: 0,
            data: InitiateData::expedited(&[10]).unwrap(),
        };
        assert_eq!(
            req.encode(0x602),
            parse_frame("602#2F6060000A000000").unwrap()
        );
        let ack =
            SdoResponse::decode(&parse_frame("582#6060600000000000").unwrap(), 0x582).unwrap();
        assert_eq!(
            ack,
            SdoResponse::InitiateDownload {
                index: 0x6060,
                sub: 0
            }
        );
        // A 16-bit write (0x2B) and a 32-bit write (0x23).
        let w16 = SdoRequest::InitiateDownload {
            index: 0x1017,
            sub: 0,
            data: InitiateData::expedited(&100u16.to_le_bytes()).unwrap(),
        };
        assert_eq!(
            w16.encode(0x602),
            parse_frame("602#2B17100064000000").unwrap()
        );
        let w32 = SdoRequest::InitiateDownload {
            index: 0x1800,
            sub: 1,
            data: InitiateData::expedited(&0x8000_0182u32.to_le_bytes()).unwrap(),
        };
        assert_eq!(
            w32.encode(0x602),
            parse_frame("602#2300180182010080").unwrap()
        );
    }

    #[test]
    fn segmented_upload_of_device_name() {
        // Upload of 0x1008 "hil-can drive" (13 bytes): initiate response 0x41 with size 13,
        // then 0x00 (toggle 0, 7 bytes, more) and 0x13 (toggle 1, n = 1: 6 bytes, last).
        let init =
            SdoResponse::decode(&parse_frame("582#410810000D000000").unwrap(), 0x582).unwrap();
        assert_eq!(
            init,
            SdoResponse::InitiateUpload {
                index: 0x1008,
                sub: 0,
                data: InitiateData::Segmented { size: Some(13) }
            }
        );
        assert_eq!(
            SdoRequest::UploadSegment { toggle: false }.encode(0x602),
            parse_frame("602#6000000000000000").unwrap()
        );
        assert_eq!(
            SdoRequest::UploadSegment { toggle: true }.encode(0x602),
            parse_frame("602#7000000000000000").unwrap()
        );
        let s1 = SdoResponse::decode(&parse_frame("582#0068696C2D63616E").unwrap(), 0x582).unwrap();
        assert_eq!(
            s1,
            SdoResponse::UploadSegment(Segment::new(false, b"hil-can", false))
        );
        let s2 = SdoResponse::decode(&parse_frame("582#1320647269766500").unwrap(), 0x582).unwrap();
        assert_eq!(
            s2,
            SdoResponse::UploadSegment(Segment::new(true, b" drive", true))
        );
    }

    #[test]
    fn abort_bytes() {
        // Abort of 0x6060:00 with 0x06090030 (invalid value), as a drive answers a bad mode.
        let a = SdoResponse::decode(&parse_frame("582#8060600030000906").unwrap(), 0x582).unwrap();
        assert_eq!(
            a,
            SdoResponse::Abort {
                index: 0x6060,
                sub: 0,
                code: SdoAbortCode::InvalidValue
            }
        );
    }

    #[test]
    fn bad_frames_are_errors() {
        assert!(matches!(
            SdoResponse::decode(&parse_frame("582#43001000").unwrap(), 0x582),
            Err(DecodeError::WrongLength { got: 4, .. })
        ));
        // ccs 5 and 6 are block transfer, 7 is undefined.
        assert!(matches!(
            SdoRequest::decode(&parse_frame("602#C000100000000000").unwrap(), 0x602),
            Err(DecodeError::BadValue { value: 6, .. })
        ));
        assert!(matches!(
            SdoRequest::decode(&parse_frame("603#4000100000000000").unwrap(), 0x602),
            Err(DecodeError::WrongId { .. })
        ));
    }

    fn arb_initiate() -> impl Strategy<Value = InitiateData> {
        prop_oneof![
            proptest::collection::vec(any::<u8>(), 1..=4)
                .prop_map(|v| InitiateData::expedited(&v).unwrap()),
            proptest::option::of(any::<u32>()).prop_map(|size| InitiateData::Segmented { size }),
        ]
    }

    fn arb_segment() -> impl Strategy<Value = Segment> {
        (
            any::<bool>(),
            proptest::collection::vec(any::<u8>(), 0..=7),
            any::<bool>(),
        )
            .prop_map(|(t, d, c)| Segment::new(t, &d, c))
    }

    fn arb_code() -> impl Strategy<Value = SdoAbortCode> {
        any::<u32>().prop_map(SdoAbortCode::from_code)
    }

    fn arb_request() -> impl Strategy<Value = SdoRequest> {
        prop_oneof![
            (any::<u16>(), any::<u8>(), arb_initiate())
                .prop_map(|(index, sub, data)| SdoRequest::InitiateDownload { index, sub, data }),
            arb_segment().prop_map(SdoRequest::DownloadSegment),
            (any::<u16>(), any::<u8>())
                .prop_map(|(index, sub)| SdoRequest::InitiateUpload { index, sub }),
            any::<bool>().prop_map(|toggle| SdoRequest::UploadSegment { toggle }),
            (any::<u16>(), any::<u8>(), arb_code())
                .prop_map(|(index, sub, code)| SdoRequest::Abort { index, sub, code }),
        ]
    }

    fn arb_response() -> impl Strategy<Value = SdoResponse> {
        prop_oneof![
            (any::<u16>(), any::<u8>())
                .prop_map(|(index, sub)| SdoResponse::InitiateDownload { index, sub }),
            any::<bool>().prop_map(|toggle| SdoResponse::DownloadSegment { toggle }),
            (any::<u16>(), any::<u8>(), arb_initiate())
                .prop_map(|(index, sub, data)| SdoResponse::InitiateUpload { index, sub, data }),
            arb_segment().prop_map(SdoResponse::UploadSegment),
            (any::<u16>(), any::<u8>(), arb_code())
                .prop_map(|(index, sub, code)| SdoResponse::Abort { index, sub, code }),
        ]
    }

    proptest! {
        #[test]
        fn request_round_trip(r in arb_request()) {
            prop_assert_eq!(SdoRequest::decode(&r.encode(0x601), 0x601), Ok(r));
        }

        #[test]
        fn response_round_trip(r in arb_response()) {
            prop_assert_eq!(SdoResponse::decode(&r.encode(0x581), 0x581), Ok(r));
        }

        #[test]
        fn arbitrary_frames_never_panic(f in crate::arbitrary::frame()) {
            let _ = SdoRequest::decode(&f, 0x601);
            let _ = SdoResponse::decode(&f, 0x581);
        }
    }
}
