//! Heartbeat and boot-up (CiA 301 v4.2, 7.2.8.3.2.2), with sans-IO producer and consumer.

use std::time::{Duration, Instant};

use crate::cob::{self, NodeId};
use crate::decode::{DecodeError, expect};
use crate::frame::CanFrame;
use crate::nmt::NmtState;

/// A heartbeat (or, with state `Initialising`, the boot-up message) of one node.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Heartbeat {
    /// The producing node.
    pub node: NodeId,
    /// Its NMT state.
    pub state: NmtState,
}

impl Heartbeat {
    /// The boot-up message of a node: `0x700+n`, one byte 0x00.
    pub fn boot_up(node: NodeId) -> Self {
        Self {
            node,
            state: NmtState::Initialising,
        }
    }

    /// True for the boot-up message.
    pub fn is_boot_up(&self) -> bool {
        self.state == NmtState::Initialising
    }

    /// Encodes as `0x700+n` with the one state byte.
    pub fn encode(&self) -> CanFrame {
        CanFrame::standard(cob::heartbeat(self.node), &[self.state.code()])
    }

    /// Decodes any node's heartbeat.
    pub fn decode(frame: &CanFrame) -> Result<Self, DecodeError> {
        const WHAT: &str = "heartbeat";
        let raw = frame.standard_id().unwrap_or(0);
        let node = match cob::classify(raw) {
            Some(cob::Function::Heartbeat(n)) => n,
            _ => {
                return Err(DecodeError::WrongId {
                    what: WHAT,
                    expected: cob::HEARTBEAT_BASE,
                    got: frame.id(),
                });
            }
        };
        let d = expect(frame, WHAT, raw, &[1], "1")?;
        let state = NmtState::from_code(d[0]).ok_or(DecodeError::BadValue {
            what: WHAT,
            field: "NMT state",
            value: d[0].into(),
        })?;
        Ok(Self { node, state })
    }
}

/// Sends a heartbeat every producer time (object 0x1017; 0 disables it).
#[derive(Clone, Debug)]
pub struct HeartbeatProducer {
    node: NodeId,
    period: Option<Duration>,
    next: Option<Instant>,
}

impl HeartbeatProducer {
    /// A producer for `node` with producer time `period_ms` (0 = disabled).
    pub fn new(node: NodeId, period_ms: u16) -> Self {
        let mut p = Self {
            node,
            period: None,
            next: None,
        };
        p.set_period_ms(period_ms, None);
        p
    }

    /// Changes the producer time; the first heartbeat follows one period after `now`
    /// (or at the next poll if `now` is `None`).
    pub fn set_period_ms(&mut self, period_ms: u16, now: Option<Instant>) {
        self.period = (period_ms > 0).then(|| Duration::from_millis(period_ms.into()));
        self.next = match (self.period, now) {
            (Some(p), Some(t)) => Some(t + p),
            _ => None,
        };
    }

    /// Starts the grid again at `now`: the next heartbeat one period after it. For a node
    /// whose clock changes under it (an emulated drive handed over to virtual time).
    pub fn restart(&mut self, now: Instant) {
        self.next = self.period.map(|p| now + p);
    }

    /// When the next heartbeat is due, if enabled and scheduled.
    pub fn next_deadline(&self) -> Option<Instant> {
        self.next
    }

    /// Returns the heartbeat frame if one is due at `now`.
    pub fn poll(&mut self, now: Instant, state: NmtState) -> Option<CanFrame> {
        let period = self.period?;
        let due = *self.next.get_or_insert(now);
        if now < due {
            return None;
        }
        // Keep the grid; if we fell far behind, restart it from now rather than burst.
        let mut next = due + period;
        if next <= now {
            next = now + period;
        }
        self.next = Some(next);
        Some(
            Heartbeat {
                node: self.node,
                state,
            }
            .encode(),
        )
    }
}

/// One entry of object 0x1016: which node to watch and its timeout.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConsumerEntry {
    /// The producer node.
    pub node: NodeId,
    /// Heartbeat consumer time.
    pub timeout: Duration,
}

