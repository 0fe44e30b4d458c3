//! An in-process CAN bus: any number of endpoints, SocketCAN delivery semantics, and an
//! optional wire-time model.
//!
//! With a [`WireModel`], the bus carries one frame at a time: a frame written at `t` starts
//! when the bus is free (`max(t, end of the previous frame)`), occupies it for its bit
//! length, and is delivered to readers only when its last bit is through. So a loop over
//! this bus can never run faster than the same traffic on a real bus of that bitrate.
//!
//! A frame arrives at every endpoint at once, as every controller on a wire takes it at
//! its end of frame: no reader takes a frame before the write has put it in every other
//! endpoint's queue. So what one endpoint has read, every other has (a daemon's cycle
//! endpoint holds all that its bring-up endpoint heard), however the writer's thread is
//! scheduled between the queues.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard, Weak};
use std::time::{Duration, Instant};

use super::wire::WireModel;
use super::{Bus, BusError, CanFilter, ReaderWaker, Received, accepts};
use crate::frame::CanFrame;

/// Waits for a frame still on the wire up to this long are spun, not slept.
const SPIN_FOR_WIRE: Duration = Duration::from_micros(300);

/// Spins for a write still putting its frame in other endpoints' queues before a reader
/// yields its CPU (a few hundred nanoseconds, where a write takes tens).
const SPINS_FOR_DELIVERY: u32 = 1000;

/// Frames an endpoint buffers before it drops new ones (a socket's receive buffer).
pub const DEFAULT_RX_CAPACITY: usize = 4096;

/// A frame in an endpoint's queue, and the number of its write on the bus.
#[derive(Debug)]
struct Queued {
    seq: u64,
    rx: Received,
}

#[derive(Debug)]
struct Queue {
    frames: VecDeque<Queued>,
    errors: VecDeque<::socketcan::CanError>,
    filters: Option<Vec<CanFilter>>,
    dropped: u64,
    capacity: usize,
    /// Readers blocked on `ready` now: a write wakes them only when there are some (a
    /// wake is a system call, and a reader that spins or is busy needs none).
    waiting: u32,
    /// A [`ReaderWaker`] asked the reader to return: its next wait ends at once.
    woken: bool,
}

#[derive(Debug)]
struct Endpoint {
    queue: Mutex<Queue>,
    ready: Condvar,
    /// Error frames in `queue.errors`, changed with the queue locked: a reader that finds
    /// none takes no lock (the cycle looks once a cycle).
    errors: AtomicU64,
}

#[derive(Debug)]
struct Medium {
    endpoints: Vec<(u64, Weak<Endpoint>)>,
    next_id: u64,
    bus_free_at: Option<Instant>,
    /// Frames written so far: the last one's number.
    written: u64,
}

#[derive(Debug)]
struct Shared {
    name: String,
    wire: Option<WireModel>,
    medium: Mutex<Medium>,
    /// The number of the last frame in every endpoint's queue: a reader takes no frame
    /// written after it.
    delivered: Padded,
    /// How long a reader of an empty queue spins before it blocks \[ns\]; 0: never.
    idle_spin_ns: AtomicU64,
}

/// An atomic on a cache line of its own: readers spin on it while writers take the
/// medium's lock beside it.
#[derive(Debug)]
#[repr(align(64))]
struct Padded(AtomicU64);

impl std::ops::Deref for Padded {
    type Target = AtomicU64;
    fn deref(&self) -> &AtomicU64 {
        &self.0
    }
}

/// Poisoning only means another thread panicked mid-operation; the queues stay consistent
/// (every critical section is a few pushes and pops), so keep going.
fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// An in-process bus. Clone it freely; [`InProcBus::endpoint`] opens an endpoint.
#[derive(Clone, Debug)]
pub struct InProcBus {
    shared: Arc<Shared>,
}

impl InProcBus {
    /// A bus that delivers instantly.
    pub fn new(name: &str) -> Self {
        Self::build(name, None)
    }

    /// A bus that charges each frame its time on the wire.
    pub fn with_wire_model(name: &str, wire: WireModel) -> Self {
        Self::build(name, Some(wire))
    }

