//! Bit-accurate length of a classic CAN frame on the wire (ISO 11898-1:2015, 10.4).
//!
//! A base-format data frame with n bytes is 47 + 8n bits before stuffing (SOF, 11-bit id,
//! RTR, IDE, r0, DLC, data, CRC-15, CRC delimiter, ACK slot and delimiter, 7-bit EOF) plus
//! the 3-bit intermission. Stuffing adds one bit after every five equal bits from SOF to
//! the end of the CRC sequence: at most (34 + 8n - 1) / 4 bits, so 55 + 10n in all for
//! the worst case. [`exact_bits`] computes the real CRC and counts the real stuff bits.

use std::time::Duration;

use crate::frame::{CanFrame, CanId};

/// Which length a wire-time model charges for a frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stuffing {
    /// The frame's real bits, stuff bits counted on its actual content.
    Exact,
    /// The worst case for its length.
    WorstCase,
    /// No stuff bits.
    None,
}

/// Bits after the CRC sequence: CRC delimiter, ACK slot, ACK delimiter, EOF, intermission.
const TAIL_BITS: u32 = 1 + 1 + 1 + 7 + 3;

fn stuffable_bits(frame: &CanFrame) -> u32 {
    let n = u32::from(data_len(frame));
    let header = if frame.id().is_extended() { 39 } else { 19 };
    header + 8 * n + 15
}

fn data_len(frame: &CanFrame) -> u8 {
    if frame.is_remote() { 0 } else { frame.dlc() }
}

/// Length without stuff bits: 47 + 8n (11-bit) or 67 + 8n (29-bit).
pub fn unstuffed_bits(frame: &CanFrame) -> u32 {
    stuffable_bits(frame) + TAIL_BITS
}

/// Length with the most stuff bits a frame of this length can have.
pub fn worst_case_bits(frame: &CanFrame) -> u32 {
    let s = stuffable_bits(frame);
    s + (s - 1) / 4 + TAIL_BITS
}

/// The bits of SOF up to the end of the data field, in transmission order.
fn header_and_data(frame: &CanFrame, out: &mut [bool; 128]) -> usize {
    let mut n = 0;
    let mut push = |bits: u32, width: u32, n: &mut usize| {
        for i in (0..width).rev() {
            out[*n] = (bits >> i) & 1 == 1;
            *n += 1;
        }
    };
    push(0, 1, &mut n); // SOF, dominant
    match frame.id() {
        CanId::Standard(id) => {
            push(id.into(), 11, &mut n);
            push(u32::from(frame.is_remote()), 1, &mut n); // RTR
            push(0, 1, &mut n); // IDE
            push(0, 1, &mut n); // r0
        }
        CanId::Extended(id) => {
            push(id >> 18, 11, &mut n);
            push(1, 1, &mut n); // SRR
            push(1, 1, &mut n); // IDE
            push(id & 0x3FFFF, 18, &mut n);
            push(u32::from(frame.is_remote()), 1, &mut n); // RTR
            push(0, 2, &mut n); // r1, r0
        }
    }
    push(frame.dlc().into(), 4, &mut n);
    for &b in frame.data() {
        push(b.into(), 8, &mut n);
    }
    n
}

/// CRC-15/CAN (polynomial 0x4599, init 0) over a bit sequence.
pub fn crc15(bits: &[bool]) -> u16 {
    let mut crc: u16 = 0;
    for &bit in bits {
        let next = bit ^ ((crc >> 14) & 1 == 1);
        crc = (crc << 1) & 0x7FFF;
        if next {
            crc ^= 0x4599;
        }
    }
    crc
}

/// CRC-15-CAN over a byte: the register after eight bits entering a zero register.
const CRC15_TABLE: [u16; 256] = {
    let mut t = [0u16; 256];
    let mut i = 0;
    while i < 256 {
        let mut crc = (i as u16) << 7;
        let mut k = 0;
        while k < 8 {
            let top = crc & 0x4000 != 0;
            crc = (crc << 1) & 0x7FFF;
            if top {
                crc ^= 0x4599;
            }
            k += 1;
        }
        t[i] = crc;
        i += 1;
    }
    t
};

/// Stuffing state: 0 before the first bit, else 1 + 2 (run length - 1) + last bit, runs of
/// 1 to 4 (a fifth equal bit is followed by a stuff bit, which starts a run of one).
const STUFF_STATES: usize = 9;

