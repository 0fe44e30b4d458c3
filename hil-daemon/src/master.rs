//! Drive bring-up over SDO and NMT (tokio side, before the cycle starts): find the drive,
//! check what it is, configure the PDOs, SYNC and heartbeats, read every value back, start
//! it and walk the CiA 402 state machine to operation enabled in CST.

use std::time::{Duration, Instant};

use can_protocol::bus::{AsyncBus, CanFilter};
use can_protocol::cia402::{self, Command, Mode, State, Target};
use can_protocol::cob::{self, NodeId};
use can_protocol::heartbeat::Heartbeat;
use can_protocol::nmt::{NmtCommand, NmtMessage};
use can_protocol::od::Value;
use can_protocol::pdo::PdoKind;
use can_protocol::sdo::{SdoAbortCode, SdoClient, SdoError};

use crate::cycle::{StopCause, followed_period};
use crate::drive_plan::{self, DriveFacts, Fact, Plan, PlanInput};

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
    #[error("node {node} cannot run this config: {}", reasons.join("; "))]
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

/// What bring-up learnt about the drive.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct DriveInfo {
    /// 0x1000.
    pub device_type: u32,
    /// 0x1018:01-04 (vendor, product, revision, serial), where the drive has them.
    pub identity: [Option<u32>; 4],
    /// 0x6502, where the drive has it.
    pub supported_modes: Option<u32>,
    /// The plan carried out: writes, fallbacks, warnings, scaling.
    pub plan: Plan,
    /// At the run's end: the drive, its stop confirmed, no longer watches the daemon's
    /// heartbeat ([`release`]). False from the bring-up, and where the run's end left it
    /// watching (an unconfirmed stop, the embedded drive, a drive without 0x1016).
    pub released: bool,
}

/// Bring-up settings.
#[derive(Clone, Debug)]
pub struct BringUp<'a> {
    /// What the config asks (node, units, period, heartbeats).
    pub input: PlanInput<'a>,
    /// Waiting for boot-up and for each CiA 402 transition.
    pub timeout: Duration,
    /// Waiting for 0x6061 to show cyclic synchronous torque once the mode is set.
    pub mode_timeout: Duration,
    /// Each SDO response.
    pub sdo_timeout: Duration,
    /// Retries of an SDO transfer that timed out.
    pub sdo_retries: u32,
    /// An interrupted bring-up's bring-down: quick stop and disable, each confirmed.
    pub stop_timeout: Duration,
    /// Listen this long from the start for another master, before anything is sent to the
    /// drive: its SYNC (with the daemon to be the SYNC producer: `input.sync_producer`), or
    /// its RPDOs or SDO requests to the drive ([`Heard`]); `None`: not at all (the embedded
    /// drive's bus, which has no other master). A follower (`input.sync_producer` false)
    /// also hears the SYNC it is to follow there, or is refused.
    pub listen: Option<Duration>,
    /// The run is paced by the wall clock (`cycle.pace = "realtime"`): the SYNC a follower
    /// hears in `listen` must come at `input.period_us`.
    pub realtime: bool,
    /// Notified once the bus is the daemon's (no other master heard), before the drive is
    /// configured: the daemon's heartbeat starts then, so a refused run sends nothing.
    pub on_air: Option<std::sync::Arc<tokio::sync::Notify>>,
}

impl BringUp<'_> {
    /// The SDO channel to the drive, with these timeouts and retries.
    pub(crate) fn sdo<'b>(&self, bus: &'b mut AsyncBus) -> Sdo<'b> {
        Sdo::new(bus, self.input.node, self.sdo_timeout).with_retries(self.sdo_retries)
    }
}

fn name(index: u16) -> &'static str {
    match index {
        0x1000 => "device type",
        0x1001 => "error register",
        0x1003 => "pre-defined error field",
        0x1008 => "manufacturer device name",
        0x1009 => "manufacturer hardware version",
        0x100A => "manufacturer software version",
        0x1018 => "identity object",
        0x6071 => "target torque",
        0x6077 => "torque actual value",
        0x60A9 => "SI unit velocity",
        0x60C2 => "interpolation time period",
        0x1006 => "communication cycle period",
        0x1016 => "consumer heartbeat time",
        0x1017 => "producer heartbeat time",
        0x1400..=0x15FF => "RPDO communication parameter",
        0x1600..=0x17FF => "RPDO mapping",
        0x1800..=0x19FF => "TPDO communication parameter",
        0x1A00..=0x1BFF => "TPDO mapping",
        0x6040 => "controlword",
        0x6041 => "statusword",
        0x6060 => "modes of operation",
        0x6061 => "modes of operation display",
        0x6072 => "max torque",
        0x6076 => "motor rated torque",
        0x6502 => "supported drive modes",
        _ => "object",
    }
}

/// A 0x6061 value and its mode, as the messages show it: `0 (no mode)`.
pub(crate) fn mode_shown(code: i8) -> String {
    let name = Mode::from_code(code).map_or_else(|| "reserved".into(), |m| m.to_string());
    format!("{code} ({name})")
}

