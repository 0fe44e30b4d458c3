//! The emulated CiA 402 drive: a CANopen slave (NMT, SDO server, heartbeat, EMCY,
//! synchronous PDOs) over the object dictionary of [`objects`], driving the [`Plant`].
//!
//! Sans-IO like the protocol state machines it is built on: frames and `now` go in
//! ([`Drive::on_frame`], [`Drive::poll`]); frames to send and records to log come out
//! ([`Drive::take_output`], [`Drive::records`]). The binary and the in-process endpoint
//! only move frames between this and a bus.
//!
//! The one-period latch (CiA 301 synchronous RPDO): an RPDO received between SYNC k-1 and
//! SYNC k is applied at SYNC k, after the plant has been advanced to the SYNC instant and
//! sampled. So a torque sent after SYNC k acts from SYNC k+1.

pub mod objects;

use std::time::{Duration, Instant};

use can_protocol::cia402::{self, Mode, PowerStateMachine, QuickStopOption, State, Transition};
use can_protocol::cob::NodeId;
use can_protocol::emcy::{self, Emcy};
use can_protocol::heartbeat::{
    ConsumerEntry, Heartbeat, HeartbeatConsumer, HeartbeatEvent, HeartbeatProducer,
};
use can_protocol::nmt::{NmtAction, NmtSlave, NmtState};
use can_protocol::od::{ObjectDictionary, Slot, Value};
use can_protocol::pdo::{self, PdoKind, PdoMapping, sign_extend, transmission};
use can_protocol::sdo::{SdoAbortCode, SdoServer, SdoTarget};
use can_protocol::sync::SyncMessage;
use can_protocol::{CanFrame, CanId};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};
use serde::Serialize;

use crate::drive_config::DriveConfig;
use crate::emulator_config::{Clock, EmulatorConfig, Quirks, UnderHalt};
use crate::params::PlantParams;
use crate::physics::{Event, Plant, Truth};
use objects::index;

/// The plant and the drive's measurements at one SYNC.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, schemars::JsonSchema)]
pub struct SyncSample {
    /// SYNCs processed so far (1 for the first).
    pub sync: u64,
    /// The plant truth at the SYNC instant.
    pub truth: Truth,
    /// Drive state after the latch.
    pub state: State,
    /// `state` as a number (CiA 402 order: 4 operation enabled, 7 fault, ...).
    pub state_code: u8,
    /// Statusword sent.
    pub statusword: u16,
    /// Position actual sent \[counts\].
    pub position_counts: i32,
    /// Velocity actual sent [velocity units].
    pub velocity_units: i32,
    /// Torque applied from this SYNC on [per mille of rated].
    pub torque_permille: i16,
}

/// Something the drive did or noticed, for the log.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, schemars::JsonSchema)]
pub enum Record {
    /// One SYNC processed.
    Sync(SyncSample),
    /// A plant event (stick, impact, ...).
    Plant(Event),
    /// A CiA 402 transition.
    Transition {
        /// Number 0-16.
        number: u8,
        /// Before.
        from: State,
        /// After.
        to: State,
    },
    /// The NMT state changed.
    Nmt(NmtState),
    /// A fault: EMCY sent with this code.
    Fault {
        /// Error code (0x603F).
        code: u16,
    },
    /// Fault reset: EMCY 0x0000 sent.
    FaultReset,
    /// An RPDO with the wrong length was refused.
    RpdoLength {
        /// Its COB-ID.
        cob_id: u16,
        /// Its length.
        got: u8,
        /// The mapped length.
        expected: u8,
    },
    /// A second RPDO on the same COB-ID arrived before the SYNC: another node may be
    /// sending to this drive.
    RpdoOverwrite {
        /// Its COB-ID.
        cob_id: u16,
    },
    /// A synchronous RPDO came after the synchronous window (0x1007) had closed and was
    /// discarded (CiA 301): the drive keeps its previous command for the next SYNC.
    RpdoOutsideWindow {
        /// Its COB-ID.
        cob_id: u16,
        /// When it came, after the SYNC \[us\].
        after_us: u64,
        /// The window \[us\].
        window_us: u32,
    },
    /// A CAN error frame of the drive's controller (its socket), one per class.
    CanError {
        /// `bus_off`, `error_passive`, `error_warning`, `no_ack`, ...
        class: &'static str,
    },
    /// The drive was power-cycled by fault injection (`power_cycle_at_sync`).
    PowerCycled {
        /// At this SYNC number.
        sync: u64,
    },
    /// A frame was dropped or corrupted by fault injection.
    Injected {
        /// COB-ID.
        cob_id: u16,
        /// True for corruption, false for a drop.
        corrupted: bool,
    },
}

/// Counters over the drive's life.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, schemars::JsonSchema)]
pub struct DriveStats {
    /// CAN error frames its controller reported (each class of each frame counted).
    pub can_errors: u64,
    /// SYNCs processed.
    pub syncs: u64,
    /// RPDOs applied.
    pub rpdos: u64,
    /// RPDOs refused for their length.
    pub rpdo_bad_length: u64,
    /// RPDOs overwritten before a SYNC (more than one per cycle).
    pub rpdo_overwrites: u64,
    /// Synchronous RPDOs discarded for coming after the synchronous window (0x1007).
    pub rpdo_outside_window: u64,
    /// TPDOs dropped by fault injection.
    pub tpdo_dropped: u64,
    /// Times the host held the drive's thread still (a stall, SIGSTOP) and, the master
    /// pacing by virtual time and the plant on the `sync` clock, its watches did not count
    /// that time ([`Drive::held_still`]).
    pub held_still: u64,
    /// TPDOs corrupted by fault injection.
    pub tpdo_corrupted: u64,
}

/// The [`Slot`]s of a mapping's entries, resolved when the PDOs are loaded: the drive
/// reads or writes them every cycle.
fn slots_of(od: &ObjectDictionary, m: &PdoMapping) -> [Slot; pdo::MAX_ENTRIES] {
    let mut slots = [od.slot(0, 0); pdo::MAX_ENTRIES];
    for (s, e) in slots.iter_mut().zip(m.entries()) {
        *s = od.slot(e.index, e.sub);
    }
    slots
}

