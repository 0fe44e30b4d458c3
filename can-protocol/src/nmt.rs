//! NMT node control and the NMT slave state machine (CiA 301 v4.2, 7.2.8.3.1 and 7.3.2).
//!
//! The slave is sans-IO: it takes frames and returns frames and actions; the application
//! performs the resets it asks for and then calls [`NmtSlave::boot`] again.

use crate::cob::{self, NodeId};
use crate::decode::{DecodeError, expect};
use crate::frame::CanFrame;

/// NMT command specifiers (CiA 301 7.2.8.3.1, Figure 44-48).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum NmtCommand {
    /// Start remote node: to operational.
    Start,
    /// Stop remote node: to stopped.
    Stop,
    /// Enter pre-operational.
    EnterPreOperational,
    /// Reset node: application and communication parameters.
    ResetNode,
    /// Reset communication parameters.
    ResetCommunication,
}

impl NmtCommand {
    /// The command specifier byte.
    pub fn specifier(self) -> u8 {
        match self {
            Self::Start => 0x01,
            Self::Stop => 0x02,
            Self::EnterPreOperational => 0x80,
            Self::ResetNode => 0x81,
            Self::ResetCommunication => 0x82,
        }
    }

    /// The command for a specifier byte.
    pub fn from_specifier(cs: u8) -> Option<Self> {
        Some(match cs {
            0x01 => Self::Start,
            0x02 => Self::Stop,
            0x80 => Self::EnterPreOperational,
            0x81 => Self::ResetNode,
            0x82 => Self::ResetCommunication,
            _ => return None,
        })
    }
}

/// One NMT node-control message: a command to one node or to all (node id 0).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct NmtMessage {
    /// The command.
    pub command: NmtCommand,
    /// The addressed node; `None` addresses every node.
    pub target: Option<NodeId>,
}

impl NmtMessage {
    /// Encodes as COB-ID 0x000, two bytes `[cs, node]`.
    pub fn encode(&self) -> CanFrame {
        let node = self.target.map_or(0, NodeId::get);
        CanFrame::standard(cob::NMT, &[self.command.specifier(), node])
    }

    /// Decodes an NMT node-control frame.
    pub fn decode(frame: &CanFrame) -> Result<Self, DecodeError> {
        const WHAT: &str = "NMT";
        let d = expect(frame, WHAT, cob::NMT, &[2], "2")?;
        let command = NmtCommand::from_specifier(d[0]).ok_or(DecodeError::BadValue {
            what: WHAT,
            field: "command specifier",
            value: d[0].into(),
        })?;
        let target = match d[1] {
            0 => None,
            n => Some(NodeId::new(n).map_err(|_| DecodeError::BadValue {
                what: WHAT,
                field: "node id",
                value: n.into(),
            })?),
        };
        Ok(Self { command, target })
    }

    /// True if this message addresses `node` (directly or by broadcast).
    pub fn addresses(&self, node: NodeId) -> bool {
        self.target.is_none_or(|t| t == node)
    }
}

/// NMT states and their heartbeat encoding (CiA 301 7.2.8.3.2.1, Table 51).
#[derive(
    Clone,
    Copy,
    Debug,
    PartialEq,
    Eq,
    Hash,
    serde::Serialize,
    serde::Deserialize,
    schemars::JsonSchema,
)]
pub enum NmtState {
    /// Initialising; on the wire only as the boot-up message (0x00).
    Initialising,
    /// Stopped (0x04).
    Stopped,
    /// Operational (0x05).
    Operational,
    /// Pre-operational (0x7F).
    PreOperational,
}

impl NmtState {
    /// Heartbeat state byte.
    pub fn code(self) -> u8 {
        match self {
            Self::Initialising => 0x00,
            Self::Stopped => 0x04,
            Self::Operational => 0x05,
            Self::PreOperational => 0x7F,
        }
    }

    /// The state for a heartbeat byte (bit 7, the node-guarding toggle, must be 0).
    pub fn from_code(code: u8) -> Option<Self> {
        Some(match code {
            0x00 => Self::Initialising,
            0x04 => Self::Stopped,
            0x05 => Self::Operational,
            0x7F => Self::PreOperational,
            _ => return None,
        })
    }
}

/// What the application must do after the slave handled a command.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NmtAction {
    /// The NMT state changed.
    StateChanged {
        /// Before.
        from: NmtState,
        /// After.
        to: NmtState,
    },
    /// Reset the application (manufacturer and profile areas) and communication, then boot.
    ResetNode,
    /// Reset the communication area (0x1000-0x1FFF), then boot.
    ResetCommunication,
}

/// The NMT slave of one node (CiA 301 7.3.2.2, Figure 48).
#[derive(Clone, Debug)]
pub struct NmtSlave {
    node: NodeId,
    state: NmtState,
}

impl NmtSlave {
    /// A slave in `Initialising`; call [`boot`](Self::boot) when initialisation is done.
    pub fn new(node: NodeId) -> Self {
        Self {
            node,
            state: NmtState::Initialising,
        }
    }

    /// The node id.
    pub fn node(&self) -> NodeId {
        self.node
    }

    /// The current state.
    pub fn state(&self) -> NmtState {
        self.state
    }