/// Reads 0x6061 until it shows cyclic synchronous torque, at most `timeout`: a drive may
/// take seconds to change mode (REAL-DRIVES.md), and shows the old mode or a
/// manufacturer's own meanwhile.
async fn confirm_mode(
    sdo: &mut Sdo<'_>,
    node: NodeId,
    timeout: Duration,
) -> Result<(), BringUpError> {
    let asked = Instant::now();
    let mut shown = Vec::new();
    loop {
        let display = sdo.read_uint(0x6061, 0, 1).await? as u8 as i8;
        if display == Mode::CyclicSyncTorque.code() {
            if !shown.is_empty() {
                let meanwhile: Vec<String> = shown.iter().map(|c| mode_shown(*c)).collect();
                tracing::info!(
                    "node {node} confirmed cyclic synchronous torque in 0x6061 after {:.3} s (it showed {} meanwhile)",
                    asked.elapsed().as_secs_f64(),
                    meanwhile.join(", then ")
                );
            }
            return Ok(());
        }
        if shown.last() != Some(&display) {
            shown.push(display);
        }
        let waited = asked.elapsed();
        if waited >= timeout {
            return Err(BringUpError::ModeNotConfirmed {
                node,
                display,
                waited,
            });
        }
        tokio::time::sleep(STOP_POLL.min(timeout - waited)).await;
    }
}

fn object(index: u16, sub: u8) -> String {
    format!("0x{index:04X}:{sub:02X} ({})", name(index))
}

/// Asked before each step of a bring-up: a stop, and its cause, if one was asked for.
pub type StopCheck<'a> = &'a (dyn Fn() -> Option<StopCause> + 'a);

/// The SDO channel to one drive over an async bus endpoint.
pub struct Sdo<'a> {
    bus: &'a mut AsyncBus,
    client: SdoClient,
    retries: u32,
    stop: Option<StopCheck<'a>>,
}

impl<'a> Sdo<'a> {
    /// A client for `node` with a per-response timeout, no retry.
    pub fn new(bus: &'a mut AsyncBus, node: NodeId, timeout: Duration) -> Self {
        Self {
            bus,
            client: SdoClient::new(node, timeout),
            retries: 0,
            stop: None,
        }
    }

    /// Asks `stop` before each read and write: one it answers with a cause is not begun
    /// ([`BringUpError::Stopped`]). A transfer under way is finished, so the drive's SDO
    /// server is never left in the middle of one.
    pub fn with_stop(mut self, stop: StopCheck<'a>) -> Self {
        self.stop = Some(stop);
        self
    }

    fn check_stop(&self) -> Result<(), BringUpError> {
        match self.stop.and_then(|f| f()) {
            Some(cause) => Err(BringUpError::Stopped(cause)),
            None => Ok(()),
        }
    }

    /// Retries a transfer that timed out this many times (a drive busy after a reset
    /// misses the first answer; REAL-DRIVES.md).
    pub fn with_retries(mut self, retries: u32) -> Self {
        self.retries = retries;
        self
    }

    /// Reads an object; `Ok(None)` if the drive has no such object or sub-index, or has
    /// one with no value to give: an entry its maker left without a value (python
    /// canopen's and other stacks' "resource not available", CiA 301's "no data
    /// available") or a write-only one. Those are logged with the abort, and read as
    /// absent: a serial number the drive cannot give refuses no drive.
    pub async fn read_optional(
        &mut self,
        index: u16,
        sub: u8,
    ) -> Result<Option<Vec<u8>>, BringUpError> {
        match self.read(index, sub).await {
            Ok(b) => Ok(Some(b)),
            Err(BringUpError::Sdo {
                source:
                    SdoError::Aborted {
                        code: SdoAbortCode::NoObject | SdoAbortCode::NoSubindex,
                        ..
                    },
                ..
            }) => Ok(None),
            Err(BringUpError::Sdo {
                source:
                    SdoError::Aborted {
                        code:
                            code @ (SdoAbortCode::NoResource
                            | SdoAbortCode::NoData
                            | SdoAbortCode::WriteOnly),
                        ..
                    },
                ..
            }) => {
                tracing::warn!(
                    "node {}: {} has no value to read (aborted {code}): taken as absent",
                    self.client.node(),
                    object(index, sub),
                );
                Ok(None)
            }
            Err(e) => Err(e),
        }
    }

    /// One transfer, retried on timeout: `start` builds its first frame each time.
    async fn request(
        &mut self,
        start: impl Fn(&mut SdoClient) -> Result<can_protocol::CanFrame, SdoError>,
    ) -> Result<Vec<u8>, SdoError> {
        let mut tries = 0;
        loop {
            let first = start(&mut self.client)?;
            match self.transfer_once(first).await {
                Err(SdoError::Timeout { index, sub, .. }) if tries < self.retries => {
                    tries += 1;
                    tracing::warn!(
                        "SDO timeout on {}, retry {tries} of {}",
                        object(index, sub),
                        self.retries
                    );
                }
                r => return r,
            }
        }
    }

    async fn transfer_once(&mut self, first: can_protocol::CanFrame) -> Result<Vec<u8>, SdoError> {
        let _ = self.bus.write_frame(&first);
        loop {
            let wait = self
                .client
                .next_deadline()
                .map_or(Duration::from_millis(10), |d| {
                    d.saturating_duration_since(Instant::now())
                });
            let frame = self.bus.read_frame_timeout(wait).await.ok().flatten();
            let now = Instant::now();
            let step = match frame {
                Some(r) => self.client.on_frame(&r.frame, now),
                None => self.client.poll(now),
            };
            if let Some((index, sub)) = self.client.take_stale() {
                tracing::warn!(
                    "node {}: an answer about {} came in a later transfer (the drive answered a transfer that had timed out, or both tries of it): ignored",
                    self.client.node(),
                    object(index, sub)
                );
            }
            if let Some(step) = step {
                if let Some(f) = step.send {
                    let _ = self.bus.write_frame(&f);
                }
                if let Some(done) = step.done {
                    return done;
                }
            }
        }
    }

