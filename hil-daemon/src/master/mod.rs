//! Drive bring-up over SDO and NMT (tokio side, before the cycle starts): find the drive,
//! check what it is, configure the PDOs, SYNC and heartbeats, read every value back, start
//! it and walk the CiA 402 state machine to operation enabled in CST.
//!
//! [`bring_up_until`] runs the stages in order, each a function below; the folder holds
//! what they use, by concept: errors, SDO access, listening for other masters, the facts
//! read, enabling, and the bring-down.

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
use crate::drive_plan::{self, DriveFacts, Plan, PlanInput};

mod bring_down;
mod enable;
mod error;
mod facts;
mod listen;
mod sdo;

pub use bring_down::*;
pub use enable::*;
pub use error::*;
pub use facts::*;
pub use listen::*;
pub use sdo::*;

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

/// Brings the drive up to operation enabled in CST. `bus` is the tokio side's endpoint;
/// its filters are set for SDO responses, heartbeat and EMCY of the drive.
///
/// Order (ARCHITECTURE.md, Real drives): alive (else reset communication), no other master's SYNC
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

/// The bring-up's stages, in order; [`bring_up_until`] cleans up after one that fails.
async fn steps(
    bus: &mut AsyncBus,
    b: &BringUp<'_>,
    stop: StopCheck<'_>,
    progress: &mut Progress,
) -> Result<DriveInfo, BringUpError> {
    let filters = listen_filters(b);
    bus.set_filters(&filters)?;
    // 1. Alive, and no other master.
    hear_the_bus(bus, b, stop, &filters[..4]).await?;
    if let Some(n) = &b.on_air {
        n.notify_one();
    }
    // Whatever state it is in, configure in pre-operational.
    if let Some(cause) = stop() {
        return Err(BringUpError::Stopped(cause));
    }
    progress.stage = Stage::Configuring;
    nmt(bus, NmtCommand::EnterPreOperational, b.input.node)?;
    // 2. A drive left switched on or enabled: down first.
    bring_down_if_left_on(bus, b, stop).await?;
    let mut sdo = b.sdo(bus).with_stop(stop);
    // 3. What is it, and what does it have?
    let mut facts =
        gather_facts(&mut sdo, b.input.drive.write_max_torque_permille.is_some()).await?;
    // 4. The plan's writes, each read back; a write the drive refuses for its access or
    // its limits is learnt, and the plan made again with it (each time one write fewer).
    let mut before = None;
    let (identity, plan) = loop {
        let (identity, plan) = plan_for(b, &facts, before.as_ref())?;
        match write_plan(&mut sdo, &plan, progress).await? {
            None => break (identity, plan),
            Some(refused) => {
                before = Some(plan);
                tracing::warn!(
                    "node {}: {} refused {} ({}): planned again with what the drive takes",
                    b.input.node,
                    object(refused.write.index, refused.write.sub),
                    drive_plan::show(&refused.write.value),
                    refused.code
                );
                learn(&mut sdo, &mut facts, &refused).await?;
            }
        }
    };
    // 5. Start, then CiA 402 to operation enabled (fault reset first if faulted).
    sdo.check_stop()?;
    progress.stage = Stage::Enabling;
    nmt(sdo.bus, NmtCommand::Start, b.input.node)?;
    confirm_mode(&mut sdo, b.input.node, b.mode_timeout).await?;
    walk_to(&mut sdo, Target::OperationEnabled, b.timeout).await?;
    Ok(DriveInfo {
        device_type: identity.device_type,
        identity: identity.identity,
        supported_modes: identity.supported_modes,
        plan,
        released: false,
    })
}

/// The tokio side's filters: the drive's SDO responses, heartbeat and EMCY, and other
/// masters' NMT commands to it (for the supervision of the run); with a listen window,
/// before the bring-up only, what another master sends (`listen`): its SYNC, its commands
/// and SDO requests to the drive, a heartbeat of the daemon's node-ID.
fn listen_filters(b: &BringUp<'_>) -> Vec<CanFilter> {
    let node = b.input.node;
    let mut filters = vec![
        CanFilter::standard(cob::sdo_tx(node)),
        CanFilter::standard(cob::heartbeat(node)),
        CanFilter::standard(cob::emcy(node)),
        CanFilter::standard(cob::NMT),
    ];
    if b.listen.is_some() {
        filters.extend(Heard::cob_ids(node, b.input.master).map(CanFilter::standard));
    }
    filters
}

/// Sends NMT `command` to `node`.
fn nmt(bus: &mut AsyncBus, command: NmtCommand, node: NodeId) -> Result<(), BringUpError> {
    bus.write_frame(
        &NmtMessage {
            command,
            target: Some(node),
        }
        .encode(),
    )?;
    Ok(())
}

