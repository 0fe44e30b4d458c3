//! The can-utils text forms of a frame.
//!
//! - `cansend` form (can-utils `lib.c`, `parse_canframe`): `123#DEADBEEF`, `123#DE.AD.BE.EF`,
//!   `12345678#00` (eight id digits mean a 29-bit id), `123#R` and `123#R4` (remote frames).
//! - candump log line (`candump -l` / `-L`): `(1700000000.123456) vcan0 123#DEADBEEF`.
//!
//! Both are parsed and written; writing uses upper-case hex as `candump -L` does, so a log
//! written here replays with `canplayer` unchanged.

use std::time::Duration;

use crate::frame::{CanFrame, CanId, FrameError};

/// Why a text frame or log line could not be parsed. Each variant names the offending text.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum TextError {
    /// No `#` between identifier and data.
    #[error("`{0}` has no '#' between CAN id and data")]
    MissingSeparator(String),
    /// The identifier is not 3 (11-bit) or 8 (29-bit) hex digits.
    #[error("CAN id `{0}` must be 3 hex digits (11-bit) or 8 hex digits (29-bit)")]
    BadId(String),
    /// A character that is not a hex digit where data was expected.
    #[error("data `{0}` is not hex byte pairs")]
    BadData(String),
    /// The frame itself is invalid (id out of range, too many bytes).
    #[error(transparent)]
    Frame(#[from] FrameError),
    /// A candump log line without `(seconds.micros) iface frame`.
    #[error("`{0}` is not a candump log line `(seconds.micros) iface id#data`")]
    BadLogLine(String),
}

/// Parses the `cansend` form, e.g. `602#4000100000000000`.
pub fn parse_frame(text: &str) -> Result<CanFrame, TextError> {
    let (id_text, data_text) = text
        .split_once('#')
        .ok_or_else(|| TextError::MissingSeparator(text.to_owned()))?;
    let id = parse_id(id_text)?;
    if let Some(rest) = data_text
        .strip_prefix('R')
        .or_else(|| data_text.strip_prefix('r'))
    {
        let dlc = match rest {
            "" => 0,
            d if d.len() == 1 => d
                .chars()
                .next()
                .and_then(|c| c.to_digit(16))
                .ok_or_else(|| TextError::BadData(data_text.to_owned()))?,
            _ => return Err(TextError::BadData(data_text.to_owned())),
        };
        return Ok(CanFrame::remote(id, dlc as u8)?);
    }
    let mut data = [0u8; 9];
    let mut len = 0usize;
    let mut digits = data_text.chars().filter(|&c| c != '.');
    while let Some(hi) = digits.next() {
        let lo = digits
            .next()
            .ok_or_else(|| TextError::BadData(data_text.to_owned()))?;
        let byte = match (hi.to_digit(16), lo.to_digit(16)) {
            (Some(h), Some(l)) => (h << 4 | l) as u8,
            _ => return Err(TextError::BadData(data_text.to_owned())),
        };
        if len == 8 {
            return Err(FrameError::TooLong(9).into());
        }
        data[len] = byte;
        len += 1;
    }
    Ok(CanFrame::new(id, &data[..len])?)
}

fn parse_id(text: &str) -> Result<CanId, TextError> {
    let bad = || TextError::BadId(text.to_owned());
    if !text.chars().all(|c| c.is_ascii_hexdigit()) {
        return Err(bad());
    }
    let raw = u32::from_str_radix(text, 16).map_err(|_| bad())?;
    match text.len() {
        3 => Ok(CanId::standard(raw as u16).map_err(|_| bad())?),
        8 => Ok(CanId::extended(raw)?),
        _ => Err(bad()),
    }
}

/// Writes the `cansend` form with upper-case hex and no separators.
pub fn format_frame(frame: &CanFrame) -> String {
    // Not `to_string()`: this is every logged frame's text, and the formatting machinery
    // cost as much again as the digits.
    frame.text().as_str().to_owned()
}

/// One line of a candump log: when, on which interface, which frame.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct LogLine {
    /// Time since the Unix epoch, to the microsecond.
    pub timestamp: Duration,
    /// Interface name, e.g. `vcan0`.
    pub iface: String,
    /// The frame.
    pub frame: CanFrame,
}

/// Parses `(1700000000.123456) vcan0 123#DEADBEEF`.
pub fn parse_log_line(line: &str) -> Result<LogLine, TextError> {
    let bad = || TextError::BadLogLine(line.to_owned());
    let mut parts = line.split_whitespace();
    let stamp = parts
        .next()
        .and_then(|s| s.strip_prefix('('))
        .and_then(|s| s.strip_suffix(')'))
        .ok_or_else(bad)?;
    let (secs, micros) = stamp.split_once('.').ok_or_else(bad)?;
    if micros.len() != 6 || !secs.chars().all(|c| c.is_ascii_digit()) {
        return Err(bad());
    }
    let secs: u64 = secs.parse().map_err(|_| bad())?;
    let micros: u32 = micros.parse().map_err(|_| bad())?;
    let iface = parts.next().ok_or_else(bad)?.to_owned();
    let frame = parse_frame(parts.next().ok_or_else(bad)?)?;
    // candump -L may append a comment (e.g. ` T` / ` R` for direction); ignore anything after.
    Ok(LogLine {
        timestamp: Duration::new(secs, micros * 1000),
        iface,
        frame,
    })
}