    /// Reads an object.
    pub async fn read(&mut self, index: u16, sub: u8) -> Result<Vec<u8>, BringUpError> {
        self.check_stop()?;
        self.request(|c| c.upload(index, sub, Instant::now()))
            .await
            .map_err(|source| BringUpError::Sdo {
                what: "reading",
                object: object(index, sub),
                value: None,
                source,
            })
    }

    /// Reads an object of a fixed size as an unsigned integer.
    pub async fn read_uint(
        &mut self,
        index: u16,
        sub: u8,
        size: usize,
    ) -> Result<u64, BringUpError> {
        let b = self.read(index, sub).await?;
        sized(index, sub, &b, size)
    }

    /// [`Self::read_uint`]; `Ok(None)` if the drive has no such object or sub-index.
    pub async fn read_uint_optional(
        &mut self,
        index: u16,
        sub: u8,
        size: usize,
    ) -> Result<Option<u64>, BringUpError> {
        match self.read_optional(index, sub).await? {
            Some(b) => sized(index, sub, &b, size).map(Some),
            None => Ok(None),
        }
    }

    /// Writes a value and reads it back.
    pub async fn write_checked(
        &mut self,
        index: u16,
        sub: u8,
        value: &Value,
    ) -> Result<(), BringUpError> {
        self.write(index, sub, value).await?;
        let back = self.read(index, sub).await?;
        if back != value.to_bytes() {
            return Err(BringUpError::ReadBack {
                object: object(index, sub),
                wrote: drive_plan::show(value),
                read: format!("{back:02X?}"),
            });
        }
        Ok(())
    }

    /// Writes a value without reading it back (controlword: the drive acts on it).
    pub async fn write(&mut self, index: u16, sub: u8, value: &Value) -> Result<(), BringUpError> {
        self.check_stop()?;
        let bytes = value.to_bytes();
        self.request(|c| c.download(index, sub, &bytes, Instant::now()))
            .await
            .map(|_| ())
            .map_err(|source| BringUpError::Sdo {
                what: "writing",
                object: object(index, sub),
                value: Some(drive_plan::show(value)),
                source,
            })
    }
}

/// `bytes` read from `index:sub` as an unsigned integer of `size` bytes, or the error
/// that names the object and both sizes.
fn sized(index: u16, sub: u8, bytes: &[u8], size: usize) -> Result<u64, BringUpError> {
    if bytes.len() != size {
        return Err(BringUpError::Size {
            object: object(index, sub),
            got: bytes.len(),
            expected: size,
        });
    }
    Ok(le_u64(bytes))
}

/// How often a wait for the drive asks whether to stop.
const STOP_POLL: Duration = Duration::from_millis(10);

/// Another master's frames heard before the bring-up sent anything: the frames that
/// would make the daemon a second master (the SYNC it is to produce, the commands and the
/// SDO channel of its drive, which serves one client at a time).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Heard {
    /// SYNC frames (COB-ID 0x080), counted with the daemon to be the SYNC producer.
    pub syncs: u32,
    /// RPDOs to the drive (the predefined connection set's four: 0x200, 0x300, 0x400,
    /// 0x500 + node).
    pub rpdos: u32,
    /// The last RPDO COB-ID heard.
    pub rpdo_cob_id: u16,
    /// SDO requests to the drive (0x600 + node): another client on its SDO channel.
    pub sdo_requests: u32,
    /// Heartbeats of the daemon's own node-ID (0x700 + `bus.master_node_id`): another
    /// master (or any device) on the node-ID whose heartbeat the drive is to watch.
    pub master_heartbeats: u32,
    /// That node-ID, where its heartbeat was heard.
    pub master: Option<NodeId>,
}

impl Heard {
    /// Whether another master was heard.
    pub fn any(&self) -> bool {
        self.syncs + self.rpdos + self.sdo_requests + self.master_heartbeats > 0
    }

    /// What was heard, as the error says it.
    pub fn describe(&self, node: NodeId) -> String {
        let mut parts = Vec::new();
        if self.syncs > 0 {
            parts.push(format!("{} SYNC frame(s) (COB-ID 0x080)", self.syncs));
        }
        if self.rpdos > 0 {
            parts.push(format!(
                "{} RPDO(s) to node {node} (COB-ID 0x{:03X})",
                self.rpdos, self.rpdo_cob_id
            ));
        }
        if self.sdo_requests > 0 {
            parts.push(format!(
                "{} SDO request(s) to node {node} (COB-ID 0x{:03X}, another SDO client)",
                self.sdo_requests,
                cob::sdo_rx(node)
            ));
        }
        if let Some(m) = self.master {
            parts.push(format!(
                "{} heartbeat(s) of node {m} (COB-ID 0x{:03X}), this daemon's own node-ID",
                self.master_heartbeats,
                cob::heartbeat(m)
            ));
        }
        parts.join(", ")
    }