/// Stage 1: the drive alive (else its communication reset and its boot-up waited for);
/// with a listen window, no other master heard in it, and a follower's SYNC heard at its
/// period. Then the filters the bring-up keeps (`kept`).
async fn hear_the_bus(
    bus: &mut AsyncBus,
    b: &BringUp<'_>,
    stop: StopCheck<'_>,
    kept: &[CanFilter],
) -> Result<(), BringUpError> {
    let node = b.input.node;
    let window = b.listen;
    let started = Instant::now();
    let mut ear = Ear::default();
    let another_master = |heard| {
        Err(BringUpError::AnotherMaster {
            node,
            heard,
            listened: started.elapsed(),
        })
    };
    let watching = window.is_some();
    let alive = async |bus: &mut AsyncBus, ear: Option<&mut Ear>| {
        let end = Instant::now() + b.timeout;
        listen(bus, &b.input, end, true, ear, stop).await
    };
    if !alive(bus, watching.then_some(&mut ear)).await? {
        if ear.heard.any() {
            return another_master(ear.heard);
        }
        nmt(bus, NmtCommand::ResetCommunication, node)?;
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
        bus.set_filters(kept)?;
    }
    Ok(())
}

/// Stage 2: a drive left switched on or enabled (by another master, or a run that
/// crashed) has its power stage off before anything of it is changed, a stop asked for
/// meanwhile heeded once it is off. (A device without a statusword is refused later, as
/// no CiA 402 drive.)
async fn bring_down_if_left_on(
    bus: &mut AsyncBus,
    b: &BringUp<'_>,
    stop: StopCheck<'_>,
) -> Result<(), BringUpError> {
    let node = b.input.node;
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
    Ok(())
}

/// What the drive says it is: device type, identity (0x1018:1-4), supported modes.
struct Identity {
    device_type: u32,
    identity: [Option<u32>; 4],
    supported_modes: Option<u32>,
}

/// Stage 3: the drive's identity, logged, and the plan for it, its fallbacks and warnings
/// logged (made again after a refused write: only what the plan `before` did not say); a
/// drive the plan cannot use refused with every reason at once (one that is not a CiA 402
/// drive or has no CST, alone, with its own error).
fn plan_for(
    b: &BringUp<'_>,
    facts: &DriveFacts,
    before: Option<&Plan>,
) -> Result<(Identity, Plan), BringUpError> {
    let node = b.input.node;
    let device_type = facts.value(0x1000, 0).unwrap_or(0) as u32;
    let identity = [1, 2, 3, 4].map(|s| facts.value(0x1018, s).map(|v| v as u32));
    let supported_modes = facts.value(0x6502, 0).map(|v| v as u32);
    if before.is_none() {
        tracing::info!(
            "node {node}: device type 0x{device_type:08X}, vendor {}, product {}, revision {}, serial {}, supported modes {}",
            hex(identity[0]),
            hex(identity[1]),
            hex(identity[2]),
            hex(identity[3]),
            hex(supported_modes)
        );
    }
    let plan = drive_plan::plan(&b.input, facts);
    let new = |said: fn(&Plan) -> &Vec<String>, line: &String| {
        !before.is_some_and(|p| said(p).contains(line))
    };
    for f in plan.fallbacks.iter().filter(|f| new(|p| &p.fallbacks, f)) {
        tracing::warn!("fallback: {f}");
    }
    for w in plan.warnings.iter().filter(|w| new(|p| &p.warnings, w)) {
        tracing::warn!("{w}");
    }
    if plan.missing.len() == 1 {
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
    }
    if !plan.usable() {
        return Err(BringUpError::Unusable {
            node,
            reasons: plan.missing.clone(),
        });
    }
    let identity = Identity {
        device_type,
        identity,
        supported_modes,
    };
    Ok((identity, plan))
}

/// Stage 4: the plan's writes, each read back, up to one the drive refuses for its access
/// or its limits (returned); which entry of 0x1016 now watches the daemon's heartbeat goes
/// into `progress`.
async fn write_plan(
    sdo: &mut Sdo<'_>,
    plan: &Plan,
    progress: &mut Progress,
) -> Result<Option<Refused>, BringUpError> {
    for k in &plan.kept {
        tracing::info!("{k}");
    }
    for w in &plan.writes {
        tracing::debug!(
            "write {} = {} ({})",
            object(w.index, w.sub),
            drive_plan::show(&w.value),
            w.why
        );
        if let Err(e) = sdo.write_checked(w.index, w.sub, &w.value).await {
            return match Refused::of(w, &e) {
                Some(refused) => Ok(Some(refused)),
                None => Err(e),
            };
        }
        if w.index == can_protocol::profile::index::CONSUMER_HEARTBEAT {
            progress.watching = Some(w.sub);
        }
    }
    Ok(None)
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
