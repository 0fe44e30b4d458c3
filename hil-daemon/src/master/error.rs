//! How a bring-up ends when it does not end in operation enabled: its errors, the stage it
//! was in, and the state a stopped one left the drive in.

use super::*;

/// Why bring-up failed. Each variant names the step and what did not answer or fit.
#[derive(Debug, thiserror::Error)]
pub enum BringUpError {
    /// No boot-up or heartbeat, even after NMT reset communication.
    #[error(
        "node {node} did not answer: no boot-up message or heartbeat within {waited:?}, also not after NMT reset communication"
    )]
    NoBootUp {
        /// The node.
        node: NodeId,
        /// How long each wait was.
        waited: Duration,
    },
    /// 0x1000 is not a CiA 402 device.
    #[error(
        "node {node} is not a CiA 402 drive: device type 0x1000 = 0x{value:08X} (expected profile 0x0192 in the low word)"
    )]
    NotCia402 {
        /// The node.
        node: NodeId,
        /// The device type read.
        value: u32,
    },
    /// 0x6502 does not list CST.
    #[error(
        "node {node} does not support cyclic synchronous torque: 0x6502 supported drive modes = 0x{value:08X} (bit 9 clear)"
    )]
    CstNotSupported {
        /// The node.
        node: NodeId,
        /// The value read.
        value: u32,
    },
    /// An SDO transfer failed.
    #[error("{what} {object}{}: {source}", value.as_ref().map(|v| format!(" = {v}")).unwrap_or_default())]
    Sdo {
        /// `reading` or `writing`.
        what: &'static str,
        /// The object, e.g. `0x6060:00 (modes of operation)`.
        object: String,
        /// The value written, if a write.
        value: Option<String>,
        /// The SDO error (with the abort code and its meaning).
        #[source]
        source: SdoError,
    },
    /// A value read back differs from what was written.
    #[error("{object}: wrote {wrote}, read back {read}")]
    ReadBack {
        /// The object.
        object: String,
        /// Written.
        wrote: String,
        /// Read.
        read: String,
    },
    /// A reply of the wrong size.
    #[error("{object}: {got} bytes read, expected {expected}")]
    Size {
        /// The object.
        object: String,
        /// Bytes read.
        got: usize,
        /// Expected.
        expected: usize,
    },
    /// A CiA 402 transition did not complete.
    #[error(
        "drive did not reach {target:?} within {waited:?}: stuck in {state} (statusword 0x{statusword:04X})"
    )]
    Transition {
        /// Where it should have gone.
        target: Target,
        /// How long we waited.
        waited: Duration,
        /// Where it stayed.
        state: String,
        /// Its last statusword.
        statusword: u16,
    },
    /// The drive cannot run this config (a missing capability, with the reason).
    #[error("node {node} cannot run this config ({} to settle, all named here): {}", reasons.len(), reasons.join("; "))]
    Unusable {
        /// The node.
        node: NodeId,
        /// Each missing capability.
        reasons: Vec<String>,
    },
    /// 0x6061 did not confirm CST in time.
    #[error(
        "node {node} did not confirm cyclic synchronous torque within {:.2} s: 0x6061 (modes of operation display) = {}, 0x6060 = 10 written and read back (a drive still changing its mode needs a longer limits.mode_switch_timeout_ms)",
        waited.as_secs_f64(),
        mode_shown(*display)
    )]
    ModeNotConfirmed {
        /// The node.
        node: NodeId,
        /// What 0x6061 showed last.
        display: i8,
        /// How long it was awaited.
        waited: Duration,
    },
    /// The bus failed.
    #[error(transparent)]
    Bus(#[from] can_protocol::bus::BusError),
    /// The drive was found switched on or enabled before its bring-up and could not be
    /// brought down.
    #[error("node {node} was in {state} before its bring-up and could not be brought down: {why}")]
    NotDisabled {
        /// The node.
        node: NodeId,
        /// The state it was found in.
        state: State,
        /// Why the bring-down was not confirmed.
        why: String,
    },
    /// Another master heard before the bring-up ([`Heard`]): SYNC, with the daemon to be
    /// its SYNC producer, RPDOs or SDO requests to the drive, or a heartbeat of the
    /// daemon's own node-ID.
    #[error(
        "{} heard in the {listened:?} before the bring-up: another master is running on this bus (another hil-daemon, a vendor tool?), and nothing was sent, to node {node} or the bus; stop it{}{}",
        heard.describe(*node),
        if heard.syncs > 0 { ", or set cycle.sync_producer = false if it is this bus's SYNC producer" } else { "" },
        heard.master.map_or_else(String::new, |m| format!(", or give this daemon a node-ID of its own (bus.master_node_id = {m}): node {node} is to watch that node's heartbeat, and could not tell the daemon's from the other's, so it would not notice the daemon's loss"))
    )]
    AnotherMaster {
        /// The node.
        node: NodeId,
        /// What was heard.
        heard: Heard,
        /// How long the bus was listened to.
        listened: Duration,
    },
    /// With another SYNC producer to follow (`cycle.sync_producer = false`): fewer than
    /// [`SYNCS_TO_FOLLOW`] SYNCs heard before the bring-up.
    #[error(
        "{heard} SYNC frame(s) (COB-ID 0x080) heard in the {listened:?} before the bring-up, with cycle.sync_producer = false: no SYNC producer to follow, and nothing was sent, to node {node} or the bus; start this bus's SYNC producer first, or set cycle.sync_producer = true"
    )]
    NoSyncToFollow {
        /// The node.
        node: NodeId,
        /// SYNCs heard.
        heard: usize,
        /// How long the bus was listened to.
        listened: Duration,
    },
    /// With another SYNC producer to follow, paced by the wall clock: its SYNC comes at
    /// another period than `cycle.period_us`, the period the gains are for.
    #[error(
        "the SYNC to follow (cycle.sync_producer = false) comes every {} ms, the median of {intervals} intervals heard in the {listened:?} before the bring-up, not every cycle.period_us = {period_us} us, the period the gains are for; nothing was sent, to node {node} or the bus: set cycle.period_us to the SYNC producer's period (and design the gains for it)",
        format_args!("{:.3}", measured.as_secs_f64() * 1e3)
    )]
    SyncPeriod {
        /// The node.
        node: NodeId,
        /// The median interval between the SYNCs heard.
        measured: Duration,
        /// Intervals heard.
        intervals: usize,
        /// How long the bus was listened to.
        listened: Duration,
        /// `cycle.period_us`.
        period_us: u32,
    },
    /// A stop was asked for ([`Sdo::with_stop`]) before this step: the step was not made.
    #[error("stopped by {} before the next SDO transfer", .0.name())]
    Stopped(StopCause),
    /// SIGINT or SIGTERM came during the bring-up ([`bring_up_until`]): it went no further,
    /// and a drive that had answered was brought back to a disabled state.
    #[error(transparent)]
    Interrupted(Interrupted),
}