    /// The COB-IDs counted for `node` and the daemon's node `master`: SYNC, the drive's
    /// four RPDOs, its SDO requests, the daemon's heartbeat.
    fn cob_ids(node: NodeId, master: NodeId) -> [u16; 7] {
        [
            cob::SYNC,
            cob::rpdo(1, node),
            cob::rpdo(2, node),
            cob::rpdo(3, node),
            cob::rpdo(4, node),
            cob::sdo_rx(node),
            cob::heartbeat(master),
        ]
    }

    /// Counts a frame of COB-ID `id` if it is another master's (SYNC only with
    /// `syncs_foreign`: the daemon to be the SYNC producer).
    fn count(&mut self, id: u16, node: NodeId, master: NodeId, syncs_foreign: bool) {
        let [sync, rpdos @ .., sdo, heartbeat] = Self::cob_ids(node, master);
        if id == sync {
            if syncs_foreign {
                self.syncs += 1;
            }
        } else if rpdos.contains(&id) {
            self.rpdos += 1;
            self.rpdo_cob_id = id;
        } else if id == sdo {
            self.sdo_requests += 1;
        } else if id == heartbeat {
            self.master_heartbeats += 1;
            self.master = Some(master);
        }
    }
}

/// SYNCs a follower (`cycle.sync_producer = false`) must hear before its bring-up: three
/// intervals, whose median is the period it follows.
pub const SYNCS_TO_FOLLOW: usize = 4;

/// The SYNC a follower is to follow, from its arrivals `at` in the listen window: at
/// least [`SYNCS_TO_FOLLOW`] of them, and, with `period_us` (a follower paced by the wall
/// clock), their median interval within [`crate::cycle::SYNC_PERIOD_TOLERANCE`] of it. An `asap` follower
/// takes SYNC as it comes.
fn check_followed(
    at: &[Instant],
    node: NodeId,
    period_us: Option<u32>,
    listened: Duration,
) -> Result<(), BringUpError> {
    if at.len() < SYNCS_TO_FOLLOW {
        return Err(BringUpError::NoSyncToFollow {
            node,
            heard: at.len(),
            listened,
        });
    }
    let Some(period_us) = period_us else {
        return Ok(());
    };
    let period = Duration::from_micros(period_us.into());
    // The latest even number of intervals (the oldest dropped from an odd one).
    let mut intervals: Vec<Duration> = at[1 - at.len() % 2..]
        .windows(2)
        .map(|w| w[1].saturating_duration_since(w[0]))
        .collect();
    let (measured, off) = followed_period(&mut intervals, period);
    if off {
        return Err(BringUpError::SyncPeriod {
            node,
            measured,
            intervals: intervals.len(),
            listened,
            period_us,
        });
    }
    tracing::info!(
        "following the SYNC of another producer: every {:.3} ms (the median of {} intervals heard), cycle.period_us = {}",
        measured.as_secs_f64() * 1e3,
        intervals.len(),
        period_us
    );
    Ok(())
}

/// What a listen window keeps of what it hears ([`listen`]).
#[derive(Default)]
struct Ear {
    /// Another master's frames.
    heard: Heard,
    /// Each SYNC's arrival, with another producer to follow (`cycle.sync_producer =
    /// false`).
    followed: Vec<Instant>,
}

/// Listens until `end`, asking `stop` every [`STOP_POLL`], keeping what it hears in `ear`
/// if given (another master's frames as [`Heard::count`] counts them; the SYNCs to follow
/// where `input` has another SYNC producer); with `until_alive`, returns `true` at the
/// node's boot-up or heartbeat.
async fn listen(
    bus: &mut AsyncBus,
    input: &PlanInput<'_>,
    end: Instant,
    until_alive: bool,
    mut ear: Option<&mut Ear>,
    stop: StopCheck<'_>,
) -> Result<bool, BringUpError> {
    let node = input.node;
    while let Some(left) = end.checked_duration_since(Instant::now()) {
        if let Some(cause) = stop() {
            return Err(BringUpError::Stopped(cause));
        }
        match bus.read_frame_timeout(left.min(STOP_POLL)).await {
            Ok(Some(r)) => {
                let id = r.frame.standard_id().unwrap_or(u16::MAX);
                if let Some(e) = ear.as_deref_mut() {
                    // (Also a frame queued before the filters were set.)
                    e.heard.count(id, node, input.master, input.sync_producer);
                    if id == cob::SYNC && !input.sync_producer {
                        e.followed.push(r.timestamp);
                    }
                }
                if until_alive
                    && let Ok(hb) = Heartbeat::decode(&r.frame)
                    && hb.node == node
                {
                    return Ok(true);
                }
            }
            Ok(None) => {}
            Err(_) => return Ok(false),
        }
    }
    Ok(false)
}