/// The slots of the objects the drive reads or writes at every SYNC.
#[derive(Clone, Copy, Debug)]
struct Hot {
    cycle_period: Slot,
    interpolation_value: Slot,
    interpolation_exponent: Slot,
    rated_torque: Slot,
    /// mNm per unit of 0x6076: the drive's maker's (`can_protocol::makers`).
    rated_torque_mnm_per_unit: f64,
    max_torque: Slot,
    si_velocity: Slot,
    target_torque: Slot,
    position_actual: Slot,
    velocity_actual: Slot,
    torque_actual: Slot,
    statusword: Slot,
    cob_id_sync: Slot,
    sync_window: Slot,
}

impl Hot {
    fn of(od: &ObjectDictionary) -> Self {
        Self {
            cycle_period: od.slot(index::CYCLE_PERIOD, 0),
            interpolation_value: od.slot(index::INTERPOLATION_PERIOD, 1),
            interpolation_exponent: od.slot(index::INTERPOLATION_PERIOD, 2),
            rated_torque: od.slot(index::RATED_TORQUE, 0),
            rated_torque_mnm_per_unit: {
                let id = |sub| {
                    od.get(index::IDENTITY, sub)
                        .and_then(|v| v.as_i64())
                        .map(|v| v as u32)
                };
                can_protocol::makers::units_of(id(1), id(2))
                    .rated_torque
                    .nm_per_unit()
                    * 1000.0
            },
            max_torque: od.slot(index::MAX_TORQUE, 0),
            si_velocity: od.slot(index::SI_UNIT_VELOCITY, 0),
            target_torque: od.slot(index::TARGET_TORQUE, 0),
            position_actual: od.slot(index::POSITION_ACTUAL, 0),
            velocity_actual: od.slot(index::VELOCITY_ACTUAL, 0),
            torque_actual: od.slot(index::TORQUE_ACTUAL, 0),
            statusword: od.slot(index::STATUSWORD, 0),
            cob_id_sync: od.slot(index::COB_ID_SYNC, 0),
            sync_window: od.slot(index::SYNC_WINDOW, 0),
        }
    }
}

#[derive(Clone, Debug)]
struct RxPdo {
    cob_id: u16,
    mapping: PdoMapping,
    slots: [Slot; pdo::MAX_ENTRIES],
    synchronous: bool,
    pending: Option<([u8; 8], u8)>,
}

#[derive(Clone, Debug)]
struct TxPdo {
    cob_id: u16,
    mapping: PdoMapping,
    slots: [Slot; pdo::MAX_ENTRIES],
    /// Transmission type (CiA 301 Table 67).
    tt: u8,
    counter: u8,
    /// Minimum time between two transmissions of an event-driven TPDO (sub 3).
    inhibit: Duration,
    /// Event-driven TPDOs are also sent this often (sub 5; absent or 0: never).
    event_timer: Option<Duration>,
    last_sent: Option<Instant>,
    last_data: Option<([u8; 8], u8)>,
    /// An event came while inhibited: send when the inhibit time is over.
    pending: bool,
}

impl TxPdo {
    fn event_driven(&self) -> bool {
        self.tt >= transmission::EVENT_MANUFACTURER
    }

    /// When this event-driven TPDO next has to be looked at.
    fn next_deadline(&self) -> Option<Instant> {
        if !self.event_driven() {
            return None;
        }
        let last = self.last_sent?;
        let inhibit_end = self.pending.then_some(last + self.inhibit);
        let timer = self.event_timer.map(|t| last + t);
        inhibit_end.into_iter().chain(timer).min()
    }
}

/// A change of mode under way (`quirks.mode_switch_ms`).
#[derive(Clone, Copy, Debug)]
struct ModeSwitch {
    /// The mode asked for.
    code: i8,
    /// When it takes effect; `None` until the drive has stamped the request.
    due: Option<Instant>,
}

/// The object dictionary with the drive logic that reacts to SDO writes.
struct Core {
    od: ObjectDictionary,
    /// The mode in effect (0x6061; kept here, since a drive's EDS may lack 0x6061).
    mode: i8,
    /// A change of mode asked for that has not taken effect yet.
    switch: Option<ModeSwitch>,
    quirks: Quirks,
    power: PowerStateMachine,
    pdo_dirty: bool,
    heartbeat_dirty: bool,
    transitions: Vec<Transition>,
    /// Controlwords that have come and not taken effect yet, oldest first, each with when
    /// it does (`quirks.state_change_ms`; `None` until the drive has stamped it).
    held_controlwords: std::collections::VecDeque<(u16, Option<Instant>)>,
}

impl Core {
    fn apply_controlword(&mut self, word: u16) {
        if self.quirks.state_change_ms > 0 {
            self.held_controlwords.push_back((word, None));
        } else {
            self.take_controlword(word);
        }
    }

    /// `word` in effect now: its transition, if it makes one.
    fn take_controlword(&mut self, word: u16) {
        if let Some(t) = self.power.on_controlword(word) {
            self.transitions.push(t);
        }
    }

    fn mode(&self) -> Option<Mode> {
        Mode::from_code(self.mode)
    }

    /// `code` in effect from now: 0x6061 shows it.
    fn set_mode(&mut self, code: i8) {
        self.mode = code;
        self.switch = None;
        self.od.set(index::MODES_DISPLAY, 0, Value::I8(code));
    }

    /// A 0x6060 write of `code`, as this drive takes it (its quirks).
    fn write_mode(&mut self, data: &[u8], code: i8) -> Result<(), SdoAbortCode> {
        let halted = self
            .od
            .get_i64(index::CONTROLWORD, 0)
            .is_some_and(|w| w as u16 & cia402::cw::HALT != 0);
        let under_halt = if halted {
            self.quirks.mode_change_under_halt
        } else {
            UnderHalt::Taken
        };
        if under_halt == UnderHalt::Refused {
            return Err(SdoAbortCode::DeviceState);
        }
        self.od.write(index::MODES, 0, data)?;
        match under_halt {
            UnderHalt::Ignored => {}
            _ if self.quirks.mode_switch_ms == 0 || code == self.mode => self.set_mode(code),
            _ => self.switch = Some(ModeSwitch { code, due: None }),
        }
        Ok(())
    }

