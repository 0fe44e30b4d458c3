//! The tokio side of a run: the bring-up, the cycle thread started, the supervision of
//! the drive (heartbeat, EMCY, reboots, other masters, the logs' health) until the cycle's
//! safe stop, and the SDO exchanges of the end.

use tokio::signal::unix::{SignalKind, signal as unix_signal};

use super::*;

/// A supervisor poll (every 5 ms) later than this after the one before is the host holding
/// the process still, not a late scheduler: the drive's heartbeat watch starts again.
pub(super) const SUPERVISOR_HELD_STILL: Duration = Duration::from_millis(100);

/// Why the supervisor returned without a run.
pub(super) enum Supervise {
    BringUp(BringUpError),
    Interrupted(StopCause),
    Os(&'static str, std::io::Error),
}

impl Supervise {
    /// The run's error, naming its log where one was begun.
    pub(super) fn into_run_error(self, mcap: PathBuf) -> RunError {
        match self {
            Supervise::BringUp(BringUpError::Interrupted(interrupted)) => {
                RunError::InterruptedBringUp { interrupted, mcap }
            }
            Supervise::BringUp(source) => RunError::BringUp { source, mcap },
            Supervise::Interrupted(cause) => RunError::Interrupted(cause),
            Supervise::Os(what, source) => RunError::Os { what, source },
        }
    }
}

/// How long a bring-up on a shared bus listens, at least, for another master (its SYNC,
/// RPDOs or SDO requests to the drive, a heartbeat of the daemon's node-ID:
/// `master::Heard`) before it sends anything to the drive (five periods, if longer): many
/// of another daemon's periods, at least two of the frames of a PLC or vendor tool that
/// commands or polls the drive every 100 ms, and the four SYNCs a follower must hear
/// (`master::SYNCS_TO_FOLLOW`). A slower SYNC is caught once the run produces its own
/// (three foreign SYNCs stop it).
pub const LISTEN: Duration = Duration::from_millis(250);

/// What the config asks of the bring-up.
pub fn plan_input(cfg: &Config, node: NodeId, master: NodeId) -> PlanInput<'_> {
    PlanInput {
        node,
        master,
        drive: &cfg.drive,
        drive_keys: &cfg.drive_keys,
        period_us: cfg.cycle.period_us,
        sync_producer: cfg.cycle.sync_producer,
        drive_heartbeat_ms: cfg.limits.drive_heartbeat_ms,
        master_heartbeat_ms: cfg.limits.master_heartbeat_ms,
    }
}

/// Who the run is between, its clocks, and what kind of bus it is on.
pub(super) struct Ends {
    pub(super) node: NodeId,
    pub(super) master_node: NodeId,
    /// The cycle thread's clock (its bus's).
    pub(super) clock: LogClock,
    /// The tokio side's: the wall clock, moved on by a lockstep run's lead.
    pub(super) wall_clock: LeadClock,
    /// The report goes out as JSON: no status line.
    pub(super) json: bool,
    /// Another master can share the bus, and the drive outlives the run.
    pub(super) shared_bus: bool,
    /// The drive is the embedded emulated one.
    pub(super) embedded: bool,
}

/// The tokio side's runtime: one thread, for the supervisor. It stamps by the wall clock
/// (`Ends::wall_clock`); the cycle thread by its bus's (`Ends::clock`), and sets the lead
/// that moves the other on.
pub(super) fn runtime() -> Result<tokio::runtime::Runtime, Supervise> {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| Supervise::Os("tokio runtime", e))
}