    /// Initialisation finished: enter pre-operational. The device then sends its boot-up
    /// message (`heartbeat::Heartbeat::boot_up`: error control, a layer above this one).
    pub fn boot(&mut self) {
        self.state = NmtState::PreOperational;
    }

    /// Handles a frame; anything that is not an NMT command for this node is ignored.
    pub fn on_frame(&mut self, frame: &CanFrame) -> Option<NmtAction> {
        let msg = NmtMessage::decode(frame).ok()?;
        if !msg.addresses(self.node) || self.state == NmtState::Initialising {
            return None;
        }
        self.on_command(msg.command)
    }

    /// Applies a command (transitions 3-8 and the resets of Figure 48).
    pub fn on_command(&mut self, command: NmtCommand) -> Option<NmtAction> {
        let to = match command {
            NmtCommand::Start => NmtState::Operational,
            NmtCommand::Stop => NmtState::Stopped,
            NmtCommand::EnterPreOperational => NmtState::PreOperational,
            NmtCommand::ResetNode => {
                self.state = NmtState::Initialising;
                return Some(NmtAction::ResetNode);
            }
            NmtCommand::ResetCommunication => {
                self.state = NmtState::Initialising;
                return Some(NmtAction::ResetCommunication);
            }
        };
        let from = self.state;
        if from == to {
            return None;
        }
        self.state = to;
        Some(NmtAction::StateChanged { from, to })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::text::parse_frame;
    use proptest::prelude::*;

    fn node(n: u8) -> NodeId {
        NodeId::new(n).unwrap()
    }

    #[test]
    fn nmt_frames_on_literal_bytes() {
        // CiA 301 7.2.8.3.1: "Start remote node" to node 2 is 000#0102; 000#8200 resets
        // communication of all nodes.
        let start = NmtMessage {
            command: NmtCommand::Start,
            target: Some(node(2)),
        };
        assert_eq!(start.encode(), parse_frame("000#0102").unwrap());
        let reset_all = NmtMessage::decode(&parse_frame("000#8200").unwrap()).unwrap();
        assert_eq!(reset_all.command, NmtCommand::ResetCommunication);
        assert!(reset_all.addresses(node(9)));
        assert!(matches!(
            NmtMessage::decode(&parse_frame("000#0302").unwrap()),
            Err(DecodeError::BadValue {
                field: "command specifier",
                value: 3,
                ..
            })
        ));
        assert!(matches!(
            NmtMessage::decode(&parse_frame("000#01").unwrap()),
            Err(DecodeError::WrongLength { got: 1, .. })
        ));
        assert!(matches!(
            NmtMessage::decode(&parse_frame("000#0180").unwrap()),
            Err(DecodeError::BadValue {
                field: "node id",
                value: 0x80,
                ..
            })
        ));
    }

    #[test]
    fn slave_walks_figure_48() {
        let mut s = NmtSlave::new(node(5));
        // Commands are ignored until boot-up.
        assert_eq!(s.on_frame(&parse_frame("000#0105").unwrap()), None);
        s.boot();
        assert_eq!(s.state(), NmtState::PreOperational);
        assert_eq!(
            s.on_frame(&parse_frame("000#0105").unwrap()),
            Some(NmtAction::StateChanged {
                from: NmtState::PreOperational,
                to: NmtState::Operational
            })
        );
        // Addressed to another node: ignored.
        assert_eq!(s.on_frame(&parse_frame("000#0206").unwrap()), None);
        assert_eq!(
            s.on_frame(&parse_frame("000#0200").unwrap()),
            Some(NmtAction::StateChanged {
                from: NmtState::Operational,
                to: NmtState::Stopped
            })
        );
        assert_eq!(
            s.on_frame(&parse_frame("000#8005").unwrap()),
            Some(NmtAction::StateChanged {
                from: NmtState::Stopped,
                to: NmtState::PreOperational
            })
        );
        assert_eq!(
            s.on_frame(&parse_frame("000#8205").unwrap()),
            Some(NmtAction::ResetCommunication)
        );
        assert_eq!(s.state(), NmtState::Initialising);
        s.boot();
        assert_eq!(
            s.on_frame(&parse_frame("000#8100").unwrap()),
            Some(NmtAction::ResetNode)
        );
        assert_eq!(s.state(), NmtState::Initialising);
    }

    fn arb_message() -> impl Strategy<Value = NmtMessage> {
        let cmd = prop_oneof![
            Just(NmtCommand::Start),
            Just(NmtCommand::Stop),
            Just(NmtCommand::EnterPreOperational),
            Just(NmtCommand::ResetNode),
            Just(NmtCommand::ResetCommunication),
        ];
        (cmd, 0u8..=127).prop_map(|(command, n)| NmtMessage {
            command,
            target: NodeId::new(n).ok(),
        })
    }

    proptest! {
        #[test]
        fn nmt_round_trip(msg in arb_message()) {
            prop_assert_eq!(NmtMessage::decode(&msg.encode()), Ok(msg));
        }

        #[test]
        fn arbitrary_frames_never_panic_the_slave(frames in proptest::collection::vec(crate::arbitrary::frame(), 0..50)) {
            let mut s = NmtSlave::new(node(1));
            s.boot();
            for f in &frames {
                let _ = NmtMessage::decode(f);
                let _ = s.on_frame(f);
            }
        }
    }
}