const fn stuff_step(state: u8, bit: u8) -> (u8, u8) {
    let (run, last) = if state == 0 {
        (0, 2)
    } else {
        ((state - 1) / 2 + 1, (state - 1) % 2)
    };
    let run = if bit == last { run + 1 } else { 1 };
    if run == 5 {
        // The stuff bit is the complement and starts the next run.
        (1, 1 + (1 - bit))
    } else {
        (0, 1 + 2 * (run - 1) + bit)
    }
}

/// (stuff bits inserted, state after) for each state and the next byte, MSB first.
const STUFF_TABLE: [[(u8, u8); 256]; STUFF_STATES] = {
    let mut t = [[(0u8, 0u8); 256]; STUFF_STATES];
    let mut s = 0;
    while s < STUFF_STATES {
        let mut byte = 0;
        while byte < 256 {
            let (mut state, mut stuff) = (s as u8, 0u8);
            let mut k = 0;
            while k < 8 {
                let (n, next) = stuff_step(state, ((byte >> (7 - k)) & 1) as u8);
                stuff += n;
                state = next;
                k += 1;
            }
            t[s][byte] = (stuff, state);
            byte += 1;
        }
        s += 1;
    }
    t
};

/// The bits of SOF up to the end of the data field, MSB-aligned in a u128, and how many.
fn header_and_data_word(frame: &CanFrame) -> (u128, u32) {
    let (mut x, mut n) = (0u128, 0u32);
    let mut push = |bits: u64, width: u32| {
        x = (x << width) | u128::from(bits & ((1u64 << width) - 1));
        n += width;
    };
    push(0, 1); // SOF, dominant
    match frame.id() {
        CanId::Standard(id) => {
            // id, RTR, IDE, r0
            push(
                (u64::from(id) << 3) | (u64::from(frame.is_remote()) << 2),
                14,
            );
        }
        CanId::Extended(id) => {
            let id = u64::from(id);
            push(id >> 18, 11);
            push(0b11, 2); // SRR, IDE
            push(id & 0x3FFFF, 18);
            push(u64::from(frame.is_remote()) << 2, 3); // RTR, r1, r0
        }
    }
    push(frame.dlc().into(), 4);
    for &b in frame.data() {
        push(b.into(), 8);
    }
    (x << (128 - n), n)
}

/// The frame's real length: its bits, its CRC, and the stuff bits they need. Table-driven
/// (a byte of CRC and of stuffing at a time): it runs for every frame of a lockstep run.
pub fn exact_bits(frame: &CanFrame) -> u32 {
    let (x, n) = header_and_data_word(frame);
    // CRC: the leading n mod 8 bits one by one, then whole bytes.
    let lead = n % 8;
    let mut crc: u16 = 0;
    for i in 0..lead {
        let bit = (x >> (127 - i)) & 1 == 1;
        let next = bit ^ (crc & 0x4000 != 0);
        crc = (crc << 1) & 0x7FFF;
        if next {
            crc ^= 0x4599;
        }
    }
    let body = x << lead;
    for i in 0..n / 8 {
        let b = (body >> (120 - 8 * i)) as u8;
        crc = ((crc << 8) & 0x7FFF) ^ CRC15_TABLE[usize::from(((crc >> 7) as u8) ^ b)];
    }
    // Stuffing over the bits and the CRC after them.
    let total = n + 15;
    let all = x | (u128::from(crc) << (128 - total));
    let (mut state, mut stuff) = (0u8, 0u32);
    for i in 0..total / 8 {
        let (k, next) = STUFF_TABLE[usize::from(state)][usize::from((all >> (120 - 8 * i)) as u8)];
        stuff += u32::from(k);
        state = next;
    }
    for i in (total / 8) * 8..total {
        let (k, next) = stuff_step(state, ((all >> (127 - i)) & 1) as u8);
        stuff += u32::from(k);
        state = next;
    }
    total + stuff + TAIL_BITS
}

/// [`exact_bits`] one bit at a time, straight from the standard's description: the
/// reference the table-driven one is checked against.
pub fn exact_bits_bitwise(frame: &CanFrame) -> u32 {
    let mut bits = [false; 128];
    let n = header_and_data(frame, &mut bits);
    let crc = crc15(&bits[..n]);
    for i in 0..15 {
        bits[n + i] = (crc >> (14 - i)) & 1 == 1;
    }
    let stuffed_region = &bits[..n + 15];
    let mut stuff = 0;
    let mut run = 0;
    let mut prev = None;
    for &b in stuffed_region {
        if prev == Some(b) {
            run += 1;
        } else {
            prev = Some(b);
            run = 1;
        }
        if run == 5 {
            // The stuff bit is the complement and starts the next run.
            stuff += 1;
            prev = Some(!b);
            run = 1;
        }
    }
    (n + 15) as u32 + stuff + TAIL_BITS
}