/// The supervisor on the tokio side: signals, the bring-up, the cycle thread, the watch of
/// the drive until the cycle's safe stop, and the end's SDO exchanges.
pub(super) async fn supervise(
    cfg: &Config,
    gains: Gains,
    tokio_side: Box<dyn Bus>,
    cycle_side: CycleSide<'_>,
    mcap: &McapLog<DaemonRecord>,
    logs: &[hil_log::LogHealth],
    ends: Ends,
) -> Result<(CycleSummary, DriveInfo), Supervise> {
    // Signals first: a Ctrl-C at any point, even during bring-up, ends in the safe stop.
    let os = |what| move |e| Supervise::Os(what, e);
    let sigint = unix_signal(SignalKind::interrupt()).map_err(os("SIGINT handler"))?;
    let sigterm = unix_signal(SignalKind::terminate()).map_err(os("SIGTERM handler"))?;
    // One that came before these listened: no bring-up.
    if let Some(cause) = signalled() {
        return Err(Supervise::Interrupted(cause));
    }
    let mut bus = AsyncBus::new(tokio_side).map_err(|e| other("async bus", e))?;
    let raw = Arc::clone(bus.bus());
    let on_air = Arc::new(tokio::sync::Notify::new());
    let heartbeat = own_heartbeat(&raw, cfg, ends.master_node, Arc::clone(&on_air));
    let bring = bring_up_for(cfg, &ends, on_air);
    let shared = Arc::new(Shared::with_lead(ends.wall_clock.lead().clone()));
    let signals = stop_on_signals(Arc::clone(&shared), sigint, sigterm);
    tracing::info!("bring-up of node {} on {}", ends.node, raw.name());
    let stop = || shared.requested();
    let mut info = match master::bring_up_until(&mut bus, &bring, &stop).await {
        Ok(i) => i,
        Err(e) => {
            heartbeat.abort();
            signals.abort();
            log_heard_bring_up(cfg, cycle_side, mcap, ends.clock);
            return Err(Supervise::BringUp(e));
        }
    };
    let setup = cycle_setup(cfg, &ends, &info);
    let cycle_side = hand_over(cycle_side, cfg, ends.master_node)?;
    let torque_limit_nm = cfg
        .limits
        .torque_limit_nm
        .unwrap_or(setup.drive_max_nm)
        .min(setup.drive_max_nm);
    let controller = Controller::new(gains, torque_limit_nm);
    let (done_tx, done_rx) = tokio::sync::oneshot::channel();
    let sender = sender_for(cfg.cycle.pace, mcap.sender()).frames(cfg.logging.frames);
    let final_sender = sender.clone();
    let log = cfg.logging.cycle_records.then_some(sender);
    let cycle = CycleThread {
        bus: cycle_side,
        setup: setup.cycle,
        controller,
        shared: Arc::clone(&shared),
        log,
        clock: ends.clock,
    };
    let cycle_thread = cycle.spawn(done_tx).map_err(os("cycle thread"))?;
    let mut watch = Watch::new(cfg, &ends, &info, &shared, mcap, logs);
    watch.until_done(&mut bus, done_rx).await;
    signals.abort();
    let (mut summary, cycle_side) = cycle_thread
        .join()
        .map_err(|_| other("cycle thread", "panicked"))?;
    let end = EndSide {
        cfg,
        ends: &ends,
        raw: &raw,
        cycle_side,
        sender: final_sender,
    };
    end_exchanges(end, &bring, &mut info, &mut summary).await;
    heartbeat.abort();
    Ok((summary, info))
}

/// What the cycle thread runs with.
struct CycleThread {
    bus: Box<dyn Bus>,
    setup: CycleSetup,
    controller: Controller,
    shared: Arc<Shared>,
    log: Option<hil_log::LogSender<DaemonRecord>>,
    clock: LogClock,
}

impl CycleThread {
    /// The cycle on its own thread, which says when its safe stop is done (`done`) and
    /// hands back its summary and its bus (a lockstep drive is reachable only through it).
    fn spawn(
        self,
        done: tokio::sync::oneshot::Sender<()>,
    ) -> std::io::Result<std::thread::JoinHandle<(CycleSummary, Box<dyn Bus>)>> {
        std::thread::Builder::new()
            .name("hil-cycle".into())
            .spawn(move || {
                let c = self;
                let s = cycle::run(
                    c.bus.as_ref(),
                    &c.setup,
                    c.controller,
                    &c.shared,
                    c.log.as_ref(),
                    c.clock,
                );
                let _ = done.send(());
                (s, c.bus)
            })
    }
}

/// SIGINT and SIGTERM from here on ask the run to stop: the bring-up asks before each
/// step, the cycle at each period.
fn stop_on_signals(
    shared: Arc<Shared>,
    mut sigint: tokio::signal::unix::Signal,
    mut sigterm: tokio::signal::unix::Signal,
) -> tokio::task::JoinHandle<()> {
    tokio::spawn(async move {
        loop {
            tokio::select! {
                _ = sigint.recv() => shared.request_stop(StopCause::Sigint),
                _ = sigterm.recv() => shared.request_stop(StopCause::Sigterm),
            }
        }
    })
}