/// Reads what the plan needs to know of the drive: [`drive_plan::QUERIED`], the PDO
/// parameters, and whether 0x6072 and 0x60A9 take writes (by writing back what they hold:
/// no change on the drive). An absent object is a fact, not an error.
pub async fn gather_facts(
    sdo: &mut Sdo<'_>,
    want_max_torque_write: bool,
) -> Result<DriveFacts, BringUpError> {
    let mut facts = DriveFacts {
        source: "SDO".into(),
        from_drive: true,
        ..DriveFacts::default()
    };
    let read = async |sdo: &mut Sdo<'_>,
                      facts: &mut DriveFacts,
                      i: u16,
                      s: u8|
           -> Result<Option<Vec<u8>>, BringUpError> {
        let b = sdo.read_optional(i, s).await?;
        if let Some(bytes) = &b {
            let raw = le_u64(bytes);
            // Sign-extend the signed objects the plan compares (0x60C2:02, 0x6060).
            let value = if (i, s) == (0x60C2, 2) || i == 0x6060 {
                i64::from(raw as u8 as i8)
            } else {
                raw as i64
            };
            facts.entries.insert(
                (i, s),
                Fact {
                    value: Some(value),
                    writable: None,
                },
            );
        }
        Ok(b)
    };
    for (i, s) in drive_plan::QUERIED {
        read(sdo, &mut facts, i, s).await?;
    }
    // The heartbeats it watches beyond the first, for the plan to choose an entry.
    let watches = facts.value(0x1016, 0).unwrap_or(0).clamp(0, 127) as u8;
    for sub in 2..=watches {
        read(sdo, &mut facts, 0x1016, sub).await?;
    }
    for kind in [PdoKind::Receive, PdoKind::Transmit] {
        for n in 1..=512u16 {
            let ci = kind.comm_index(n);
            if read(sdo, &mut facts, ci, 1).await?.is_none() {
                break;
            }
            if n <= 2 {
                for sub in [2, 3, 5] {
                    read(sdo, &mut facts, ci, sub).await?;
                }
                let mi = kind.mapping_index(n);
                for sub in 0..=3 {
                    read(sdo, &mut facts, mi, sub).await?;
                }
            }
        }
    }
    let probe_write = async |sdo: &mut Sdo<'_>,
                             facts: &mut DriveFacts,
                             i: u16,
                             value: Value|
           -> Result<(), BringUpError> {
        let writable = match sdo.write(i, 0, &value).await {
            Ok(()) => true,
            Err(BringUpError::Sdo {
                source:
                    SdoError::Aborted {
                        code:
                            SdoAbortCode::ReadOnly
                            | SdoAbortCode::UnsupportedAccess
                            | SdoAbortCode::DeviceState,
                        ..
                    },
                ..
            }) => false,
            Err(e) => return Err(e),
        };
        if let Some(f) = facts.entries.get_mut(&(i, 0)) {
            f.writable = Some(writable);
        }
        Ok(())
    };
    if let Some(v) = facts.value(0x60A9, 0) {
        probe_write(sdo, &mut facts, 0x60A9, Value::U32(v as u32)).await?;
    }
    if want_max_torque_write && let Some(v) = facts.value(0x6072, 0) {
        probe_write(sdo, &mut facts, 0x6072, Value::U16(v as u16)).await?;
    }
    Ok(facts)
}

/// Brings the drive up to operation enabled in CST. `bus` is the tokio side's endpoint;
/// its filters are set for SDO responses, heartbeat and EMCY of the drive.
///
/// Order (REAL-DRIVES.md): alive (else reset communication), no other master's SYNC
/// heard ([`BringUp::listen`]), pre-operational, a drive
/// found switched on or enabled brought down (quick stop, disable voltage), what the
/// drive has, the plan (refused before any write if the drive cannot run the config),
/// target torque 0, PDOs by the CiA 301 procedure, SYNC period, heartbeats, halt cleared
/// where it was left set, 0x6060 = 10, every write read back; NMT start; 0x6061 = 10
/// confirmed (read until it is, up to [`BringUp::mode_timeout`]); then one CiA 402
/// transition at a time, each confirmed in 0x6041.
pub async fn bring_up(bus: &mut AsyncBus, b: &BringUp<'_>) -> Result<DriveInfo, BringUpError> {
    bring_up_until(bus, b, &|| None).await
}

/// [`bring_up`], asking `stop` before each step (each SDO transfer, every
/// 10 ms of a wait). A stop asked for ends it with
/// [`BringUpError::Interrupted`]: from the first SDO on, the drive is first brought down
/// (quick stop if enabled, disable voltage, confirmed in 0x6041 within the stop timeout),
/// as the cycle's safe stop does. A bring-up that fails after the drive was started is
/// brought down the same way before its error is returned (what it left is logged). A
/// drive left disabled that the bring-up had set to watch the daemon's heartbeat is
/// released ([`release`]), as after a run: the heartbeat ends with the command.
pub async fn bring_up_until(
    bus: &mut AsyncBus,
    b: &BringUp<'_>,
    stop: StopCheck<'_>,
) -> Result<DriveInfo, BringUpError> {
    let mut progress = Progress::default();
    let e = match steps(bus, b, stop, &mut progress).await {
        Ok(info) => return Ok(info),
        Err(e) => e,
    };
    let stage = progress.stage;
    // Disabled from the start of its configuration (found so, or brought down then)
    // until the NMT start; afterwards, only if brought down now.
    let (e, disabled) = match e {
        BringUpError::Stopped(cause) => {
            let left = match stage {
                Stage::Waiting => Left::Untouched,
                Stage::Configuring | Stage::Enabling => {
                    bring_down(&mut b.sdo(bus), b.stop_timeout, true).await
                }
            };
            match &left {
                Left::Unconfirmed(why) => {
                    tracing::error!("bring-up stopped by {}: {why}", cause.name())
                }
                _ => tracing::info!("bring-up stopped by {} {stage}", cause.name()),
            }
            let disabled = matches!(left, Left::Disabled { .. });
            let stopped = Interrupted { cause, stage, left };
            (BringUpError::Interrupted(stopped), disabled)
        }
        // Failed once the drive was started (a transition or the mode not confirmed, an
        // SDO that failed): the enable may have gone through.
        e if stage == Stage::Enabling => {
            let left = bring_down(&mut b.sdo(bus), b.stop_timeout, true).await;
            match &left {
                Left::Disabled { state, statusword } => tracing::warn!(
                    "bring-up failed while enabling the drive: brought it down to {state} (statusword 0x{statusword:04X}, read back)"
                ),
                Left::Unconfirmed(why) => tracing::error!(
                    "bring-up failed while enabling the drive, and it could not be confirmed disabled: {why}"
                ),
                Left::Untouched => {}
            }
            (e, matches!(left, Left::Disabled { .. }))
        }
        e => (e, true),
    };
    if let Some(sub) = progress.watching
        && disabled
    {
        release(&mut b.sdo(bus), b.input.node, sub).await;
    }
    Err(e)
}