    /// Whether this drive accepts mode `code`: as 0x6502 says where the drive has it,
    /// else the modes the emulator implements.
    fn accepts_mode(&self, code: i8) -> bool {
        if code == 0 {
            return true;
        }
        let Some(mode) = Mode::from_code(code) else {
            return false;
        };
        match self.od.get_i64(index::SUPPORTED_MODES, 0) {
            Some(bits) => cia402::supports(bits as u32, mode),
            None => objects::MODES.contains(&mode),
        }
    }
}

impl SdoTarget for Core {
    fn sdo_upload(&mut self, i: u16, sub: u8) -> Result<Vec<u8>, SdoAbortCode> {
        self.od.sdo_upload(i, sub)
    }

    fn sdo_download_check(
        &mut self,
        i: u16,
        sub: u8,
        size: Option<u32>,
    ) -> Result<(), SdoAbortCode> {
        self.od.sdo_download_check(i, sub, size)
    }

    fn sdo_download(&mut self, i: u16, sub: u8, data: &[u8]) -> Result<(), SdoAbortCode> {
        if i == index::MODES && sub == 0 {
            // A mode this drive does not implement is refused as an invalid value, as real
            // drives do, not silently accepted.
            let code = *data.first().ok_or(SdoAbortCode::LengthTooLow)? as i8;
            if data.len() == 1 && !self.accepts_mode(code) {
                return Err(SdoAbortCode::InvalidValue);
            }
            return self.write_mode(data, code);
        }
        if self.quirks.tpdo_rtr_bit_fixed
            && (0x1800..=0x19FF).contains(&i)
            && sub == 1
            && let (Ok(new), Some(old)) = (<[u8; 4]>::try_from(data), self.od.get_i64(i, 1))
            && pdo::PdoCobId::from_u32(u32::from_le_bytes(new)).rtr_allowed
                != pdo::PdoCobId::from_u32(old as u32).rtr_allowed
        {
            return Err(SdoAbortCode::InvalidValue);
        }
        self.od.write(i, sub, data)?;
        match i {
            index::CONTROLWORD => {
                let word = self.od.get_i64(i, 0).unwrap_or(0) as u16;
                self.apply_controlword(word);
            }
            index::QUICK_STOP_OPTION => {
                let code = self.od.get_i64(i, 0).unwrap_or(2) as i16;
                if let Some(o) = QuickStopOption::from_code(code) {
                    self.power.set_quick_stop_option(o);
                }
            }
            index::CONSUMER_HEARTBEAT | index::PRODUCER_HEARTBEAT => self.heartbeat_dirty = true,
            0x1400..=0x1BFF => self.pdo_dirty = true,
            _ => {}
        }
        Ok(())
    }
}

/// The emulated drive.
pub struct Drive {
    node: NodeId,
    drive: DriveConfig,
    emu: EmulatorConfig,
    default_period_us: u32,
    nmt: NmtSlave,
    sdo: SdoServer,
    core: Core,
    /// Slots into `core.od` (valid whatever it becomes: a moved entry is found by key).
    hot: Hot,
    hb_producer: HeartbeatProducer,
    hb_consumer: HeartbeatConsumer,
    plant: Plant,
    rng: StdRng,
    noise: Option<Normal<f64>>,
    rpdos: Vec<RxPdo>,
    tpdos: Vec<TxPdo>,
    last_sync: Option<Instant>,
    wall_start: Option<Instant>,
    /// See [`Drive::set_virtual_pace`].
    virtual_pace: bool,
    stats: DriveStats,
    /// An SDO answer was given since the last boot (`quirks.first_sdo_answer_ms`).
    answered: bool,
    /// An SDO answer held back until its time.
    held_answer: Option<(Instant, CanFrame)>,
    out: Vec<CanFrame>,
    records: Vec<Record>,
    build: objects::BuildReport,
}

impl Drive {
    /// A drive in NMT initialising; call [`Drive::boot`] to send the boot-up message.
    pub fn new(
        plant: PlantParams,
        drive: DriveConfig,
        emu: EmulatorConfig,
        period_us: u32,
    ) -> Self {
        let node = NodeId::new(drive.node_id)
            .unwrap_or_else(|_| NodeId::new(1).unwrap_or_else(|_| unreachable!()));
        let noise = (emu.velocity_noise_rad_per_s > 0.0)
            .then(|| Normal::new(0.0, emu.velocity_noise_rad_per_s).ok())
            .flatten();
        let (od, build) = objects::build(node, &drive, period_us, &emu);
        let mode = od.get_i64(index::MODES, 0).unwrap_or(0) as i8;
        let hot = Hot::of(&od);
        let mut d = Self {
            hot,
            node,
            drive,
            default_period_us: period_us,
            nmt: NmtSlave::new(node),
            sdo: SdoServer::new(node, Duration::from_millis(emu.sdo_timeout_ms.into())),
            build,
            core: Core {
                mode,
                switch: None,
                quirks: emu.quirks,
                od,
                power: PowerStateMachine::new(),
                pdo_dirty: true,
                heartbeat_dirty: true,
                transitions: Vec::new(),
                held_controlwords: std::collections::VecDeque::new(),
            },
            hb_producer: HeartbeatProducer::new(node, 0),
            hb_consumer: HeartbeatConsumer::new(),
            plant: Plant::with_initial(plant, emu.load_friction, emu.integrator, emu.initial),
            rng: StdRng::seed_from_u64(emu.seed),
            noise,
            rpdos: Vec::new(),
            tpdos: Vec::new(),
            last_sync: None,
            wall_start: None,
            virtual_pace: false,
            stats: DriveStats::default(),
            answered: false,
            held_answer: None,
            out: Vec::with_capacity(16),
            records: Vec::with_capacity(64),
            emu,
        };
        d.core.od.set_nmt_state(NmtState::PreOperational);
        let m = d.core.mode;
        d.core.od.set(index::MODES_DISPLAY, 0, Value::I8(m));
        d
    }

    /// What building the dictionary left unfilled (EDS entries without a value, bad
    /// `[emulator.values]` keys).
    pub fn build_report(&self) -> &objects::BuildReport {
        &self.build
    }