/// An OS-level failure of `what`, from an error that is not an `io::Error`.
fn other(what: &'static str, e: impl ToString) -> Supervise {
    Supervise::Os(what, std::io::Error::other(e.to_string()))
}

/// The daemon's own heartbeat, from when the bring-up has heard no other master
/// (`on_air`) and before it configures the drive, so the drive's consumer is armed.
fn own_heartbeat(
    raw: &Arc<dyn Bus>,
    cfg: &Config,
    master_node: NodeId,
    on_air: Arc<tokio::sync::Notify>,
) -> tokio::task::JoinHandle<()> {
    let bus = Arc::clone(raw);
    let period = Duration::from_millis(cfg.limits.master_heartbeat_ms.into());
    tokio::spawn(async move {
        on_air.notified().await;
        let mut tick = tokio::time::interval(period);
        loop {
            tick.tick().await;
            let beat = Heartbeat {
                node: master_node,
                state: NmtState::Operational,
            };
            let _ = bus.write_frame(&beat.encode());
        }
    })
}

/// What the config asks of the bring-up, and how long it listens on a shared bus.
fn bring_up_for<'a>(cfg: &'a Config, ends: &Ends, on_air: Arc<tokio::sync::Notify>) -> BringUp<'a> {
    let l = &cfg.limits;
    let ms = |v: u32| Duration::from_millis(v.into());
    BringUp {
        input: plan_input(cfg, ends.node, ends.master_node),
        timeout: ms(l.bringup_timeout_ms),
        mode_timeout: ms(l.mode_switch_timeout_ms),
        sdo_timeout: ms(l.sdo_timeout_ms),
        sdo_retries: l.sdo_retries,
        stop_timeout: ms(l.stop_timeout_ms),
        listen: ends
            .shared_bus
            .then(|| LISTEN.max(Duration::from_micros(cfg.cycle.period_us.into()) * 5)),
        realtime: cfg.cycle.pace == Pace::Realtime,
        on_air: Some(on_air),
    }
}

/// What the cycle's endpoint heard of a bring-up that failed goes into the log, as the
/// first cycle would have logged it: for a drive that refused it, the SDO exchange up to
/// the refusal.
fn log_heard_bring_up(
    cfg: &Config,
    cycle_side: CycleSide<'_>,
    mcap: &McapLog<DaemonRecord>,
    clock: LogClock,
) {
    if !cfg.logging.cycle_records {
        return;
    }
    let heard = match cycle_side {
        CycleSide::Bus(b) => b,
        CycleSide::Lockstep { heard, .. } => heard,
    };
    let sender = sender_for(cfg.cycle.pace, mcap.sender()).frames(cfg.logging.frames);
    let heard = log::LoggedBus::new(heard, sender, clock);
    can_protocol::bus::queued(&heard)
        .take(cycle::HEARD_AT_MOST)
        .for_each(drop);
}

/// The cycle's set-up for the drive the bring-up enabled, and the drive's torque limit.
struct Setup {
    cycle: CycleSetup,
    /// The drive's own limit: rated torque times max torque \[Nm\].
    drive_max_nm: f64,
}

