//! Node ids and the CiA 301 predefined connection set (CiA 301 v4.2, 7.3.5, Table 72).
//!
//! Every function except NMT and SYNC owns a 128-id block; the node id is the low 7 bits.

use std::fmt;

/// A CANopen node id, 1..=127 (CiA 301 7.3.1.1: 0 is reserved for broadcast in NMT).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct NodeId(u8);

/// A node id outside 1..=127.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
#[error("CANopen node id {0} is outside 1..=127")]
pub struct InvalidNodeId(pub u32);

impl NodeId {
    /// A node id, or an error naming the value if it is outside 1..=127.
    pub fn new(raw: u8) -> Result<Self, InvalidNodeId> {
        if (1..=127).contains(&raw) {
            Ok(Self(raw))
        } else {
            Err(InvalidNodeId(raw.into()))
        }
    }

    /// The raw id.
    pub fn get(self) -> u8 {
        self.0
    }
}

impl TryFrom<u32> for NodeId {
    type Error = InvalidNodeId;
    fn try_from(raw: u32) -> Result<Self, InvalidNodeId> {
        u8::try_from(raw)
            .map_err(|_| InvalidNodeId(raw))
            .and_then(Self::new)
    }
}

impl fmt::Display for NodeId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.0)
    }
}

/// COB-ID of NMT node control.
pub const NMT: u16 = 0x000;
/// Default COB-ID of SYNC (object 0x1005).
pub const SYNC: u16 = 0x080;
/// Base of the EMCY block (0x080 + node).
pub const EMCY_BASE: u16 = 0x080;
/// Base of TPDO1 (0x180 + node); TPDO2..4 follow at 0x100 steps.
pub const TPDO1_BASE: u16 = 0x180;
/// Base of RPDO1 (0x200 + node); RPDO2..4 follow at 0x100 steps.
pub const RPDO1_BASE: u16 = 0x200;
/// Base of SDO server-to-client (0x580 + node).
pub const SDO_TX_BASE: u16 = 0x580;
/// Base of SDO client-to-server (0x600 + node).
pub const SDO_RX_BASE: u16 = 0x600;
/// Base of NMT error control: heartbeat and boot-up (0x700 + node).
pub const HEARTBEAT_BASE: u16 = 0x700;

/// EMCY COB-ID of a node.
pub fn emcy(node: NodeId) -> u16 {
    EMCY_BASE + u16::from(node.0)
}
/// Default COB-ID of TPDO `n` (1..=4) of a node.
pub fn tpdo(n: u8, node: NodeId) -> u16 {
    TPDO1_BASE + 0x100 * u16::from(n.clamp(1, 4) - 1) + u16::from(node.0)
}
/// Default COB-ID of RPDO `n` (1..=4) of a node.
pub fn rpdo(n: u8, node: NodeId) -> u16 {
    RPDO1_BASE + 0x100 * u16::from(n.clamp(1, 4) - 1) + u16::from(node.0)
}
/// COB-ID on which the node's SDO server answers.
pub fn sdo_tx(node: NodeId) -> u16 {
    SDO_TX_BASE + u16::from(node.0)
}
/// COB-ID on which the node's SDO server listens.
pub fn sdo_rx(node: NodeId) -> u16 {
    SDO_RX_BASE + u16::from(node.0)
}
/// Heartbeat / boot-up COB-ID of a node.
pub fn heartbeat(node: NodeId) -> u16 {
    HEARTBEAT_BASE + u16::from(node.0)
}

/// What an 11-bit id means in the predefined connection set.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Function {
    /// NMT node control.
    Nmt,
    /// SYNC.
    Sync,
    /// EMCY from a node.
    Emcy(NodeId),
    /// TIME stamp (0x100).
    Time,
    /// TPDO 1..=4 of a node.
    Tpdo(u8, NodeId),
    /// RPDO 1..=4 of a node.
    Rpdo(u8, NodeId),
    /// SDO server to client.
    SdoTx(NodeId),
    /// SDO client to server.
    SdoRx(NodeId),
    /// Heartbeat or boot-up of a node.
    Heartbeat(NodeId),
}

/// Classifies an 11-bit id by the predefined connection set; `None` for ids outside it.
pub fn classify(id: u16) -> Option<Function> {
    let node = NodeId::new((id & 0x7F) as u8);
    let block = id & 0x780;
    match (block, node) {
        (0x000, _) if id == NMT => Some(Function::Nmt),
        (0x080, _) if id == SYNC => Some(Function::Sync),
        (0x080, Ok(n)) => Some(Function::Emcy(n)),
        (0x100, _) if id == 0x100 => Some(Function::Time),
        (0x180 | 0x280 | 0x380 | 0x480, Ok(n)) => {
            Some(Function::Tpdo(((block - 0x180) / 0x100 + 1) as u8, n))
        }
        (0x200 | 0x300 | 0x400 | 0x500, Ok(n)) => {
            Some(Function::Rpdo(((block - 0x200) / 0x100 + 1) as u8, n))
        }
        (0x580, Ok(n)) => Some(Function::SdoTx(n)),
        (0x600, Ok(n)) => Some(Function::SdoRx(n)),
        (0x700, Ok(n)) => Some(Function::Heartbeat(n)),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn node_id_range() {
        assert!(NodeId::new(0).is_err());
        assert!(NodeId::new(128).is_err());
        assert_eq!(NodeId::try_from(300u32), Err(InvalidNodeId(300)));
        assert_eq!(NodeId::new(127).map(NodeId::get), Ok(127));
    }

    #[test]
    fn predefined_connection_set_for_node_2() {
        // CiA 301 Table 72, node 2.
        let n = NodeId::new(2).unwrap();
        assert_eq!(emcy(n), 0x082);
        assert_eq!(tpdo(1, n), 0x182);
        assert_eq!(tpdo(2, n), 0x282);
        assert_eq!(rpdo(1, n), 0x202);
        assert_eq!(rpdo(4, n), 0x502);
        assert_eq!(sdo_tx(n), 0x582);
        assert_eq!(sdo_rx(n), 0x602);
        assert_eq!(heartbeat(n), 0x702);
        assert_eq!(classify(0x282), Some(Function::Tpdo(2, n)));
        assert_eq!(classify(0x502), Some(Function::Rpdo(4, n)));
        assert_eq!(classify(0x080), Some(Function::Sync));
        assert_eq!(classify(0x000), Some(Function::Nmt));
        assert_eq!(classify(0x780), None);
    }

    proptest! {
        #[test]
        fn classify_inverts_the_helpers(raw in 1u8..=127, n in 1u8..=4) {
            let node = NodeId::new(raw).unwrap();
            prop_assert_eq!(classify(tpdo(n, node)), Some(Function::Tpdo(n, node)));
            prop_assert_eq!(classify(rpdo(n, node)), Some(Function::Rpdo(n, node)));
            prop_assert_eq!(classify(sdo_rx(node)), Some(Function::SdoRx(node)));
            prop_assert_eq!(classify(heartbeat(node)), Some(Function::Heartbeat(node)));
        }

        #[test]
        fn classify_never_panics(id in any::<u16>()) {
            let _ = classify(id);
        }
    }
}