    fn build(name: &str, wire: Option<WireModel>) -> Self {
        Self {
            shared: Arc::new(Shared {
                name: name.to_owned(),
                wire,
                medium: Mutex::new(Medium {
                    endpoints: Vec::new(),
                    next_id: 0,
                    bus_free_at: None,
                    written: 0,
                }),
                delivered: Padded(AtomicU64::new(0)),
                idle_spin_ns: AtomicU64::new(0),
            }),
        }
    }

    /// Readers of an empty queue spin this long before they block. A blocked reader
    /// costs a futex wake-up per frame (tens of microseconds on a shared machine); for a
    /// loop that runs flat out (`asap`) spinning briefly keeps the peer's answer in
    /// microseconds. Costs CPU while idle: leave it at zero for paced loops.
    pub fn set_idle_spin(&self, spin: Duration) {
        let ns = u64::try_from(spin.as_nanos()).unwrap_or(u64::MAX);
        self.shared.idle_spin_ns.store(ns, Ordering::Relaxed);
    }

    /// The wire model, if any.
    pub fn wire_model(&self) -> Option<WireModel> {
        self.shared.wire
    }

    /// Reports a CAN error frame to every endpoint, as a controller would to every socket
    /// (for tests and fault injection: bus-off, error-passive, ...).
    pub fn report_error(&self, frame: ::socketcan::CanErrorFrame) {
        let e = frame.into_error();
        let m = lock(&self.shared.medium);
        for (_, weak) in &m.endpoints {
            if let Some(ep) = weak.upgrade() {
                let mut q = lock(&ep.queue);
                q.errors.push_back(e.clone());
                ep.errors.store(q.errors.len() as u64, Ordering::Release);
            }
        }
    }

    /// Opens a new endpoint with no filters (receives everything).
    pub fn endpoint(&self) -> InProcEndpoint {
        self.endpoint_with_capacity(DEFAULT_RX_CAPACITY)
    }

    /// Opens an endpoint whose receive queue holds `capacity` frames.
    pub fn endpoint_with_capacity(&self, capacity: usize) -> InProcEndpoint {
        let ep = Arc::new(Endpoint {
            queue: Mutex::new(Queue {
                frames: VecDeque::with_capacity(capacity.min(DEFAULT_RX_CAPACITY)),
                errors: VecDeque::new(),
                filters: None,
                dropped: 0,
                capacity,
                waiting: 0,
                woken: false,
            }),
            ready: Condvar::new(),
            errors: AtomicU64::new(0),
        });
        let mut m = lock(&self.shared.medium);
        let id = m.next_id;
        m.next_id += 1;
        m.endpoints.push((id, Arc::downgrade(&ep)));
        InProcEndpoint {
            bus: self.clone(),
            id,
            me: ep,
            empty_at: AtomicU64::new(u64::MAX),
        }
    }
}

/// One endpoint of an [`InProcBus`].
#[derive(Debug)]
pub struct InProcEndpoint {
    bus: InProcBus,
    id: u64,
    me: Arc<Endpoint>,
    /// The bus's count of delivered writes when [`Bus::poll_frame`] last found this queue
    /// empty: while the count stays there, nothing has come since.
    empty_at: AtomicU64,
}

impl InProcEndpoint {
    /// Frames dropped because this endpoint's queue was full.
    pub fn dropped(&self) -> u64 {
        lock(&self.me.queue).dropped
    }

    /// Frames waiting (delivered or still on the wire).
    pub fn pending(&self) -> usize {
        lock(&self.me.queue).frames.len()
    }
}

impl Bus for InProcEndpoint {
    fn name(&self) -> &str {
        &self.bus.shared.name
    }

    fn take_error(&self) -> Option<::socketcan::CanError> {
        if self.me.errors.load(Ordering::Acquire) == 0 {
            return None;
        }
        let mut q = lock(&self.me.queue);
        let e = q.errors.pop_front();
        self.me
            .errors
            .store(q.errors.len() as u64, Ordering::Release);
        e
    }