/// The cycle's set-up from the config and what the bring-up found (said in the log).
fn cycle_setup(cfg: &Config, ends: &Ends, info: &DriveInfo) -> Setup {
    let node = ends.node;
    let sc = &info.plan.scaling;
    tracing::info!(
        "drive enabled in CST: torque {}, velocity {}{}, {} writes, {} fallbacks",
        sc.torque_words(),
        sc.velocity_unit,
        if sc.velocity_from_position {
            " (controller: position differences)"
        } else {
            ""
        },
        info.plan.writes.len(),
        info.plan.fallbacks.len()
    );
    let l = &cfg.limits;
    let rated_nm = sc.rated_torque_nm;
    let drive_max_nm = sc.max_torque_nm();
    let feedback_timeout_us = cfg
        .cycle
        .feedback_timeout_us
        .unwrap_or(match cfg.cycle.pace {
            Pace::Realtime => cfg.cycle.period_us * 4 / 5,
            // Short enough that a few missed cycles stay inside a drive's SYNC-loss window. A
            // real drive's window is a few periods: asap is for emulated drives, whose configs
            // widen it (configs/paper-*.toml: 500).
            Pace::Asap | Pace::Lockstep => cfg.cycle.period_us * 100,
        });
    let cycle = CycleSetup {
        node,
        period: Duration::from_micros(cfg.cycle.period_us.into()),
        pace: cfg.cycle.pace,
        feedback_timeout: Duration::from_micros(u64::from(feedback_timeout_us)),
        sync_producer: cfg.cycle.sync_producer,
        duration_s: cfg.run.duration_s,
        max_missed: l.max_missed(ends.embedded.then_some(cfg.emulator.sync_loss_periods)),
        max_tx_queue_full: l.max_tx_queue_full,
        stop_on_error_passive: cfg.bus.stop_on_error_passive,
        max_position_rad: l.max_position_rad,
        max_velocity_rad_per_s: l.max_velocity_rad_per_s,
        stop_timeout: Duration::from_millis(l.stop_timeout_ms.into()),
        scaling: Scaling {
            rad_per_count: cfg.drive.rad_per_count(),
            velocity_units_per_rad_s: sc.velocity_units_per_rad_s,
            velocity_from_position: sc.velocity_from_position,
            rated_torque_nm: rated_nm,
            max_torque_permille: sc.max_torque_permille,
        },
        reference: cfg.reference.clone(),
        priority: cfg.cycle.priority,
        lock_memory: cfg.cycle.lock_memory,
        cpu: cfg.cycle.cpu,
    };
    Setup {
        cycle,
        drive_max_nm,
    }
}

/// The cycle thread's bus: its endpoint, or in lockstep the embedded drive, taken over
/// from its thread now that the bring-up is done.
fn hand_over(
    cycle_side: CycleSide<'_>,
    cfg: &Config,
    master_node: NodeId,
) -> Result<Box<dyn Bus>, Supervise> {
    let (bus, emulator, heard, wire, cpu) = match cycle_side {
        CycleSide::Bus(b) => return Ok(b),
        CycleSide::Lockstep {
            bus,
            emulator,
            heard,
            wire,
            cpu,
        } => (bus, emulator, heard, wire, cpu),
    };
    let master = plant_emulator::lockstep::MasterHeartbeat {
        node: master_node,
        period: Duration::from_millis(cfg.limits.master_heartbeat_ms.into()),
    };
    let (drive, thread_cpu) = emulator
        .into_lockstep(&bus, master, wire)
        .map_err(|e| other("lockstep hand-over", e))?;
    *cpu = Some(thread_cpu);
    drive.heard_before(can_protocol::bus::queued(heard.as_ref()));
    tracing::info!("lockstep: the drive runs on the cycle thread from here");
    Ok(Box::new(drive))
}

/// The supervisor's watch of the drive while the cycle runs: its heartbeat, EMCYs, a
/// reboot, another master's NMT commands, and the logs' health; each asks the cycle to
/// stop, which ends in its safe stop.
struct Watch<'a> {
    cfg: &'a Config,
    node: NodeId,
    /// The drive's vendor ID, for the EMCY's meaning.
    vendor: Option<u32>,
    shared: &'a Shared,
    log: hil_log::LogSender<DaemonRecord>,
    logs: &'a [hil_log::LogHealth],
    wall_clock: LeadClock,
    consumer: HeartbeatConsumer,
    last_poll: Instant,
    log_failure_seen: bool,
    /// A status line on the terminal.
    tty: bool,
    started: Instant,
}