impl ConsumerEntry {
    /// Decodes the 0x1016 sub-entry value: bits 23..16 node id, 15..0 time in ms.
    /// Returns `None` for an unused entry (node 0 or time 0, CiA 301 7.5.2.19).
    pub fn from_u32(raw: u32) -> Option<Self> {
        let node = NodeId::new(((raw >> 16) & 0xFF) as u8).ok()?;
        let ms = raw & 0xFFFF;
        (ms > 0 && raw >> 24 == 0).then(|| Self {
            node,
            timeout: Duration::from_millis(ms.into()),
        })
    }

    /// Encodes as the 0x1016 sub-entry value.
    pub fn to_u32(self) -> u32 {
        let ms = self.timeout.as_millis().min(0xFFFF) as u32;
        u32::from(self.node.get()) << 16 | ms
    }
}

/// What the consumer noticed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum HeartbeatEvent {
    /// The node sent its boot-up message (it reset).
    BootUp(NodeId),
    /// The node's heartbeat reported a different NMT state.
    StateChanged {
        /// The node.
        node: NodeId,
        /// Its new state.
        state: NmtState,
    },
    /// No heartbeat within the consumer time (CiA 301: "heartbeat event").
    Timeout(NodeId),
}

#[derive(Clone, Debug)]
struct Watched {
    entry: ConsumerEntry,
    last: Option<(Instant, NmtState)>,
    /// When the heartbeat heard last is overdue: its time plus the consumer time (kept so
    /// that a poll compares two instants, where it would subtract them).
    due: Option<Instant>,
    timed_out: bool,
}

impl Watched {
    fn heard(&mut self, at: Instant, state: NmtState) {
        self.last = Some((at, state));
        self.due = at.checked_add(self.entry.timeout);
    }
}

/// Watches heartbeats of up to any number of producers (object 0x1016).
///
/// Monitoring of a node starts with its first heartbeat (CiA 301 7.2.8.2.2.2); after a
/// timeout it is reported once and re-armed by the next heartbeat.
#[derive(Clone, Debug, Default)]
pub struct HeartbeatConsumer {
    watched: Vec<Watched>,
}

impl HeartbeatConsumer {
    /// A consumer with no entries.
    pub fn new() -> Self {
        Self::default()
    }

    /// Sets (or replaces) the entry for a node.
    pub fn watch(&mut self, entry: ConsumerEntry) {
        self.watched.retain(|w| w.entry.node != entry.node);
        self.watched.push(Watched {
            entry,
            last: None,
            due: None,
            timed_out: false,
        });
    }

    /// Stops watching a node.
    pub fn unwatch(&mut self, node: NodeId) {
        self.watched.retain(|w| w.entry.node != node);
    }

    /// Removes every entry.
    pub fn clear(&mut self) {
        self.watched.clear();
    }

    /// The last state heard from a node, if any.
    pub fn last_state(&self, node: NodeId) -> Option<NmtState> {
        self.watched
            .iter()
            .find(|w| w.entry.node == node)
            .and_then(|w| w.last.map(|(_, s)| s))
    }

    /// Handles a frame; non-heartbeat frames and unwatched nodes are ignored.
    pub fn on_frame(&mut self, frame: &CanFrame, now: Instant) -> Option<HeartbeatEvent> {
        let hb = Heartbeat::decode(frame).ok()?;
        let w = self.watched.iter_mut().find(|w| w.entry.node == hb.node)?;
        let prev = w.last.map(|(_, s)| s);
        w.heard(now, hb.state);
        w.timed_out = false;
        if hb.is_boot_up() {
            return Some(HeartbeatEvent::BootUp(hb.node));
        }
        (prev != Some(hb.state)).then_some(HeartbeatEvent::StateChanged {
            node: hb.node,
            state: hb.state,
        })
    }

    /// Reports the first watched node whose heartbeat is overdue at `now`, once per timeout.
    pub fn poll(&mut self, now: Instant) -> Option<HeartbeatEvent> {
        for w in &mut self.watched {
            if let Some(due) = w.due
                && !w.timed_out
                && now > due
            {
                w.timed_out = true;
                return Some(HeartbeatEvent::Timeout(w.entry.node));
            }
        }
        None
    }

