//! SYNC (CiA 301 v4.2, 7.2.5), with the optional counter of object 0x1019.

use crate::cob;
use crate::decode::{DecodeError, expect};
use crate::frame::CanFrame;

/// One SYNC message: no data, or a one-byte counter 1..=240.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SyncMessage {
    /// The counter, when the producer's synchronous counter overflow value (0x1019) is > 1.
    pub counter: Option<u8>,
}

/// Largest synchronous counter overflow value (CiA 301 7.5.2.22).
pub const COUNTER_MAX: u8 = 240;

impl SyncMessage {
    /// Encodes on `cob_id` (0x080 by default, object 0x1005).
    pub fn encode(&self, cob_id: u16) -> CanFrame {
        match self.counter {
            Some(c) => CanFrame::standard(cob_id, &[c]),
            None => CanFrame::standard(cob_id, &[]),
        }
    }

    /// Decodes a SYNC on `cob_id`.
    pub fn decode(frame: &CanFrame, cob_id: u16) -> Result<Self, DecodeError> {
        const WHAT: &str = "SYNC";
        let d = expect(frame, WHAT, cob_id, &[0, 1], "0 or 1")?;
        match d.first() {
            None => Ok(Self { counter: None }),
            Some(&c) if (1..=COUNTER_MAX).contains(&c) => Ok(Self { counter: Some(c) }),
            Some(&c) => Err(DecodeError::BadValue {
                what: WHAT,
                field: "counter",
                value: c.into(),
            }),
        }
    }

    /// Decodes a SYNC on the default COB-ID 0x080.
    pub fn decode_default(frame: &CanFrame) -> Result<Self, DecodeError> {
        Self::decode(frame, cob::SYNC)
    }
}

/// The producer side: emits SYNCs, counting 1..=overflow when overflow > 1.
#[derive(Clone, Debug)]
pub struct SyncProducer {
    cob_id: u16,
    overflow: u8,
    next: u8,
}

impl SyncProducer {
    /// A producer on `cob_id`; `overflow` is object 0x1019 (0 or 1: no counter; 2..=240).
    pub fn new(cob_id: u16, overflow: u8) -> Self {
        Self {
            cob_id,
            overflow: overflow.min(COUNTER_MAX),
            next: 1,
        }
    }

    /// The next SYNC frame.
    pub fn next_frame(&mut self) -> CanFrame {
        let counter = (self.overflow > 1).then(|| {
            let c = self.next;
            self.next = if c >= self.overflow { 1 } else { c + 1 };
            c
        });
        SyncMessage { counter }.encode(self.cob_id)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::text::parse_frame;
    use proptest::prelude::*;

    #[test]
    fn sync_bytes() {
        // CiA 301 7.2.5.3: SYNC without counter is an empty frame on 0x080.
        assert_eq!(
            SyncMessage { counter: None }.encode(0x80),
            parse_frame("080#").unwrap()
        );
        assert_eq!(
            SyncMessage::decode_default(&parse_frame("080#05").unwrap()),
            Ok(SyncMessage { counter: Some(5) })
        );
        assert!(matches!(
            SyncMessage::decode_default(&parse_frame("080#00").unwrap()),
            Err(DecodeError::BadValue {
                field: "counter",
                value: 0,
                ..
            })
        ));
        assert!(matches!(
            SyncMessage::decode_default(&parse_frame("080#F1").unwrap()),
            Err(DecodeError::BadValue { value: 0xF1, .. })
        ));
        assert!(matches!(
            SyncMessage::decode_default(&parse_frame("080#0102").unwrap()),
            Err(DecodeError::WrongLength { got: 2, .. })
        ));
    }

    #[test]
    fn producer_counts_and_wraps() {
        let mut p = SyncProducer::new(0x80, 3);
        let got: Vec<_> = (0..7)
            .map(|_| {
                SyncMessage::decode_default(&p.next_frame())
                    .unwrap()
                    .counter
            })
            .collect();
        assert_eq!(got, [1, 2, 3, 1, 2, 3, 1].map(Some));
        let mut plain = SyncProducer::new(0x80, 0);
        assert_eq!(plain.next_frame().dlc(), 0);
    }

    proptest! {
        #[test]
        fn sync_round_trip(c in proptest::option::of(1u8..=240), id in 1u16..0x7FF) {
            let m = SyncMessage { counter: c };
            prop_assert_eq!(SyncMessage::decode(&m.encode(id), id), Ok(m));
        }

        #[test]
        fn arbitrary_frames_never_panic(f in crate::arbitrary::frame()) {
            let _ = SyncMessage::decode_default(&f);
        }
    }
}