impl<'a> Watch<'a> {
    fn new(
        cfg: &'a Config,
        ends: &Ends,
        info: &DriveInfo,
        shared: &'a Shared,
        mcap: &McapLog<DaemonRecord>,
        logs: &'a [hil_log::LogHealth],
    ) -> Self {
        let mut consumer = HeartbeatConsumer::new();
        // Not in lockstep: the drive is on the cycle thread and beats in its virtual time,
        // which a stall of the host (steal, a debugger, a loaded machine) holds still while
        // the wall clock runs on; by the wall clock its beats would look lost.
        if info.plan.drive_heartbeat && cfg.cycle.pace != Pace::Lockstep {
            consumer.watch(ConsumerEntry {
                node: ends.node,
                timeout: Duration::from_millis(u64::from(cfg.limits.drive_heartbeat_ms) * 3),
            });
        }
        Self {
            cfg,
            node: ends.node,
            vendor: info.identity[0],
            shared,
            log: sender_for(cfg.cycle.pace, mcap.sender()),
            logs,
            wall_clock: ends.wall_clock.clone(),
            consumer,
            last_poll: Instant::now(),
            log_failure_seen: false,
            tty: !ends.json && std::io::stdout().is_terminal(),
            started: Instant::now(),
        }
    }

    /// Watches until the cycle thread has finished its safe stop (`done`); then what came
    /// in the safe stop's last moments and is still queued (the cycle's end and a frame
    /// can be ready at once): an EMCY is not lost from the log. As much as a bring-up's
    /// worth, so that a busy bus cannot hold the run's end.
    async fn until_done(
        &mut self,
        bus: &mut AsyncBus,
        mut done: tokio::sync::oneshot::Receiver<()>,
    ) {
        let mut poll = tokio::time::interval(Duration::from_millis(5));
        let mut status = tokio::time::interval(Duration::from_millis(200));
        loop {
            tokio::select! {
                _ = &mut done => break,
                r = bus.read_frame() => match r {
                    Ok(rx) => self.on_frame(&rx),
                    Err(e) => {
                        tracing::error!("{e}");
                        self.shared.request_stop(StopCause::BusError);
                        let _ = (&mut done).await;
                        break;
                    }
                },
                _ = poll.tick() => self.on_poll(),
                _ = status.tick(), if self.tty => draw_status(self.shared, self.started),
            }
        }
        for _ in 0..cycle::HEARD_AT_MOST {
            let Ok(Some(rx)) = bus.read_frame_timeout(Duration::ZERO).await else {
                break;
            };
            self.log_emcy(&rx);
        }
        if self.tty {
            println!();
        }
    }

    /// A frame on the tokio side's socket.
    fn on_frame(&mut self, rx: &can_protocol::bus::Received) {
        let now = Instant::now();
        let f = &rx.frame;
        let node = self.node;
        let _ = self.consumer.on_frame(f, now);
        let running = !self.shared.stopping();
        // The drive rebooted: its boot-up message, or its heartbeat no longer operational
        // (with or without a consumer configured).
        if let Ok(hb) = Heartbeat::decode(f)
            && hb.node == node
            && running
        {
            if hb.is_boot_up() {
                tracing::error!("node {node} sent its boot-up message mid-run: the drive rebooted");
                self.shared.request_stop(StopCause::DriveRebooted);
            } else if hb.state != NmtState::Operational {
                tracing::error!(
                    "node {node}'s heartbeat says {:?} mid-run: it left operational",
                    hb.state
                );
                self.shared.request_stop(StopCause::DriveRebooted);
            }
        }
        // Another master: an NMT command to the drive.
        if let Ok(m) = NmtMessage::decode(f)
            && m.addresses(node)
            && m.command != NmtCommand::Start
            && running
        {
            tracing::error!(
                "NMT {:?} to {} from another master mid-run: the drive is no longer under this run's control",
                m.command,
                m.target
                    .map_or("every node".to_owned(), |n| format!("node {n}"))
            );
            // Logged once, by the cycle or here, whichever hears it first (in lockstep the
            // cycle does not hear the real bus).
            if self.shared.first_to_log_nmt(m.command, rx.timestamp) {
                let record = DriveStateRecord::ForeignNmt {
                    command: cycle::nmt_name(m.command),
                };
                self.log
                    .log(DaemonRecord::Drive(record, self.wall_clock.ns(now)));
            }
            self.shared.request_stop(StopCause::ForeignNmt);
        }
        if self.log_emcy(rx) {
            self.shared.request_stop(StopCause::Emcy);
        }
    }