/// Writes a candump log line as `candump -L` does: `(%010u.%06u) iface frame`.
pub fn format_log_line(line: &LogLine) -> String {
    format!(
        "({:010}.{:06}) {} {}",
        line.timestamp.as_secs(),
        line.timestamp.subsec_micros(),
        line.iface,
        format_frame(&line.frame)
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn parses_the_issue_example_sdo_upload() {
        // The SDO upload of 0x1000 from node 2, as typed to cansend (CiA 301 7.2.4.3.6).
        let f = parse_frame("602#4000100000000000").unwrap();
        assert_eq!(f.id(), CanId::Standard(0x602));
        assert_eq!(f.data(), &[0x40, 0x00, 0x10, 0x00, 0, 0, 0, 0]);
    }

    #[test]
    fn parses_separators_extended_ids_and_remote_frames() {
        // Forms from can-utils' cansend usage text.
        assert_eq!(
            parse_frame("5A1#11.2233.44556677.88").unwrap().data(),
            &[0x11, 0x22, 0x33, 0x44, 0x55, 0x66, 0x77, 0x88]
        );
        let ext = parse_frame("1F334455#1122334455667788").unwrap();
        assert_eq!(ext.id(), CanId::Extended(0x1F33_4455));
        let rtr = parse_frame("123#R").unwrap();
        assert!(rtr.is_remote() && rtr.dlc() == 0);
        let rtr3 = parse_frame("701#R1").unwrap();
        assert!(rtr3.is_remote() && rtr3.dlc() == 1);
        assert!(parse_frame("080#").unwrap().data().is_empty());
    }

    #[test]
    fn formats_the_cansend_form_in_upper_case() {
        let tpdo = CanFrame::new(
            CanId::Standard(0x181),
            &[0x37, 0x06, 0xFE, 0xFF, 0xFF, 0xFF, 0x64, 0x00],
        )
        .unwrap();
        assert_eq!(format_frame(&tpdo), "181#3706FEFFFFFF6400");
        let ext = CanFrame::new(CanId::Extended(0x1F33_4455), &[0xAB]).unwrap();
        assert_eq!(format_frame(&ext), "1F334455#AB");
        assert_eq!(
            format_frame(&CanFrame::new(CanId::Standard(0x80), &[]).unwrap()),
            "080#"
        );
        assert_eq!(format_frame(&parse_frame("701#R1").unwrap()), "701#R1");
        assert_eq!(format_frame(&parse_frame("123#R").unwrap()), "123#R");
        assert_eq!(CanId::Standard(0x7FF).to_string(), "7FF");
    }

    #[test]
    fn bad_text_names_what_is_wrong() {
        assert_eq!(
            parse_frame("123DEAD"),
            Err(TextError::MissingSeparator("123DEAD".into()))
        );
        assert_eq!(parse_frame("12#00"), Err(TextError::BadId("12".into())));
        assert_eq!(parse_frame("800#00"), Err(TextError::BadId("800".into())));
        assert_eq!(parse_frame("123#0G"), Err(TextError::BadData("0G".into())));
        assert_eq!(
            parse_frame("123#012"),
            Err(TextError::BadData("012".into()))
        );
        assert_eq!(
            parse_frame("123#000000000000000000"),
            Err(TextError::Frame(FrameError::TooLong(9)))
        );
        assert_eq!(
            parse_frame("123#R9"),
            Err(TextError::Frame(FrameError::TooLong(9)))
        );
    }

    #[test]
    fn log_line_round_trip() {
        // A line as `candump -L vcan0` prints it.
        let text = "(1700000000.123456) vcan0 123#DEADBEEF";
        let line = parse_log_line(text).unwrap();
        assert_eq!(line.timestamp, Duration::new(1_700_000_000, 123_456_000));
        assert_eq!(line.iface, "vcan0");
        assert_eq!(line.frame.data(), &[0xDE, 0xAD, 0xBE, 0xEF]);
        assert_eq!(format_log_line(&line), text);
        assert!(matches!(
            parse_log_line("1700000000.123456 vcan0 123#00"),
            Err(TextError::BadLogLine(_))
        ));
        assert!(matches!(
            parse_log_line("(1700000000.12) vcan0 123#00"),
            Err(TextError::BadLogLine(_))
        ));
    }

    fn arb_frame() -> impl Strategy<Value = CanFrame> {
        let id = prop_oneof![
            (0u16..=0x7FF).prop_map(CanId::Standard),
            (0u32..=0x1FFF_FFFF).prop_map(CanId::Extended),
        ];
        (
            id,
            any::<bool>(),
            proptest::collection::vec(any::<u8>(), 0..=8),
        )
            .prop_map(|(id, rtr, data)| {
                if rtr {
                    CanFrame::remote(id, data.len() as u8).unwrap()
                } else {
                    CanFrame::new(id, &data).unwrap()
                }
            })
    }

    proptest! {
        #[test]
        fn frame_text_round_trips(frame in arb_frame()) {
            prop_assert_eq!(parse_frame(&format_frame(&frame)), Ok(frame));
        }

        #[test]
        fn log_line_text_round_trips(frame in arb_frame(), secs in 0u64..=9_999_999_999, us in 0u32..1_000_000) {
            let line = LogLine { timestamp: Duration::new(secs, us * 1000), iface: "can0".into(), frame };
            prop_assert_eq!(parse_log_line(&format_log_line(&line)), Ok(line));
        }

        #[test]
        fn arbitrary_text_never_panics(s in "\\PC{0,40}") {
            let _ = parse_frame(&s);
            let _ = parse_log_line(&s);
        }
    }
}