/// How far [`steps`] got.
#[derive(Default)]
struct Progress {
    stage: Stage,
    /// The drive was set to watch the daemon's heartbeat, in this entry of 0x1016.
    watching: Option<u8>,
}

/// Quick stop if the drive is enabled (with `quick_stop_first`), then disable voltage, each
/// step confirmed in 0x6041 (read until it shows: a drive may take a transition a while
/// after its controlword, to engage its brake), all within `timeout` (the first half for
/// the quick stop, as in the cycle's safe stop).
pub(crate) async fn bring_down(
    sdo: &mut Sdo<'_>,
    timeout: Duration,
    quick_stop_first: bool,
) -> Left {
    let start = Instant::now();
    let quick_stop_until = start
        + if quick_stop_first {
            timeout / 2
        } else {
            Duration::ZERO
        };
    let mut sent = None;
    loop {
        let sw = match sdo.read_uint(0x6041, 0, 2).await {
            Ok(v) => v as u16,
            Err(e) => return Left::Unconfirmed(e.to_string()),
        };
        let state = State::from_statusword(sw);
        let quick = Instant::now() < quick_stop_until;
        let cmd = match state {
            Some(s @ (State::SwitchOnDisabled | State::NotReadyToSwitchOn | State::Fault)) => {
                return Left::Disabled {
                    state: s,
                    statusword: sw,
                };
            }
            Some(State::OperationEnabled) if quick => Some(Command::QuickStop),
            // Its quick stop (0x605A) under way, or its fault reaction.
            Some(State::QuickStopActive) if quick => None,
            Some(State::FaultReactionActive) => None,
            _ => Some(Command::DisableVoltage),
        };
        if start.elapsed() > timeout {
            let state = state.map_or_else(|| "an undefined state".to_owned(), |s| s.to_string());
            return Left::Unconfirmed(format!(
                "still in {state} (statusword 0x{sw:04X}) after {timeout:?}"
            ));
        }
        match cmd {
            Some(c) if sent != Some((c, state)) => {
                if let Err(e) = sdo.write(0x6040, 0, &Value::U16(c.controlword())).await {
                    return Left::Unconfirmed(e.to_string());
                }
                sent = Some((c, state));
            }
            _ => tokio::time::sleep(Duration::from_millis(2)).await,
        }
    }
}