    /// An EMCY from the drive: said and logged, with the time it arrived; true if it is
    /// one.
    fn log_emcy(&self, rx: &can_protocol::bus::Received) -> bool {
        let Ok(e) = Emcy::decode(&rx.frame) else {
            return false;
        };
        if e.node != self.node || e.error_code == emcy::code::NO_ERROR {
            return false;
        }
        tracing::error!(
            "EMCY from node {}: {}",
            self.node,
            emcy::explain(&e, self.vendor)
        );
        let record = DriveStateRecord::Emcy {
            code: e.error_code,
            register: e.error_register,
            meaning: emcy::describe(e.error_code),
        };
        self.log.log(DaemonRecord::Drive(
            record,
            self.wall_clock.ns(rx.timestamp),
        ));
        true
    }

    /// Every 5 ms: a host that held the process still, the drive's heartbeat, the logs.
    fn on_poll(&mut self) {
        let now = Instant::now();
        // Polled every 5 ms: a poll this late means the host held the process still (a
        // loaded machine, a debugger, SIGSTOP). The drive's beats of that time are still
        // to be read (a real drive's in the socket), or an embedded drive was held still
        // too: the watch starts again.
        let gap = now.saturating_duration_since(self.last_poll);
        self.last_poll = now;
        if gap > SUPERVISOR_HELD_STILL {
            tracing::warn!(
                "the host held this process still for {} ms: the drive's heartbeat watch starts again",
                gap.as_millis()
            );
            self.consumer.resumed(now);
        }
        if let Some(HeartbeatEvent::Timeout(n)) = self.consumer.poll(now) {
            tracing::error!("heartbeat of node {n} lost");
            self.shared.request_stop(StopCause::HeartbeatLost);
        }
        // A log that can no longer be written: within a poll (5 ms) of the writer meeting
        // the error.
        if self.log_failure_seen {
            return;
        }
        let failed = self
            .logs
            .iter()
            .find_map(|h| h.failed().then(|| h.error()).flatten());
        let Some(e) = failed else {
            return;
        };
        self.log_failure_seen = true;
        match self.cfg.logging.on_error {
            OnLogError::Stop => {
                tracing::error!("{e}: stopping (logging.on_error = \"stop\")");
                self.shared.request_stop(StopCause::LogFailed);
            }
            OnLogError::Continue => tracing::error!(
                "{e}: the run goes on without that log (logging.on_error = \"continue\"); the report counts what was lost"
            ),
        }
    }
}

/// What the end's SDO exchanges go over.
struct EndSide<'a> {
    cfg: &'a Config,
    ends: &'a Ends,
    /// The tokio side's endpoint, which opens a sibling.
    raw: &'a Arc<dyn Bus>,
    /// The cycle's endpoint, handed back (in lockstep: the drive).
    cycle_side: Box<dyn Bus>,
    /// The cycle's frame sender, for the exchanges' frames.
    sender: hil_log::LogSender<DaemonRecord>,
}

/// The end's SDO exchanges with the drive: its state where the PDOs stopped, its release.
/// Over an endpoint of their own that hears only its SDO answers, logged as the cycle
/// logged its frames: on the bus, or in lockstep on the cycle side, where the drive is
/// (its answers come at once, on the modeled wire).
async fn end_exchanges(
    end: EndSide<'_>,
    bring: &BringUp<'_>,
    info: &mut DriveInfo,
    summary: &mut CycleSummary,
) {
    let (cfg, node, shared_bus) = (end.cfg, end.ends.node, end.ends.shared_bus);
    let consumer_heartbeat = can_protocol::profile::index::CONSUMER_HEARTBEAT;
    let watched = info
        .plan
        .writes
        .iter()
        .find(|w| w.index == consumer_heartbeat)
        .map(|w| w.sub);
    // Its state is asked by SDO where its TPDOs did not confirm the stop: none came (the
    // drive rebooted, was stopped or reset, or its PDOs died), or they stopped part-way (a
    // follower's SYNC producer stopped with it, and a synchronous drive takes no more of
    // the stop's commands), or the drive did not do what they asked.
    let unconfirmed = if summary.pdos_stopped {
        Some("no PDOs at the end")
    } else {
        (!summary.stop_confirmed).then_some("the safe stop not confirmed through the TPDOs")
    };
    if unconfirmed.is_none() && !(shared_bus && watched.is_some()) {
        return;
    }
    let clock = end.ends.clock;
    let side = || -> Result<AsyncBus, BusError> {
        let side = match cfg.cycle.pace {
            Pace::Lockstep => end.cycle_side,
            _ => end.raw.open_sibling()?,
        };
        side.set_filters(&[CanFilter::standard(cob::sdo_tx(node))])?;
        AsyncBus::new(match cfg.logging.cycle_records {
            true => Box::new(log::LoggedBus::new(side, end.sender, clock)),
            false => side,
        })
    };
    match side() {
        Ok(mut side) => {
            // Its last TPDO is not its state now, or not the state the stop was to leave
            // it in.
            if let Some(why) = unconfirmed {
                final_state_by_sdo(&mut side, node, &cfg.limits, why, summary).await;
            }
            // Stopped and disabled: a drive that outlives the run no longer watches the
            // heartbeat, which stops here. One not confirmed disabled keeps its watch, and
            // its own reaction.
            if let Some(sub) = watched
                && shared_bus
                && summary.stop_confirmed
            {
                info.released = master::release(&mut bring.sdo(&mut side), node, sub).await;
            }
        }
        // Nothing newer than its last TPDO: that stays the report's state.
        Err(e) if let Some(why) = unconfirmed => tracing::error!(
            "{why}, and no endpoint to ask the drive's state by SDO: {e}; the state reported is the drive's last TPDO's"
        ),
        Err(e) => tracing::warn!(
            "no endpoint to release the drive by SDO: {e}; it still watches the daemon's heartbeat, which ends with the run"
        ),
    }
}