    /// The node id.
    pub fn node(&self) -> NodeId {
        self.node
    }

    /// Initialisation done: boot-up message, pre-operational, CiA 402 switch on disabled.
    pub fn boot(&mut self, now: Instant) {
        self.nmt.boot();
        self.answered = false;
        self.held_answer = None;
        self.out.push(Heartbeat::boot_up(self.node).encode());
        self.core.od.set_nmt_state(NmtState::PreOperational);
        self.records.push(Record::Nmt(NmtState::PreOperational));
        if let Some(t) = self.core.power.initialised() {
            self.core.transitions.push(t);
        }
        self.after_change(now);
    }

    /// A CAN error frame from the drive's controller: counted and logged. A real drive's
    /// bus-off handling is its own (it goes on with its watchdogs, which fault it when
    /// the SYNCs stop); the emulator does the same.
    pub fn on_can_error(&mut self, e: &socketcan::CanError) {
        for c in can_protocol::bus::ErrorClass::of(e) {
            self.stats.can_errors += 1;
            self.records.push(Record::CanError { class: c.name() });
        }
    }

    /// Frames to send, in order; the buffer is reused.
    pub fn take_output(&mut self) -> std::vec::Drain<'_, CanFrame> {
        self.out.drain(..)
    }

    /// Records since the last call; the buffer is reused.
    pub fn records(&mut self) -> std::vec::Drain<'_, Record> {
        self.records.drain(..)
    }

    /// Counters.
    pub fn stats(&self) -> DriveStats {
        self.stats
    }

    /// The CiA 402 state.
    pub fn state(&self) -> State {
        self.core.power.state()
    }

    /// The NMT state.
    pub fn nmt_state(&self) -> NmtState {
        self.nmt.state()
    }

    /// The plant truth now (at the last SYNC in `sync` clock).
    pub fn truth(&self) -> Truth {
        self.plant.truth()
    }

    /// The object dictionary (read-only view, e.g. for tests and logging).
    pub fn dictionary(&self) -> &ObjectDictionary {
        &self.core.od
    }

    /// Energy terms of the plant so far.
    pub fn plant(&self) -> &Plant {
        &self.plant
    }

    /// The SYNC period the drive expects: 0x1006, else the interpolation period 0x60C2
    /// (drives without 0x1006, such as maxon's EPOS4), else the config's.
    fn period(&self) -> Duration {
        let od = &self.core.od;
        let us = od.get_i64_at(self.hot.cycle_period).unwrap_or(0) as u64;
        if us != 0 {
            return Duration::from_micros(us);
        }
        let ip = od
            .get_i64_at(self.hot.interpolation_value)
            .zip(od.get_i64_at(self.hot.interpolation_exponent))
            .and_then(|(v, e)| can_protocol::profile::interpolation_period_us(v as u8, e as i8))
            .filter(|us| *us > 0);
        Duration::from_micros(u64::from(ip.unwrap_or(self.default_period_us)))
    }

    /// Rated torque \[mNm\]: 0x6076 in the unit of the drive's maker (maxon's uNm), else
    /// (a drive that scales torque otherwise, such as Nanotec's to a rated current) the
    /// config's `drive.rated_torque_mnm`.
    fn rated_torque_mnm(&self) -> f64 {
        self.core
            .od
            .get_i64_at(self.hot.rated_torque)
            .map_or(f64::from(self.drive.rated_torque_mnm), |v| {
                v as f64 * self.hot.rated_torque_mnm_per_unit
            })
    }

    /// Max torque [per mille]: 0x6072, else the config's `drive.max_torque_permille`.
    fn max_torque_permille(&self) -> i64 {
        self.core
            .od
            .get_i64_at(self.hot.max_torque)
            .unwrap_or(i64::from(self.drive.max_torque_permille))
    }

    /// 0x606C units per rad/s: as 0x60A9 says where the drive has it in SI units, else the
    /// config's.
    fn velocity_units_per_rad_s(&self) -> f64 {
        self.core
            .od
            .get_i64_at(self.hot.si_velocity)
            .and_then(|raw| {
                can_protocol::profile::SiVelocityUnit::from_u32(raw as u32).units_per_rad_s()
            })
            .unwrap_or_else(|| self.drive.velocity_scale())
    }

    fn sync_cob_id(&self) -> u16 {
        (self
            .core
            .od
            .get_i64_at(self.hot.cob_id_sync)
            .unwrap_or(0x80) as u32
            & 0x7FF) as u16
    }

    /// When [`Drive::poll`] next has something to do.
    pub fn next_deadline(&self) -> Option<Instant> {
        let sync_loss = self.sync_loss_due();
        let tpdo = self.tpdos.iter().filter_map(TxPdo::next_deadline).min();
        [
            self.hb_producer.next_deadline(),
            self.hb_consumer.next_deadline(),
            self.sdo.next_deadline(),
            sync_loss,
            tpdo,
            self.core.switch.and_then(|s| s.due),
            self.core
                .held_controlwords
                .front()
                .and_then(|(_, due)| *due),
            self.held_answer.map(|(due, _)| due),
        ]
        .into_iter()
        .flatten()
        .min()
    }

    /// While the drive watches its SYNC (operational, operation enabled): the instant
    /// past which the SYNC counts as lost, `sync_loss_periods` periods after the last.
    fn sync_loss_due(&self) -> Option<Instant> {
        let last = self.last_sync?;
        (self.nmt.state() == NmtState::Operational
            && self.core.power.state() == State::OperationEnabled)
            .then(|| last + self.period() * self.emu.sync_loss_periods)
    }

    /// Handles one received frame.
    pub fn on_frame(&mut self, frame: &CanFrame, now: Instant) {
        let Some(id) = frame.standard_id() else {
            return;
        };
        self.finish_mode_switch(now);
        self.take_held_controlwords(now);
        if let Some(action) = self.nmt.on_frame(frame) {
            self.on_nmt(action, now);
            return;
        }
        if id == self.sdo.request_cob_id() {
            if self.nmt.state() == NmtState::Stopped {
                // CiA 301: a stopped node does NMT and its heartbeat only; no SDO.
                return;
            }
            if let Some(resp) = self.sdo.on_frame(frame, &mut self.core, now) {
                let late = self.emu.quirks.first_sdo_answer_ms;
                if !self.answered && late > 0 {
                    let due = now + Duration::from_millis(late.into());
                    self.held_answer = Some((due, resp));
                } else {
                    self.out.push(resp);
                }
                self.answered = true;
            }
            self.after_change(now);
            return;
        }
        // The master's heartbeat (0x1016): the consumer re-arms on every one.
        if self.hb_consumer.on_frame(frame, now).is_some() {
            return;
        }
        if self.nmt.state() != NmtState::Operational {
            return;
        }
        if id == self.sync_cob_id() {
            match SyncMessage::decode(frame, id) {
                Ok(_) => self.on_sync(now),
                Err(_) => self.fault(emcy::code::SYNC_LENGTH, now),
            }
            return;
        }
        if let Some(k) = self.rpdos.iter().position(|r| r.cob_id == id) {
            self.on_rpdo(k, frame, now);
        }
    }

    /// Starts the heartbeat's grid again at `now`, the next one a period after it: for the
    /// hand-over to lockstep, whose virtual time begins there. Otherwise the heartbeats
    /// would keep the phase the wall clock gave them, and fall at a different point of the
    /// cycle in each run.
    pub fn restart_heartbeat(&mut self, now: Instant) {
        self.hb_producer.restart(now);
    }

    /// Its master paces the SYNCs by virtual time (the daemon's `asap`): see
    /// [`Drive::held_still`]. Off by default: a master in real time, whose stall a drive
    /// sees and reacts to.
    pub fn set_virtual_pace(&mut self, on: bool) {
        self.virtual_pace = on;
    }

    /// The drive's thread was held still by its host until `now` (a loaded machine, a
    /// debugger, SIGSTOP of the process), which a drive's own processor never is. Where the
    /// master paces by virtual time ([`Drive::set_virtual_pace`]) and the plant is on the
    /// `sync` clock, nothing of the run moved meanwhile: the watches (the master's
    /// heartbeat, SYNC loss) start again at `now`, so a stall of the whole process (daemon
    /// and embedded drive together) is no connection loss. Otherwise a stall is the
    /// master's, or the plant moved on (`wall`), and the watches judge it as a drive
    /// would. Returns whether the watches started again.
    pub fn held_still(&mut self, now: Instant) -> bool {
        if !self.virtual_pace || self.emu.clock != Clock::Sync {
            return false;
        }
        self.hb_consumer.resumed(now);
        if let Some(last) = self.last_sync.as_mut() {
            *last = (*last).max(now);
        }
        self.stats.held_still += 1;
        true
    }

    /// The controlwords whose time has come take effect, in order
    /// (`quirks.state_change_ms`). Inlined to its test of an empty queue: it is on every
    /// frame's and every poll's path, and almost every drive holds none.
    #[inline(always)]
    fn take_held_controlwords(&mut self, now: Instant) {
        if !self.core.held_controlwords.is_empty() {
            self.take_due_controlwords(now);
        }
    }

    fn take_due_controlwords(&mut self, now: Instant) {
        let mut taken = false;
        while let Some(&(word, Some(due))) = self.core.held_controlwords.front()
            && now >= due
        {
            self.core.held_controlwords.pop_front();
            self.core.take_controlword(word);
            taken = true;
        }
        if taken {
            self.after_change(now);
        }
    }

    /// A change of mode under way takes effect once its time has come.
    fn finish_mode_switch(&mut self, now: Instant) {
        if let Some(ModeSwitch {
            code,
            due: Some(due),
        }) = self.core.switch
            && now >= due
        {
            self.core.set_mode(code);
        }
    }

    /// Timers: heartbeat production, consumer timeout, SYNC loss, SDO timeout, a change of
    /// mode under way, an SDO answer held back.
    pub fn poll(&mut self, now: Instant) {
        self.finish_mode_switch(now);
        self.take_held_controlwords(now);
        if let Some((due, answer)) = self.held_answer
            && now >= due
        {
            self.held_answer = None;
            self.out.push(answer);
        }
        if let Some(f) = self.sdo.poll(now) {
            self.out.push(f);
        }
        if let Some(f) = self.hb_producer.poll(now, self.nmt.state()) {
            self.out.push(f);
        }
        if let Some(HeartbeatEvent::Timeout(_)) = self.hb_consumer.poll(now) {
            self.connection_lost(emcy::code::HEARTBEAT, now);
        }
        if let Some(due) = self.sync_loss_due()
            && now > due
        {
            self.connection_lost(emcy::code::SYNC_CONTROLLER, now);
        }
        if self.emu.clock == Clock::Wall
            && let Some(start) = self.wall_start
        {
            self.plant
                .advance_to(now.duration_since(start).as_secs_f64());
            self.collect_plant_events();
        }
        self.send_event_tpdos(now);
    }

    fn on_nmt(&mut self, action: NmtAction, now: Instant) {
        match action {
            NmtAction::StateChanged { from, to } => {
                self.core.od.set_nmt_state(to);
                self.records.push(Record::Nmt(to));
                if to == NmtState::Operational {
                    self.load_pdos();
                } else if from == NmtState::Operational && self.core.power.state().torque_enabled()
                {
                    // Leaving operational while producing torque: treat as connection loss.
                    self.connection_lost(emcy::code::COMMUNICATION, now);
                }
            }
            NmtAction::ResetNode | NmtAction::ResetCommunication => {
                self.reset(action == NmtAction::ResetCommunication, now);
            }
        }
    }

    /// NMT reset (node, or communication when `keep_application`), or a power cycle (a
    /// node reset): the default dictionary, then the boot-up message.
    fn reset(&mut self, keep_application: bool, now: Instant) {
        let (fresh, _) = objects::build(self.node, &self.drive, self.default_period_us, &self.emu);
        let old = std::mem::replace(&mut self.core.od, fresh);
        self.hot = Hot::of(&self.core.od);
        if keep_application {
            for ((i, s), e) in old.iter().filter(|((i, _), _)| *i >= 0x2000) {
                self.core.od.set(i, s, e.value.clone());
            }
        } else {
            self.core.power = PowerStateMachine::new();
            self.plant.set_torque(0.0);
            self.core.mode = self.core.od.get_i64(index::MODES, 0).unwrap_or(0) as i8;
            self.core.switch = None;
            self.core.held_controlwords.clear();
        }
        let m = self.core.mode;
        self.core.od.set(index::MODES_DISPLAY, 0, Value::I8(m));
        self.sdo.reset();
        self.hb_consumer.clear();
        self.last_sync = None;
        self.rpdos.clear();
        self.tpdos.clear();
        self.core.pdo_dirty = true;
        self.core.heartbeat_dirty = true;
        self.boot(now);
    }

    /// Applies the consequences of SDO writes and state changes.
    fn after_change(&mut self, now: Instant) {
        if let Some(s) = self.core.switch.as_mut()
            && s.due.is_none()
        {
            let ms = u64::from(self.core.quirks.mode_switch_ms);
            s.due = Some(now + Duration::from_millis(ms));
        }
        if !self.core.held_controlwords.is_empty() {
            let held_for = Duration::from_millis(self.core.quirks.state_change_ms.into());
            for (_, due) in self.core.held_controlwords.iter_mut().rev() {
                if due.is_some() {
                    break;
                }
                *due = Some(now + held_for);
            }
        }
        if self.core.heartbeat_dirty {
            self.core.heartbeat_dirty = false;
            let ms = self
                .core
                .od
                .get_i64(index::PRODUCER_HEARTBEAT, 0)
                .unwrap_or(0) as u16;
            self.hb_producer.set_period_ms(ms, Some(now));
            // Every entry in use (CiA 301: one per producer watched).
            self.hb_consumer.clear();
            let od = &self.core.od;
            let entries = od.get_i64(index::CONSUMER_HEARTBEAT, 0).unwrap_or(1);
            for sub in 1..=entries.clamp(1, 127) as u8 {
                if let Some(e) = od
                    .get_i64(index::CONSUMER_HEARTBEAT, sub)
                    .and_then(|v| ConsumerEntry::from_u32(v as u32))
                {
                    self.hb_consumer.watch(e);
                }
            }
        }
        if self.core.pdo_dirty && self.nmt.state() == NmtState::Operational {
            self.load_pdos();
        }
        let transitions = std::mem::take(&mut self.core.transitions);
        for t in &transitions {
            self.records.push(Record::Transition {
                number: t.number,
                from: t.from,
                to: t.to,
            });
            if t.number == 15 {
                self.clear_fault();
            }
        }
        self.core.transitions = transitions;
        self.core.transitions.clear();
        self.apply_torque_state();
        self.update_statusword();
        self.send_event_tpdos(now);
    }

    /// The PDOs the dictionary defines, as many as the drive has (its EDS's count).
    fn load_pdos(&mut self) {
        self.core.pdo_dirty = false;
        self.rpdos.clear();
        self.tpdos.clear();
        let od = &self.core.od;
        let numbers = |base: u16| -> Vec<u16> {
            od.indices()
                .into_iter()
                .filter(|i| (base..base + 0x200).contains(i))
                .map(|i| i - base + 1)
                .collect()
        };
        for n in numbers(0x1400) {
            if let (Some(c), Some(m)) = (
                pdo::read_comm(od, PdoKind::Receive, n),
                pdo::read_mapping(od, PdoKind::Receive, n),
            ) && c.cob_id.valid
                && !c.cob_id.extended
            {
                self.rpdos.push(RxPdo {
                    cob_id: c.cob_id.can_id as u16,
                    slots: slots_of(od, &m),
                    mapping: m,
                    synchronous: transmission::is_synchronous(c.transmission_type),
                    pending: None,
                });
            }
        }
        for n in numbers(0x1800) {
            let ci = PdoKind::Transmit.comm_index(n);
            if let (Some(c), Some(m)) = (
                pdo::read_comm(od, PdoKind::Transmit, n),
                pdo::read_mapping(od, PdoKind::Transmit, n),
            ) && c.cob_id.valid
                && !c.cob_id.extended
                && !matches!(c.transmission_type, 241..=253)
            {
                self.tpdos.push(TxPdo {
                    cob_id: c.cob_id.can_id as u16,
                    slots: slots_of(od, &m),
                    mapping: m,
                    tt: c.transmission_type,
                    counter: 0,
                    inhibit: Duration::from_micros(u64::from(c.inhibit_time_100us) * 100),
                    event_timer: od
                        .get_i64(ci, 5)
                        .filter(|ms| *ms > 0)
                        .map(|ms| Duration::from_millis(ms as u64)),
                    last_sent: None,
                    last_data: None,
                    pending: false,
                });
            }
        }
    }

    fn on_rpdo(&mut self, k: usize, frame: &CanFrame, now: Instant) {
        let (cob_id, expected, synchronous) = {
            let r = &self.rpdos[k];
            (r.cob_id, r.mapping.byte_len(), r.synchronous)
        };
        if frame.is_remote() || frame.dlc() != expected {
            self.stats.rpdo_bad_length += 1;
            self.records.push(Record::RpdoLength {
                cob_id,
                got: frame.dlc(),
                expected,
            });
            // CiA 301: a PDO with too few bytes is not processed; EMCY 0x8210 and the
            // drive's fault reaction.
            self.fault(emcy::code::PDO_LENGTH, now);
            return;
        }
        // CiA 301: a synchronous PDO after the window is discarded until the next SYNC.
        if synchronous && let Some((after_us, window_us)) = self.outside_sync_window(now) {
            self.stats.rpdo_outside_window += 1;
            self.records.push(Record::RpdoOutsideWindow {
                cob_id,
                after_us,
                window_us,
            });
            return;
        }
        let mut bytes = [0u8; 8];
        bytes[..frame.data().len()].copy_from_slice(frame.data());
        if synchronous {
            let r = &mut self.rpdos[k];
            if r.pending.is_some() {
                self.stats.rpdo_overwrites += 1;
                self.records.push(Record::RpdoOverwrite { cob_id });
            }
            r.pending = Some((bytes, frame.dlc()));
        } else {
            self.apply_rpdo(k, &bytes, frame.dlc());
            self.after_change(now);
        }
    }

    /// How long after the last SYNC `now` is, and the window, if the synchronous window
    /// (0x1007, where the drive has one and it is not 0) has closed.
    fn outside_sync_window(&self, now: Instant) -> Option<(u64, u32)> {
        let window = u32::try_from(self.core.od.get_i64_at(self.hot.sync_window)?).ok()?;
        if window == 0 {
            return None;
        }
        let after = now.saturating_duration_since(self.last_sync?);
        (after > Duration::from_micros(window.into())).then_some((after.as_micros() as u64, window))
    }

    fn apply_rpdo(&mut self, k: usize, bytes: &[u8; 8], len: u8) {
        self.stats.rpdos += 1;
        let (mapping, slots) = (self.rpdos[k].mapping, self.rpdos[k].slots);
        let mut raw = [0u64; pdo::MAX_ENTRIES];
        let n = mapping.entries().len();
        if mapping
            .unpack_into(&bytes[..usize::from(len)], &mut raw[..n])
            .is_err()
        {
            return;
        }
        for ((e, &v), &slot) in mapping.entries().iter().zip(&raw[..n]).zip(&slots) {
            let Some(ty) = self.core.od.entry_at(slot).map(|x| x.data_type()) else {
                continue;
            };
            let signed = if ty.is_signed() {
                sign_extend(v, e.bits)
            } else {
                v as i64
            };
            if let Some(value) = Value::from_i64(ty, signed) {
                self.core.od.set_at(slot, value);
            }
            if e.index == index::CONTROLWORD {
                self.core.apply_controlword(v as u16);
            }
        }
    }

    fn on_sync(&mut self, now: Instant) {
        self.stats.syncs += 1;
        self.last_sync = Some(now);
        let at = self.emu.faults.power_cycle_at_sync;
        if at != 0 && self.stats.syncs == at {
            self.records.push(Record::PowerCycled { sync: at });
            self.plant
                .advance_to(self.plant.time() + self.period().as_secs_f64());
            self.reset(false, now);
            return;
        }
        // 1. The plant to the SYNC instant, under the torque held since the last SYNC.
        let t = match self.emu.clock {
            Clock::Sync => self.plant.time() + self.period().as_secs_f64(),
            Clock::Wall => now
                .duration_since(*self.wall_start.get_or_insert(now))
                .as_secs_f64(),
        };
        self.plant.advance_to(t);
        self.collect_plant_events();
        // 2. Latch the RPDOs received since the previous SYNC.
        for k in 0..self.rpdos.len() {
            if let Some((bytes, len)) = self.rpdos[k].pending.take() {
                self.apply_rpdo(k, &bytes, len);
            }
        }
        // 3. Quick stop in progress: done when the motor is at rest.
        if self.core.power.state() == State::QuickStopActive
            && self.plant.truth().qdot_m.abs() < 1e-3
            && let Some(tr) = self.core.power.motion_stopped()
        {
            self.core.transitions.push(tr);
        }
        self.after_change(now);
        // 4. Sample and transmit.
        let truth = self.plant.truth();
        let position = (truth.q_m / self.drive.rad_per_count()).round();
        let position_counts = position.rem_euclid(4_294_967_296.0) as u32 as i32;
        let mut v = truth.qdot_m;
        if let Some(n) = self.noise {
            v += n.sample(&mut self.rng);
        }
        let velocity_units = (v * self.velocity_units_per_rad_s())
            .round()
            .clamp(f64::from(i32::MIN), f64::from(i32::MAX)) as i32;
        let torque_permille = self.torque_permille_applied();
        let od = &mut self.core.od;
        let hot = self.hot;
        od.set_at(hot.position_actual, Value::I32(position_counts));
        od.set_at(hot.velocity_actual, Value::I32(velocity_units));
        od.set_at(hot.torque_actual, Value::I16(torque_permille));
        let statusword = self.update_statusword();
        self.send_sync_tpdos();
        self.send_event_tpdos(now);
        self.records.push(Record::Sync(SyncSample {
            sync: self.stats.syncs,
            truth,
            state: self.core.power.state(),
            state_code: self.core.power.state().code(),
            statusword,
            position_counts,
            velocity_units,
            torque_permille,
        }));
    }

    /// The current data of TPDO `k`.
    fn tpdo_data(&self, k: usize) -> Option<([u8; 8], u8)> {
        let t = &self.tpdos[k];
        let n = t.mapping.entries().len();
        let mut raw = [0u64; pdo::MAX_ENTRIES];
        for (v, &slot) in raw.iter_mut().zip(&t.slots[..n]) {
            *v = self.core.od.get_i64_at(slot).unwrap_or(0) as u64;
        }
        t.mapping.pack(&raw[..n]).ok()
    }

    /// Synchronous TPDOs at a SYNC: cyclic ones every n-th SYNC (types 1-240), acyclic
    /// ones (type 0) when their data changed since they were last sent.
    fn send_sync_tpdos(&mut self) {
        for k in 0..self.tpdos.len() {
            let t = &mut self.tpdos[k];
            let due = match t.tt {
                0 => true,
                1..=240 => {
                    t.counter += 1;
                    if t.counter < t.tt {
                        false
                    } else {
                        t.counter = 0;
                        true
                    }
                }
                _ => false,
            };
            if !due {
                continue;
            }
            let Some(data) = self.tpdo_data(k) else {
                continue;
            };
            if self.tpdos[k].tt == 0 && self.tpdos[k].last_data == Some(data) {
                continue;
            }
            self.tpdos[k].last_data = Some(data);
            self.transmit_tpdo(k, data);
        }
    }

    /// Event-driven TPDOs (types 254, 255): sent when their data changed or their event
    /// timer ran out, never sooner than the inhibit time after the last one.
    fn send_event_tpdos(&mut self, now: Instant) {
        for k in 0..self.tpdos.len() {
            if !self.tpdos[k].event_driven() {
                continue;
            }
            let Some(data) = self.tpdo_data(k) else {
                continue;
            };
            let t = &mut self.tpdos[k];
            let changed = t.last_data != Some(data);
            let timer = t
                .event_timer
                .is_some_and(|et| t.last_sent.is_none_or(|l| now.duration_since(l) >= et));
            if !(changed || timer || t.pending) {
                continue;
            }
            if t.last_sent
                .is_some_and(|l| now.duration_since(l) < t.inhibit)
            {
                t.pending = true;
                continue;
            }
            t.pending = false;
            t.last_sent = Some(now);
            t.last_data = Some(data);
            self.transmit_tpdo(k, data);
        }
    }

    /// Sends TPDO `k` with `data`, through the fault injection.
    fn transmit_tpdo(&mut self, k: usize, (bytes, len): ([u8; 8], u8)) {
        let f = self.emu.faults;
        let sync = self.stats.syncs;
        let in_burst = f.drop_burst_len > 0
            && sync >= f.drop_burst_start
            && sync < f.drop_burst_start + f.drop_burst_len;
        let cob_id = self.tpdos[k].cob_id;
        if in_burst
            || (f.drop_tpdo_fraction > 0.0 && self.rng.random::<f64>() < f.drop_tpdo_fraction)
        {
            self.stats.tpdo_dropped += 1;
            self.records.push(Record::Injected {
                cob_id,
                corrupted: false,
            });
            return;
        }
        let len = if f.corrupt_tpdo_fraction > 0.0
            && self.rng.random::<f64>() < f.corrupt_tpdo_fraction
            && len > 0
        {
            self.stats.tpdo_corrupted += 1;
            self.records.push(Record::Injected {
                cob_id,
                corrupted: true,
            });
            len - 1
        } else {
            len
        };
        self.out.push(
            CanFrame::new(CanId::Standard(cob_id), &bytes[..usize::from(len)])
                .unwrap_or_else(|_| CanFrame::standard(cob_id, &[])),
        );
    }

    fn torque_permille_applied(&self) -> i16 {
        let rated = self.rated_torque_mnm().max(1.0);
        (self.plant.torque() * 1e6 / rated)
            .round()
            .clamp(-32768.0, 32767.0) as i16
    }

    /// Sets the plant torque from the drive state, mode and target torque (0x6071 clamped
    /// to 0x6072); zero whenever the state does not allow torque.
    fn apply_torque_state(&mut self) {
        let torque = if self.core.power.state() == State::OperationEnabled
            && self.core.mode() == Some(Mode::CyclicSyncTorque)
        {
            let max = self.max_torque_permille();
            let target = self
                .core
                .od
                .get_i64_at(self.hot.target_torque)
                .unwrap_or(0)
                .clamp(-max, max);
            let rated_nm = self.rated_torque_mnm() / 1000.0;
            target as f64 / 1000.0 * rated_nm
        } else {
            0.0
        };
        if torque != self.plant.torque() {
            self.plant.set_torque(torque);
            self.collect_plant_events();
        }
    }

    fn update_statusword(&mut self) -> u16 {
        let word = self.core.power.state().statusword_bits() | cia402::sw::REMOTE;
        self.core.od.set_at(self.hot.statusword, Value::U16(word));
        word
    }

    fn collect_plant_events(&mut self) {
        for e in self.plant.events() {
            self.records.push(Record::Plant(*e));
        }
        self.plant.take_events();
    }

    /// Heartbeat or SYNC lost, or NMT left operational: the 0x6007 reaction.
    fn connection_lost(&mut self, code: u16, now: Instant) {
        match self
            .core
            .od
            .get_i64(index::ABORT_CONNECTION, 0)
            .unwrap_or(1)
        {
            0 => {}
            2 => {
                self.core
                    .apply_controlword(cia402::Command::DisableVoltage.controlword());
                self.emcy(
                    code,
                    emcy::register::GENERIC | emcy::register::COMMUNICATION,
                );
                self.after_change(now);
            }
            3 => {
                self.core
                    .apply_controlword(cia402::Command::QuickStop.controlword());
                self.emcy(
                    code,
                    emcy::register::GENERIC | emcy::register::COMMUNICATION,
                );
                self.after_change(now);
            }
            _ => self.fault(code, now),
        }
        // Report a lost master once; the next heartbeat re-arms the consumer.
        self.last_sync = None;
    }

    fn emcy(&mut self, code: u16, register: u8) {
        self.core
            .od
            .set(index::ERROR_REGISTER, 0, Value::U8(register));
        self.out.push(
            Emcy {
                node: self.node,
                error_code: code,
                error_register: register,
                manufacturer: [0; 5],
            }
            .encode(),
        );
    }

    /// The fault reaction: EMCY, 0x603F, fault reaction active (torque off), then fault.
    pub fn fault(&mut self, code: u16, now: Instant) {
        if matches!(
            self.core.power.state(),
            State::Fault | State::FaultReactionActive
        ) {
            return;
        }
        if self.emu.clock == Clock::Wall
            && let Some(start) = self.wall_start
        {
            self.plant
                .advance_to(now.duration_since(start).as_secs_f64());
            self.collect_plant_events();
        }
        let register = emcy::register::GENERIC
            | if emcy::ErrorFamily::of(code) == emcy::ErrorFamily::Monitoring {
                emcy::register::COMMUNICATION
            } else {
                0
            };
        self.core.od.set(index::ERROR_CODE, 0, Value::U16(code));
        self.emcy(code, register);
        self.records.push(Record::Fault { code });
        if let Some(t) = self.core.power.fault() {
            self.core.transitions.push(t);
        }
        // The power stage is off at once, so the reaction is complete: fault.
        self.plant.set_torque(0.0);
        let torque = self.torque_permille_applied();
        self.core
            .od
            .set(index::TORQUE_ACTUAL, 0, Value::I16(torque));
        self.collect_plant_events();
        if let Some(t) = self.core.power.motion_stopped() {
            self.core.transitions.push(t);
        }
        self.after_change(now);
    }

    fn clear_fault(&mut self) {
        self.core.od.set(index::ERROR_CODE, 0, Value::U16(0));
        self.emcy(emcy::code::NO_ERROR, 0);
        self.records.push(Record::FaultReset);
    }
}

#[cfg(test)]
mod tests;
