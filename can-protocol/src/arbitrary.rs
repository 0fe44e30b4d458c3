//! Proptest strategies shared by the unit tests of this crate.

use proptest::prelude::*;

use crate::frame::{CanFrame, CanId};

/// Any classic frame, with ids biased towards the ones CANopen decoders look at, so that
/// "arbitrary bytes on the right COB-ID" is well covered.
pub(crate) fn frame() -> impl Strategy<Value = CanFrame> {
    let id = prop_oneof![
        3 => (0u16..=0x7FF).prop_map(CanId::Standard),
        1 => (0u32..=0x1FFF_FFFF).prop_map(CanId::Extended),
        4 => prop_oneof![
            Just(0x000u16), Just(0x080), Just(0x081), Just(0x181), Just(0x281),
            Just(0x201), Just(0x581), Just(0x601), Just(0x701),
        ].prop_map(CanId::Standard),
    ];
    (
        id,
        any::<bool>(),
        proptest::collection::vec(any::<u8>(), 0..=8),
    )
        .prop_map(|(id, rtr, data)| {
            if rtr {
                CanFrame::remote(id, data.len() as u8).expect("dlc <= 8")
            } else {
                CanFrame::new(id, &data).expect("<= 8 bytes")
            }
        })
}