/// How far a bring-up had got.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Stage {
    /// Waiting for the drive's boot-up or heartbeat: nothing but NMT sent to it.
    #[default]
    Waiting,
    /// Reading the drive and writing its configuration, in pre-operational.
    Configuring,
    /// NMT start and the CiA 402 transitions towards operation enabled.
    Enabling,
}

impl std::fmt::Display for Stage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Waiting => "while waiting for the drive's boot-up or heartbeat",
            Self::Configuring => "while reading and configuring the drive in pre-operational",
            Self::Enabling => "while enabling the drive (NMT started, CiA 402 transitions)",
        })
    }
}

/// What an interrupted bring-up left the drive in.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Left {
    /// It had not answered: no SDO was sent to it, nothing to undo.
    Untouched,
    /// Brought down (quick stop if it was enabled, then disable voltage) and confirmed by
    /// reading its statusword back.
    Disabled {
        /// Its state: switch on disabled, not ready to switch on, or fault.
        state: State,
        /// The statusword read.
        statusword: u16,
    },
    /// Not confirmed disabled within the stop timeout: why.
    Unconfirmed(String),
}

/// A bring-up that SIGINT or SIGTERM stopped, and what it left.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("stopped by {} during the bring-up, {stage}: {}", cause.name(), match left {
    Left::Untouched => "no SDO was sent to it, and it was neither configured nor enabled".to_owned(),
    Left::Disabled { state, statusword } => format!("the drive was brought down to {state} (statusword 0x{statusword:04X}, read back)"),
    Left::Unconfirmed(why) => format!("the drive could not be confirmed disabled: {why}"),
})]
pub struct Interrupted {
    /// The signal.
    pub cause: StopCause,
    /// Where the bring-up was.
    pub stage: Stage,
    /// What it left.
    pub left: Left,
}

impl Interrupted {
    /// The drive is known to be safe: it had not answered, or it is confirmed disabled.
    pub fn in_order(&self) -> bool {
        !matches!(self.left, Left::Unconfirmed(_))
    }
}