/// Bits charged for a frame under a stuffing model.
pub fn frame_bits(frame: &CanFrame, stuffing: Stuffing) -> u32 {
    match stuffing {
        Stuffing::Exact => exact_bits(frame),
        Stuffing::WorstCase => worst_case_bits(frame),
        Stuffing::None => unstuffed_bits(frame),
    }
}

/// A bus of a given bitrate: frames occupy it for their bit length, one at a time.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct WireModel {
    /// Bits per second (1_000_000 for 1 Mbit/s).
    pub bitrate: u32,
    /// Which length to charge.
    pub stuffing: Stuffing,
}

impl WireModel {
    /// 1 Mbit/s, exact stuffing.
    pub fn one_megabit() -> Self {
        Self {
            bitrate: 1_000_000,
            stuffing: Stuffing::Exact,
        }
    }

    /// How long the frame occupies the bus.
    pub fn frame_time(&self, frame: &CanFrame) -> Duration {
        let bits = u64::from(frame_bits(frame, self.stuffing));
        Duration::from_nanos(bits * 1_000_000_000 / u64::from(self.bitrate.max(1)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn design_md_frame_length_bounds() {
        // ARCHITECTURE.md, Principles: 8 data bytes take 111 to 135 bit-times, 0 bytes 47 to 55.
        let f8 = CanFrame::standard(0x181, &[0; 8]);
        assert_eq!(unstuffed_bits(&f8), 111);
        assert_eq!(worst_case_bits(&f8), 135);
        let f0 = CanFrame::standard(0x080, &[]);
        assert_eq!(unstuffed_bits(&f0), 47);
        assert_eq!(worst_case_bits(&f0), 55);
        // 29-bit, 8 bytes: 131 unstuffed, 160 worst case (the usual textbook figures).
        let e8 = CanFrame::new(CanId::Extended(0x1234_5678), &[0; 8]).unwrap();
        assert_eq!((unstuffed_bits(&e8), worst_case_bits(&e8)), (131, 160));
    }

    proptest! {
        #[test]
        fn the_table_driven_length_is_the_bitwise_one(
            id in 0u32..0x2000_0000,
            extended in any::<bool>(),
            remote in any::<bool>(),
            data in proptest::collection::vec(any::<u8>(), 0..=8),
        ) {
            let cid = if extended { CanId::Extended(id) } else { CanId::Standard((id & 0x7FF) as u16) };
            let f = if remote {
                CanFrame::remote(cid, data.len() as u8)
            } else {
                CanFrame::new(cid, &data)
            };
            if let Ok(f) = f {
                prop_assert_eq!(exact_bits(&f), exact_bits_bitwise(&f), "{}", f);
            }
        }
    }

    #[test]
    fn crc_of_a_known_frame() {
        // A dominant-only header: id 0, DLC 0. SOF..DLC are 19 zero bits, whose CRC is 0,
        // so 19 + 15 = 34 zeros get a stuff bit after every fifth: 6 stuff bits, 53 in all.
        // (The worst case needs each stuff bit to start a run of its own polarity.)
        let f = CanFrame::standard(0x000, &[]);
        let mut bits = [false; 128];
        let n = header_and_data(&f, &mut bits);
        assert_eq!(n, 19);
        assert_eq!(crc15(&bits[..n]), 0);
        assert_eq!(exact_bits(&f), 53);
        // Alternating data has few stuff bits: 0x55 bytes.
        let alt = CanFrame::standard(0x555, &[0x55; 8]);
        assert!(exact_bits(&alt) < 120, "{}", exact_bits(&alt));
    }

    #[test]
    fn one_megabit_times() {
        let w = WireModel {
            bitrate: 1_000_000,
            stuffing: Stuffing::WorstCase,
        };
        assert_eq!(
            w.frame_time(&CanFrame::standard(0x181, &[0; 8])),
            Duration::from_micros(135)
        );
        let w = WireModel {
            bitrate: 500_000,
            stuffing: Stuffing::None,
        };
        assert_eq!(
            w.frame_time(&CanFrame::standard(0x080, &[])),
            Duration::from_micros(94)
        );
    }

    proptest! {
        #[test]
        fn exact_length_lies_within_the_bounds(f in crate::arbitrary::frame()) {
            let exact = exact_bits(&f);
            prop_assert!(unstuffed_bits(&f) <= exact, "{f}: {exact}");
            prop_assert!(exact <= worst_case_bits(&f), "{f}: {exact}");
        }
    }
}