/// The drive's state by SDO at the end of a run whose stop its TPDOs did not confirm
/// (`why`), into `summary`; a drive found still powered is disabled by SDO first (disable
/// voltage: torque off at once), confirmed by its statusword read until it shows, within
/// the stop timeout.
pub(super) async fn final_state_by_sdo(
    bus: &mut AsyncBus,
    node: NodeId,
    l: &crate::config::LimitsConfig,
    why: &str,
    summary: &mut CycleSummary,
) {
    let timeout = Duration::from_millis(l.sdo_timeout_ms.into());
    let mut sdo = master::Sdo::new(bus, node, timeout).with_retries(l.sdo_retries);
    match sdo
        .read_uint(can_protocol::profile::index::STATUSWORD, 0, 2)
        .await
    {
        Ok(sw) => {
            let mut state = State::from_statusword(sw as u16);
            let name = |s: Option<State>| {
                s.map_or_else(|| "no CiA 402 state".to_owned(), |s| s.to_string())
            };
            tracing::info!("{why}: statusword 0x{sw:04X} by SDO ({})", name(state));
            if matches!(
                state,
                Some(
                    State::OperationEnabled
                        | State::QuickStopActive
                        | State::SwitchedOn
                        | State::FaultReactionActive
                )
            ) {
                // Still powered and the PDOs gone: the safe stop by SDO, disable
                // voltage, then its state as it shows.
                tracing::warn!(
                    "the drive is still {}: disabling it by SDO (0x6040 = 0)",
                    name(state)
                );
                let stop = Duration::from_millis(l.stop_timeout_ms.into());
                match master::bring_down(&mut sdo, stop, false).await {
                    master::Left::Disabled { state: s, .. } => state = Some(s),
                    left => {
                        if let master::Left::Unconfirmed(why) = &left {
                            tracing::error!("disable by SDO not confirmed: {why}");
                        }
                        if let Ok(sw) = sdo
                            .read_uint(can_protocol::profile::index::STATUSWORD, 0, 2)
                            .await
                        {
                            state = State::from_statusword(sw as u16);
                        }
                    }
                }
            }
            summary.final_state = state;
            summary.final_state_from = "sdo";
            // Not producing torque, whatever brought it there.
            summary.stop_confirmed = matches!(
                state,
                Some(
                    State::SwitchOnDisabled
                        | State::ReadyToSwitchOn
                        | State::NotReadyToSwitchOn
                        | State::Fault
                )
            );
        }
        Err(e) => {
            // Nothing newer than its last TPDO: that stays the report's state (and
            // says so), nothing later is invented.
            tracing::error!(
                "{why}, and no answer to an SDO read of the statusword: {e}; the state reported is the drive's last TPDO's"
            );
        }
    }
}