/// The bring-up's steps, `progress` kept up to date for [`bring_up_until`].
async fn steps(
    bus: &mut AsyncBus,
    b: &BringUp<'_>,
    stop: StopCheck<'_>,
    progress: &mut Progress,
) -> Result<DriveInfo, BringUpError> {
    let node = b.input.node;
    let mut filters = vec![
        CanFilter::standard(cob::sdo_tx(node)),
        CanFilter::standard(cob::heartbeat(node)),
        CanFilter::standard(cob::emcy(node)),
        // Another master's NMT commands to the drive, for the supervision of the run.
        CanFilter::standard(cob::NMT),
    ];
    let window = b.listen;
    if window.is_some() {
        // Another master, before the bring-up only (`listen`): its SYNC, its commands and
        // SDO requests to the drive, a heartbeat of the daemon's node-ID.
        filters.extend(Heard::cob_ids(node, b.input.master).map(CanFilter::standard));
    }
    bus.set_filters(&filters)?;
    let started = Instant::now();
    let mut ear = Ear::default();
    let another_master = |heard| {
        Err(BringUpError::AnotherMaster {
            node,
            heard,
            listened: started.elapsed(),
        })
    };
    // 1. Alive? Otherwise reset its communication and wait for the boot-up.
    let watching = window.is_some();
    let alive = async |bus: &mut AsyncBus, ear: Option<&mut Ear>| {
        let end = Instant::now() + b.timeout;
        listen(bus, &b.input, end, true, ear, stop).await
    };
    if !alive(bus, watching.then_some(&mut ear)).await? {
        if ear.heard.any() {
            return another_master(ear.heard);
        }
        bus.write_frame(
            &NmtMessage {
                command: NmtCommand::ResetCommunication,
                target: Some(node),
            }
            .encode(),
        )?;
        if !alive(bus, watching.then_some(&mut ear)).await? {
            return Err(BringUpError::NoBootUp {
                node,
                waited: b.timeout,
            });
        }
    }
    // No other master: the bus listened to for the rest of the window.
    if let Some(window) = window {
        listen(bus, &b.input, started + window, false, Some(&mut ear), stop).await?;
        if ear.heard.any() {
            return another_master(ear.heard);
        }
        // A follower: the SYNC it is to follow, before anything is sent.
        if !b.input.sync_producer {
            let period_us = b.realtime.then_some(b.input.period_us);
            check_followed(&ear.followed, node, period_us, started.elapsed())?;
        }
        bus.set_filters(&filters[..4])?;
    }
    if let Some(n) = &b.on_air {
        n.notify_one();
    }
    // Whatever state it is in, configure in pre-operational.
    if let Some(cause) = stop() {
        return Err(BringUpError::Stopped(cause));
    }
    progress.stage = Stage::Configuring;
    bus.write_frame(
        &NmtMessage {
            command: NmtCommand::EnterPreOperational,
            target: Some(node),
        }
        .encode(),
    )?;
    // 2. A drive left switched on or enabled (by another master, or a run that crashed):
    // its power stage off before anything of it is changed, a stop asked for meanwhile
    // heeded once it is off. (A device without a statusword is refused below, as no
    // CiA 402 drive.)
    let sw = b
        .sdo(bus)
        .with_stop(stop)
        .read_uint_optional(0x6041, 0, 2)
        .await?
        .map(|v| v as u16);
    if let Some(sw) = sw
        && let Some(state @ (State::SwitchedOn | State::OperationEnabled | State::QuickStopActive)) =
            State::from_statusword(sw)
    {
        tracing::warn!(
            "node {node} is in {state} (statusword 0x{sw:04X}) before its bring-up: left so by another master or an earlier run, it is brought down before it is configured"
        );
        if let Left::Unconfirmed(why) = bring_down(&mut b.sdo(bus), b.stop_timeout, true).await {
            return Err(BringUpError::NotDisabled { node, state, why });
        }
    }
    let mut sdo = b.sdo(bus).with_stop(stop);
    // 3. What is it, and what does it have?
    let facts = gather_facts(&mut sdo, b.input.drive.write_max_torque_permille.is_some()).await?;
    let device_type = facts.value(0x1000, 0).unwrap_or(0) as u32;
    let identity = [1, 2, 3, 4].map(|s| facts.value(0x1018, s).map(|v| v as u32));
    let supported_modes = facts.value(0x6502, 0).map(|v| v as u32);
    tracing::info!(
        "node {node}: device type 0x{device_type:08X}, vendor {}, product {}, revision {}, serial {}, supported modes {}",
        hex(identity[0]),
        hex(identity[1]),
        hex(identity[2]),
        hex(identity[3]),
        hex(supported_modes)
    );
    let plan = drive_plan::plan(&b.input, &facts);
    for f in &plan.fallbacks {
        tracing::warn!("fallback: {f}");
    }
    for w in &plan.warnings {
        tracing::warn!("{w}");
    }
    if !plan.usable() {
        if supported_modes.is_some_and(|m| !cia402::supports(m, Mode::CyclicSyncTorque)) {
            return Err(BringUpError::CstNotSupported {
                node,
                value: supported_modes.unwrap_or(0),
            });
        }
        if !cia402::is_cia402_device(device_type) {
            return Err(BringUpError::NotCia402 {
                node,
                value: device_type,
            });
        }
        return Err(BringUpError::Unusable {
            node,
            reasons: plan.missing.clone(),
        });
    }
    // 4. The plan's writes, each read back.
    for w in &plan.writes {
        tracing::debug!(
            "write {} = {} ({})",
            object(w.index, w.sub),
            drive_plan::show(&w.value),
            w.why
        );
        sdo.write_checked(w.index, w.sub, &w.value).await?;
        if w.index == can_protocol::profile::index::CONSUMER_HEARTBEAT {
            progress.watching = Some(w.sub);
        }
    }
    // 5. Start, then CiA 402 to operation enabled (fault reset first if faulted).
    sdo.check_stop()?;
    progress.stage = Stage::Enabling;
    sdo.bus.write_frame(
        &NmtMessage {
            command: NmtCommand::Start,
            target: Some(node),
        }
        .encode(),
    )?;
    confirm_mode(&mut sdo, node, b.mode_timeout).await?;
    walk_to(&mut sdo, Target::OperationEnabled, b.timeout).await?;
    Ok(DriveInfo {
        device_type,
        identity,
        supported_modes,
        plan,
        released: false,
    })
}

/// After a run whose safe stop the drive confirmed: it no longer watches the daemon's
/// heartbeat (the plan's entry `sub` of 0x1016 = 0, read back), which ends with the run.
/// A drive that outlives the run would otherwise take the end for a lost master a few
/// heartbeat periods later: EMCY 0x8130, its fault reaction, an entry in its error
/// history, after every run.
/// Returns whether it was released.
pub async fn release(sdo: &mut Sdo<'_>, node: NodeId, sub: u8) -> bool {
    match sdo.write_checked(0x1016, sub, &Value::U32(0)).await {
        Ok(()) => {
            tracing::info!(
                "node {node} released: it no longer watches the daemon's heartbeat (0x1016:{sub:02X} = 0), which ends with the run"
            );
            true
        }
        Err(e) => {
            tracing::warn!(
                "node {node} still watches the daemon's heartbeat, which ends with the run, and will react to it as to a lost master: {e}"
            );
            false
        }
    }
}

/// An optional 32-bit value as the reports print it: `0x0000ABCD`, or `absent`.
pub(crate) fn hex(v: Option<u32>) -> String {
    v.map_or_else(|| "absent".to_owned(), |v| format!("0x{v:08X}"))
}