    fn write_frame(&self, frame: &CanFrame) -> Result<(), BusError> {
        let now = Instant::now();
        let mut m = lock(&self.bus.shared.medium);
        let delivered_at = match self.bus.shared.wire {
            Some(w) => {
                let start = m.bus_free_at.map_or(now, |free| free.max(now));
                let end = start + w.frame_time(frame);
                m.bus_free_at = Some(end);
                end
            }
            None => now,
        };
        m.written += 1;
        let seq = m.written;
        let rx = Received {
            frame: *frame,
            timestamp: delivered_at,
        };
        // Deliver while holding the medium lock, so every endpoint sees frames in bus order.
        m.endpoints.retain(|(id, weak)| {
            let Some(ep) = weak.upgrade() else {
                return false;
            };
            if *id != self.id {
                let mut q = lock(&ep.queue);
                if accepts(q.filters.as_deref(), frame.id()) {
                    if q.frames.len() >= q.capacity {
                        q.dropped += 1;
                    } else {
                        q.frames.push_back(Queued { seq, rx });
                        // Wake the reader after unlocking its queue, so it does not wake
                        // into a held lock and spin on it; only a reader that waits.
                        let waiting = q.waiting > 0;
                        drop(q);
                        if waiting {
                            ep.ready.notify_all();
                        }
                    }
                }
            }
            true
        });
        // In every queue now: readers may take it.
        self.bus.shared.delivered.store(seq, Ordering::Release);
        Ok(())
    }

    fn read_frame_deadline(&self, deadline: Instant) -> Result<Option<Received>, BusError> {
        let mut q = lock(&self.me.queue);
        let mut spun = false;
        loop {
            let now = Instant::now();
            let wake = match q.frames.front() {
                Some(f) if f.rx.timestamp <= now => {
                    if self.bus.shared.delivered.load(Ordering::Acquire) >= f.seq {
                        return Ok(q.frames.pop_front().map(|f| f.rx));
                    }
                    // Its write is still putting it in other endpoints' queues: it has not
                    // arrived until it is in all of them. The writer is a few pushes from
                    // done (a reader spinning for its frame sees it at the first): spin for
                    // it, then yield, as it may have been preempted.
                    let seq = f.seq;
                    if now >= deadline || std::mem::take(&mut q.woken) {
                        return Ok(None);
                    }
                    drop(q);
                    let mut spins = 0;
                    while self.bus.shared.delivered.load(Ordering::Acquire) < seq
                        && Instant::now() < deadline
                    {
                        if spins < SPINS_FOR_DELIVERY {
                            spins += 1;
                            std::hint::spin_loop();
                        } else {
                            std::thread::yield_now();
                        }
                    }
                    q = lock(&self.me.queue);
                    continue;
                }
                // Still on the wire: wait for its last bit, or the deadline if sooner.
                Some(f) => f.rx.timestamp.min(deadline),
                None => deadline,
            };
            if (now >= deadline && wake <= now) || std::mem::take(&mut q.woken) {
                return Ok(None);
            }
            // A frame's last bit is at most a frame time away (~135 us at 1 Mbit/s): a
            // timed sleep would overshoot it by the timer slack (50 us) and the wake-up,
            // so the reader spins for it instead, with the queue unlocked.
            if q.frames.front().is_some() && wake - now <= SPIN_FOR_WIRE {
                drop(q);
                while Instant::now() < wake {
                    std::hint::spin_loop();
                }
                q = lock(&self.me.queue);
                continue;
            }
            let spin = self.bus.shared.idle_spin_ns.load(Ordering::Relaxed);
            if q.frames.is_empty() && spin > 0 && !spun {
                spun = true;
                // Each write that has reached every queue moves `delivered` on: only then
                // is there anything new to look for (a frame in the queue before it is not
                // to be taken yet), and reading it costs the writer no lock. Read with the
                // queue still locked (and empty), so no frame for it can come unseen.
                let mut seen = self.bus.shared.delivered.load(Ordering::Acquire);
                drop(q);
                let until = (now + Duration::from_nanos(spin)).min(deadline);
                while Instant::now() < until {
                    std::hint::spin_loop();
                    let now_delivered = self.bus.shared.delivered.load(Ordering::Acquire);
                    if now_delivered != seen {
                        seen = now_delivered;
                        if let Ok(g) = self.me.queue.try_lock()
                            && !g.frames.is_empty()
                        {
                            break;
                        }
                    }
                }
                q = lock(&self.me.queue);
                continue;
            }
            q.waiting += 1;
            let (guard, _) = self
                .me
                .ready
                .wait_timeout(q, wake.saturating_duration_since(now))
                .unwrap_or_else(|e| e.into_inner());
            q = guard;
            q.waiting -= 1;
        }
    }