    /// The watcher was held still until `now` (its host stalled: a loaded machine, a
    /// debugger, SIGSTOP), and could neither hear a heartbeat nor judge one: each producer
    /// heard before has its whole consumer time again from `now`. One that is really gone
    /// is reported a consumer time after the stall instead of at once.
    pub fn resumed(&mut self, now: Instant) {
        for w in &mut self.watched {
            if let Some((at, state)) = w.last {
                w.heard(at.max(now), state);
            }
        }
    }

    /// The earliest instant at which [`poll`](Self::poll) could report a timeout.
    pub fn next_deadline(&self) -> Option<Instant> {
        self.watched
            .iter()
            .filter(|w| !w.timed_out)
            .filter_map(|w| w.due)
            .min()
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
    fn ms(n: u64) -> Duration {
        Duration::from_millis(n)
    }

    #[test]
    fn heartbeat_bytes() {
        // CiA 301 Table 51: pre-operational is 0x7F, boot-up 0x00.
        let hb = Heartbeat::decode(&parse_frame("702#7F").unwrap()).unwrap();
        assert_eq!(
            hb,
            Heartbeat {
                node: node(2),
                state: NmtState::PreOperational
            }
        );
        assert_eq!(
            Heartbeat::boot_up(node(2)).encode(),
            parse_frame("702#00").unwrap()
        );
        assert_eq!(
            Heartbeat {
                node: node(0x7F),
                state: NmtState::Operational
            }
            .encode(),
            parse_frame("77F#05").unwrap()
        );
        assert!(matches!(
            Heartbeat::decode(&parse_frame("702#85").unwrap()),
            Err(DecodeError::BadValue { value: 0x85, .. })
        ));
        assert!(matches!(
            Heartbeat::decode(&parse_frame("702#0505").unwrap()),
            Err(DecodeError::WrongLength { got: 2, .. })
        ));
        assert!(matches!(
            Heartbeat::decode(&parse_frame("700#05").unwrap()),
            Err(DecodeError::WrongId { .. })
        ));
    }

    #[test]
    fn producer_keeps_its_period_without_bursting() {
        let t0 = Instant::now();
        let mut p = HeartbeatProducer::new(node(3), 100);
        let st = NmtState::Operational;
        assert!(p.poll(t0, st).is_some());
        assert!(p.poll(t0 + ms(99), st).is_none());
        assert!(p.poll(t0 + ms(100), st).is_some());
        // A long stall produces one heartbeat, not a burst.
        assert!(p.poll(t0 + ms(1000), st).is_some());
        assert!(p.poll(t0 + ms(1001), st).is_none());
        assert_eq!(p.next_deadline(), Some(t0 + ms(1100)));
        p.set_period_ms(0, Some(t0));
        assert!(p.poll(t0 + ms(5000), st).is_none());
    }

    #[test]
    fn a_restarted_producer_keeps_its_period_from_the_restart() {
        let t0 = Instant::now();
        let mut p = HeartbeatProducer::new(node(3), 100);
        let st = NmtState::Operational;
        assert!(p.poll(t0, st).is_some());
        p.restart(t0 + ms(30));
        assert_eq!(p.next_deadline(), Some(t0 + ms(130)));
        assert!(p.poll(t0 + ms(100), st).is_none());
        assert!(p.poll(t0 + ms(130), st).is_some());
        let mut off = HeartbeatProducer::new(node(3), 0);
        off.restart(t0);
        assert_eq!(off.next_deadline(), None, "a disabled producer stays off");
    }

    #[test]
    fn consumer_entry_encoding() {
        // 0x1016 sub1 = 0x000101F4: node 1, 500 ms (CiA 301 7.5.2.19, Figure 77 layout).
        let e = ConsumerEntry::from_u32(0x0001_01F4).unwrap();
        assert_eq!(
            e,
            ConsumerEntry {
                node: node(1),
                timeout: ms(500)
            }
        );
        assert_eq!(e.to_u32(), 0x0001_01F4);
        assert_eq!(ConsumerEntry::from_u32(0x0001_0000), None);
        assert_eq!(ConsumerEntry::from_u32(0x0000_01F4), None);
    }

    /// A watcher held still for 600 ms gives a producer last heard 100 ms before the stall
    /// its whole 300 ms again from the end of the stall.
    #[test]
    fn a_watcher_held_still_gives_the_producer_its_time_again() {
        let t0 = Instant::now();
        let watching = || {
            let mut c = HeartbeatConsumer::new();
            c.watch(ConsumerEntry {
                node: node(1),
                timeout: ms(300),
            });
            c
        };
        let mut c = watching();
        c.resumed(t0); // nothing heard yet: nothing to restart
        assert_eq!(c.next_deadline(), None);
        c.on_frame(&parse_frame("701#05").unwrap(), t0);
        let resumed = t0 + ms(700);
        c.resumed(resumed);
        assert_eq!(c.next_deadline(), Some(resumed + ms(300)));
        assert_eq!(c.poll(resumed + ms(300)), None);
        assert_eq!(
            c.poll(resumed + ms(301)),
            Some(HeartbeatEvent::Timeout(node(1)))
        );
        // Without it, the stall is a loss.
        let mut c = watching();
        c.on_frame(&parse_frame("701#05").unwrap(), t0);
        assert_eq!(c.poll(resumed), Some(HeartbeatEvent::Timeout(node(1))));
    }

    #[test]
    fn consumer_times_out_once_and_rearms() {
        let t0 = Instant::now();
        let mut c = HeartbeatConsumer::new();
        c.watch(ConsumerEntry {
            node: node(1),
            timeout: ms(50),
        });
        // Not armed before the first heartbeat.
        assert_eq!(c.poll(t0 + ms(500)), None);
        let hb = Heartbeat {
            node: node(1),
            state: NmtState::Operational,
        }
        .encode();
        assert_eq!(
            c.on_frame(&hb, t0),
            Some(HeartbeatEvent::StateChanged {
                node: node(1),
                state: NmtState::Operational
            })
        );
        assert_eq!(c.on_frame(&hb, t0 + ms(40)), None);
        assert_eq!(c.next_deadline(), Some(t0 + ms(90)));
        assert_eq!(c.poll(t0 + ms(90)), None);
        assert_eq!(c.poll(t0 + ms(91)), Some(HeartbeatEvent::Timeout(node(1))));
        assert_eq!(c.poll(t0 + ms(200)), None);
        assert_eq!(
            c.on_frame(&Heartbeat::boot_up(node(1)).encode(), t0 + ms(300)),
            Some(HeartbeatEvent::BootUp(node(1)))
        );
        assert_eq!(c.poll(t0 + ms(351)), Some(HeartbeatEvent::Timeout(node(1))));
        // Other nodes are not watched.
        assert_eq!(c.on_frame(&Heartbeat::boot_up(node(9)).encode(), t0), None);
    }

    proptest! {
        #[test]
        fn heartbeat_round_trip(n in 1u8..=127, code in prop_oneof![Just(0u8), Just(4), Just(5), Just(0x7F)]) {
            let hb = Heartbeat { node: node(n), state: NmtState::from_code(code).unwrap() };
            prop_assert_eq!(Heartbeat::decode(&hb.encode()), Ok(hb));
        }

        #[test]
        fn consumer_entry_round_trip(n in 1u8..=127, t in 1u64..=0xFFFF) {
            let e = ConsumerEntry { node: node(n), timeout: ms(t) };
            prop_assert_eq!(ConsumerEntry::from_u32(e.to_u32()), Some(e));
        }

        #[test]
        fn arbitrary_frames_never_panic_the_consumer(frames in proptest::collection::vec(crate::arbitrary::frame(), 0..50)) {
            let t0 = Instant::now();
            let mut c = HeartbeatConsumer::new();
            c.watch(ConsumerEntry { node: node(1), timeout: ms(10) });
            for (i, f) in frames.iter().enumerate() {
                let _ = Heartbeat::decode(f);
                let _ = c.on_frame(f, t0 + ms(i as u64));
                let _ = c.poll(t0 + ms(i as u64));
            }
        }
    }
}