/// The unsigned value of up to 8 little-endian bytes (as an SDO upload returns them).
pub(crate) fn le_u64(bytes: &[u8]) -> u64 {
    let mut x = [0u8; 8];
    let n = bytes.len().min(8);
    x[..n].copy_from_slice(&bytes[..n]);
    u64::from_le_bytes(x)
}

/// Steps the drive towards `target` by controlword writes, confirming the statusword at
/// each step, each within `timeout`.
pub async fn walk_to(
    sdo: &mut Sdo<'_>,
    target: Target,
    timeout: Duration,
) -> Result<(), BringUpError> {
    let start = Instant::now();
    let mut last_cmd = None;
    loop {
        let sw = sdo.read_uint(0x6041, 0, 2).await? as u16;
        let state = State::from_statusword(sw);
        let Some(current) = state else {
            return Err(BringUpError::Transition {
                target,
                waited: start.elapsed(),
                state: "an undefined state".into(),
                statusword: sw,
            });
        };
        match cia402::next_command(current, target) {
            None if current == target.state() => return Ok(()),
            cmd => {
                if start.elapsed() > timeout {
                    return Err(BringUpError::Transition {
                        target,
                        waited: timeout,
                        state: current.to_string(),
                        statusword: sw,
                    });
                }
                if let Some(cmd) = cmd
                    && last_cmd != Some((cmd, current))
                {
                    if cmd == Command::FaultReset {
                        sdo.write(0x6040, 0, &Value::U16(0)).await?;
                    }
                    sdo.write(0x6040, 0, &Value::U16(cmd.controlword())).await?;
                    last_cmd = Some((cmd, current));
                } else {
                    tokio::time::sleep(Duration::from_millis(2)).await;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_follower_takes_the_median_sync_interval_and_needs_four_syncs() {
        let node = NodeId::new(2).unwrap_or_else(|_| unreachable!());
        let ms = |m: f64| Duration::from_secs_f64(m / 1e3);
        let t0 = Instant::now();
        let at = |gaps: &[f64]| {
            let mut t = t0;
            let mut v = vec![t];
            for g in gaps {
                t += ms(*g);
                v.push(t);
            }
            v
        };
        let period = Some(1000);
        let listened = ms(250.0);
        // Jitter both ways and a period the producer skipped: the median is the period.
        let jittery = at(&[0.93, 1.08, 2.0, 1.02, 0.97]);
        assert!(check_followed(&jittery, node, period, listened).is_ok());
        // 9 % off passes, 12 % does not.
        assert!(check_followed(&at(&[1.09, 1.09, 1.09]), node, period, listened).is_ok());
        let e = check_followed(&at(&[1.12, 1.12, 1.12]), node, period, listened).unwrap_err();
        assert!(
            matches!(e, BringUpError::SyncPeriod { intervals: 2, period_us: 1000, measured, .. } if measured == ms(1.12)),
            "{e}"
        );
        assert!(e.to_string().contains("comes every 1.120 ms"), "{e}");
        // A second producer at the period beside the first, 0.05 ms after it: every other
        // interval short. The median of the latest even number of them is half the period,
        // whichever interval came first and however many (the oldest of an odd number
        // dropped), where the middle one of an odd number would be either.
        for n in [6, 7] {
            let pairs: Vec<f64> = (0..n).map(|i| [0.05, 0.95][i % 2]).collect();
            let e = check_followed(&at(&pairs), node, period, listened).unwrap_err();
            assert!(
                matches!(e, BringUpError::SyncPeriod { intervals: 6, measured, .. } if measured == ms(0.5)),
                "{n}: {e}"
            );
        }
        // Three SYNCs are too few, whatever their period; an asap follower takes any.
        let e = check_followed(&at(&[1.0, 1.0]), node, period, listened).unwrap_err();
        assert!(
            matches!(e, BringUpError::NoSyncToFollow { heard: 3, .. }),
            "{e}"
        );
        assert!(check_followed(&at(&[5.0, 5.0, 5.0]), node, None, listened).is_ok());
    }

    #[test]
    fn only_another_masters_frames_to_this_drive_are_heard() {
        let node = NodeId::new(5).unwrap_or_else(|_| unreachable!());
        let master = NodeId::new(127).unwrap_or_else(|_| unreachable!());
        let mut h = Heard::default();
        // The drive's own frames, another node's channels, and SYNC with another producer
        // expected: none of them.
        for id in [
            0x185, 0x285, 0x585, 0x705, 0x085, 0x206, 0x604, 0x080, 0x77E,
        ] {
            h.count(id, node, master, false);
        }
        assert!(!h.any(), "{h:?}");
        for id in [0x205, 0x305, 0x405, 0x505, 0x605, 0x080, 0x77F] {
            h.count(id, node, master, true);
        }
        assert_eq!(
            h,
            Heard {
                syncs: 1,
                rpdos: 4,
                rpdo_cob_id: 0x505,
                sdo_requests: 1,
                master_heartbeats: 1,
                master: Some(master),
            }
        );
        assert_eq!(
            h.describe(node),
            "1 SYNC frame(s) (COB-ID 0x080), 4 RPDO(s) to node 5 (COB-ID 0x505), 1 SDO request(s) to node 5 (COB-ID 0x605, another SDO client), 1 heartbeat(s) of node 127 (COB-ID 0x77F), this daemon's own node-ID"
        );
    }
}
