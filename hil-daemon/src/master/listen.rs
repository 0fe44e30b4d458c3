//! Listening before anything is sent: another master on the bus (its SYNC, commands, SDO
//! requests to the drive, a heartbeat of the daemon's node-ID), and the SYNC a follower is
//! to follow.

use super::*;

/// How often a wait for the drive asks whether to stop.
pub(super) const STOP_POLL: Duration = Duration::from_millis(10);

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
    pub(super) fn cob_ids(node: NodeId, master: NodeId) -> [u16; 7] {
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
    pub(super) fn count(&mut self, id: u16, node: NodeId, master: NodeId, syncs_foreign: bool) {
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
pub(super) fn check_followed(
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

/// What a listen window keeps of what it hears ([`listen()`]).
#[derive(Default)]
pub(super) struct Ear {
    /// Another master's frames.
    pub(super) heard: Heard,
    /// Each SYNC's arrival, with another producer to follow (`cycle.sync_producer =
    /// false`).
    pub(super) followed: Vec<Instant>,
}

/// Listens until `end`, asking `stop` every [`STOP_POLL`], keeping what it hears in `ear`
/// if given (another master's frames as [`Heard::count`] counts them; the SYNCs to follow
/// where `input` has another SYNC producer); with `until_alive`, returns `true` at the
/// node's boot-up or heartbeat.
pub(super) async fn listen(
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