    /// One load of the bus's count of delivered writes when nothing was written since the
    /// last poll found the queue empty (no lock, no clock: the lockstep drive looks at the
    /// real bus once a cycle, and almost always finds nothing), else a read that does not
    /// wait.
    fn poll_frame(&self) -> Result<Option<Received>, BusError> {
        let delivered = &self.bus.shared.delivered;
        if delivered.load(Ordering::Acquire) == self.empty_at.load(Ordering::Relaxed) {
            return Ok(None);
        }
        {
            let q = lock(&self.me.queue);
            if q.frames.is_empty() {
                // Read with the queue locked and empty: a write counted in it is in the
                // queue if it is for this endpoint, and one not yet counted is not to be
                // taken yet.
                self.empty_at
                    .store(delivered.load(Ordering::Acquire), Ordering::Relaxed);
                return Ok(None);
            }
        }
        self.read_frame_deadline(Instant::now())
    }

    fn set_filters(&self, filters: &[CanFilter]) -> Result<(), BusError> {
        lock(&self.me.queue).filters = Some(filters.to_vec());
        Ok(())
    }

    fn open_sibling(&self) -> Result<Box<dyn Bus>, BusError> {
        Ok(Box::new(self.bus.endpoint()))
    }

    fn reader_waker(&self) -> Option<ReaderWaker> {
        let me = Arc::clone(&self.me);
        Some(ReaderWaker::new(move || {
            lock(&me.queue).woken = true;
            me.ready.notify_all();
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bus::wire::{self, Stuffing};
    use crate::frame::CanId;
    use std::time::Duration;

    fn f(id: u16, data: &[u8]) -> CanFrame {
        CanFrame::standard(id, data)
    }

    fn soon() -> Instant {
        Instant::now() + Duration::from_millis(200)
    }

    #[test]
    fn idle_spin_still_delivers_and_still_times_out() {
        let bus = InProcBus::new("spin");
        bus.set_idle_spin(Duration::from_millis(5));
        let (a, b) = (bus.endpoint(), bus.endpoint());
        // Nothing comes: the deadline holds, spinning or not.
        let t0 = Instant::now();
        assert!(
            b.read_frame_deadline(t0 + Duration::from_millis(20))
                .unwrap()
                .is_none()
        );
        assert!(t0.elapsed() >= Duration::from_millis(20));
        // A frame sent while the reader spins is the one it returns.
        let writer = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(1));
            a.write_frame(&f(0x123, &[7])).unwrap();
            a
        });
        let r = b.read_frame_deadline(soon()).unwrap().expect("the frame");
        assert_eq!(r.frame, f(0x123, &[7]));
        drop(writer.join().unwrap());
    }

    #[test]
    fn every_other_endpoint_receives_never_the_sender() {
        let bus = InProcBus::new("test");
        let (a, b, c) = (bus.endpoint(), bus.endpoint(), bus.endpoint());
        a.write_frame(&f(0x123, &[1])).unwrap();
        assert_eq!(
            b.read_frame_deadline(soon()).unwrap().map(|r| r.frame),
            Some(f(0x123, &[1]))
        );
        assert_eq!(
            c.read_frame_deadline(soon()).unwrap().map(|r| r.frame),
            Some(f(0x123, &[1]))
        );
        assert_eq!(a.read_frame_deadline(Instant::now()).unwrap(), None);
    }

    #[test]
    fn filters_select_by_id_and_format() {
        let bus = InProcBus::new("test");
        let (tx, rx) = (bus.endpoint(), bus.endpoint());
        rx.set_filters(&[
            CanFilter::standard(0x181),
            CanFilter::standard_masked(0x700, 0x780),
        ])
        .unwrap();
        for id in [0x181, 0x182, 0x702, 0x77F, 0x080] {
            tx.write_frame(&f(id, &[])).unwrap();
        }
        tx.write_frame(&CanFrame::new(CanId::Extended(0x181), &[]).unwrap())
            .unwrap();
        let mut got = Vec::new();
        while let Some(r) = rx.read_frame_deadline(Instant::now()).unwrap() {
            got.push(r.frame.id());
        }
        assert_eq!(
            got,
            [
                CanId::Standard(0x181),
                CanId::Standard(0x702),
                CanId::Standard(0x77F)
            ]
        );
        rx.set_filters(&[]).unwrap();
        tx.write_frame(&f(0x181, &[])).unwrap();
        assert_eq!(rx.read_frame_deadline(Instant::now()).unwrap(), None);
    }

    /// A writer held up between two endpoints' queues (here by the second queue's lock, as
    /// a preempted thread would be): the first endpoint's reader does not take the frame
    /// until the second has it too, so what one endpoint read, the other has. (A daemon's
    /// bring-up read a drive's answer, and its cycle endpoint, drained for the log and
    /// filtered at once, never got it.)
    #[test]
    fn no_reader_takes_a_frame_before_every_endpoint_has_it() {
        let bus = InProcBus::new("test");
        let (first, second, writer) = (bus.endpoint(), bus.endpoint(), bus.endpoint());
        let held = lock(&second.me.queue);
        let write = std::thread::spawn(move || {
            writer.write_frame(&f(0x581, &[0x4B])).unwrap();
            writer
        });
        // The write is under way: in the first queue, blocked at the second.
        while first.pending() == 0 {
            std::thread::yield_now();
        }
        let t0 = Instant::now();
        let early = first.read_frame_deadline(t0 + Duration::from_millis(20));
        assert_eq!(
            early.unwrap(),
            None,
            "read before the second endpoint had it"
        );
        assert!(
            t0.elapsed() >= Duration::from_millis(20),
            "the deadline held"
        );
        drop(held);
        drop(write.join().unwrap());
        for ep in [&second, &first] {
            let r = ep.read_frame_deadline(Instant::now()).unwrap();
            assert_eq!(r.map(|r| r.frame), Some(f(0x581, &[0x4B])));
        }
    }

    #[test]
    fn a_poll_sees_every_frame_written_since_it_found_nothing() {
        let bus = InProcBus::new("poll");
        let (tx, rx) = (bus.endpoint(), bus.endpoint());
        assert_eq!(rx.poll_frame().unwrap(), None);
        assert_eq!(
            rx.poll_frame().unwrap(),
            None,
            "nothing written: nothing found"
        );
        tx.write_frame(&f(0x181, &[1])).unwrap();
        tx.write_frame(&f(0x281, &[2])).unwrap();
        let got: Vec<_> = std::iter::from_fn(|| rx.poll_frame().unwrap())
            .map(|r| r.frame)
            .collect();
        assert_eq!(got, [f(0x181, &[1]), f(0x281, &[2])]);
        // Its own write and a frame its filters refuse move the count on, and leave it
        // nothing; the next frame for it is found.
        let other = bus.endpoint();
        rx.set_filters(&[CanFilter::standard(0x181)]).unwrap();
        rx.write_frame(&f(0x181, &[3])).unwrap();
        other.write_frame(&f(0x281, &[4])).unwrap();
        assert_eq!(rx.poll_frame().unwrap(), None);
        assert_eq!(
            other.poll_frame().unwrap().map(|r| r.frame),
            Some(f(0x181, &[3]))
        );
        tx.write_frame(&f(0x181, &[5])).unwrap();
        assert_eq!(
            rx.poll_frame().unwrap().map(|r| r.frame),
            Some(f(0x181, &[5]))
        );
        assert_eq!(rx.poll_frame().unwrap(), None);
        // A write under way (in one queue, not yet in another) is not taken by a poll.
        let held = lock(&other.me.queue);
        let write = std::thread::spawn(move || {
            tx.write_frame(&f(0x181, &[6])).unwrap();
            tx
        });
        while rx.pending() == 0 {
            std::thread::yield_now();
        }
        assert_eq!(
            rx.poll_frame().unwrap(),
            None,
            "taken before every endpoint had it"
        );
        drop(held);
        drop(write.join().unwrap());
        assert_eq!(
            rx.poll_frame().unwrap().map(|r| r.frame),
            Some(f(0x181, &[6]))
        );
    }

    #[test]
    fn full_queue_drops_and_counts() {
        let bus = InProcBus::new("test");
        let tx = bus.endpoint();
        let rx = bus.endpoint_with_capacity(2);
        for i in 0..5 {
            tx.write_frame(&f(0x100, &[i])).unwrap();
        }
        assert_eq!((rx.pending(), rx.dropped()), (2, 3));
    }

    #[test]
    fn wire_model_charges_the_frame_length_and_serialises_frames() {
        // 1 Mbit/s worst-case stuffing: an 8-byte frame is 135 us, an empty one 55 us.
        let wire = WireModel {
            bitrate: 1_000_000,
            stuffing: Stuffing::WorstCase,
        };
        let bus = InProcBus::with_wire_model("wire", wire);
        let (tx, rx) = (bus.endpoint(), bus.endpoint());
        let before = Instant::now();
        tx.write_frame(&f(0x181, &[0; 8])).unwrap();
        tx.write_frame(&f(0x080, &[])).unwrap();
        let after = Instant::now();
        let first = rx.read_frame_deadline(soon()).unwrap().unwrap();
        let second = rx.read_frame_deadline(soon()).unwrap().unwrap();
        // Delivery is at the end of the frame: 135 us after the write started the bus.
        assert!(first.timestamp >= before + Duration::from_micros(135));
        assert!(first.timestamp <= after + Duration::from_micros(135));
        // The second frame waits for the first: exactly 55 us after it.
        assert_eq!(
            second.timestamp - first.timestamp,
            Duration::from_micros(55)
        );
        // And a reader cannot see a frame before its last bit is through.
        assert!(Instant::now() >= second.timestamp);
    }

    #[test]
    fn exact_model_is_within_design_bounds_on_the_bus() {
        let bus = InProcBus::with_wire_model("wire", WireModel::one_megabit());
        let (tx, rx) = (bus.endpoint(), bus.endpoint());
        tx.write_frame(&f(0x7FF, &[0; 8])).unwrap();
        tx.write_frame(&f(0x181, &[0xFF; 8])).unwrap();
        let a = rx.read_frame_deadline(soon()).unwrap().unwrap();
        let b = rx.read_frame_deadline(soon()).unwrap().unwrap();
        let us = (b.timestamp - a.timestamp).as_micros() as u32;
        assert_eq!(us, wire::exact_bits(&f(0x181, &[0xFF; 8])));
        assert!((111..=135).contains(&us), "{us}");
    }

    #[test]
    fn deadline_in_the_past_polls() {
        let bus = InProcBus::new("test");
        let rx = bus.endpoint();
        let t = Instant::now();
        assert_eq!(
            rx.read_frame_deadline(t - Duration::from_millis(1))
                .unwrap(),
            None
        );
    }

    #[test]
    fn blocked_reader_wakes_on_write_from_another_thread() {
        let bus = InProcBus::new("test");
        let rx = bus.endpoint();
        let tx = bus.endpoint();
        let h = std::thread::spawn(move || {
            rx.read_frame_deadline(Instant::now() + Duration::from_secs(10))
        });
        // The reader may or may not be waiting yet; either way it must get the frame.
        tx.write_frame(&f(0x123, &[9])).unwrap();
        let got = h.join().unwrap().unwrap().unwrap();
        assert_eq!(got.frame, f(0x123, &[9]));
    }

    #[test]
    fn a_reader_waker_ends_the_wait_before_its_deadline() {
        let bus = InProcBus::new("test");
        let rx = bus.endpoint();
        let waker = rx.reader_waker().unwrap();
        let deadline = Instant::now() + Duration::from_secs(60);
        let h = std::thread::spawn(move || {
            let got = rx.read_frame_deadline(deadline);
            // A frame sent after the wake is there for the next read.
            (got, Instant::now(), rx)
        });
        // Waiting or not yet: either way this read ends (a wake before the wait ends the
        // next one).
        waker.wake();
        let (got, at, rx) = h.join().unwrap();
        assert_eq!(got.unwrap(), None);
        assert!(at < deadline, "the read waited out its deadline");
        // The wake is used up: the next read waits as usual, and frames still arrive.
        assert_eq!(rx.read_frame_deadline(Instant::now()).unwrap(), None);
        bus.endpoint().write_frame(&f(0x80, &[])).unwrap();
        let next = rx.read_frame_deadline(soon()).unwrap();
        assert_eq!(next.map(|r| r.frame), Some(f(0x80, &[])));
    }

    #[test]
    fn dropped_endpoints_are_forgotten() {
        let bus = InProcBus::new("test");
        let tx = bus.endpoint();
        drop(bus.endpoint());
        tx.write_frame(&f(1, &[])).unwrap();
        assert_eq!(lock(&bus.shared.medium).endpoints.len(), 1);
        let sib = tx.open_sibling().unwrap();
        tx.write_frame(&f(2, &[])).unwrap();
        assert_eq!(
            sib.read_frame_deadline(soon()).unwrap().map(|r| r.frame),
            Some(f(2, &[]))
        );
    }
}
