//! The SocketCAN backend: a raw CAN socket on a Linux interface (`vcan0`, `can0`).

use std::io;
use std::os::fd::AsRawFd;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant, SystemTime};

use socketcan::timestamp::{
    SOF_TIMESTAMPING_OPT_CMSG, SOF_TIMESTAMPING_RX_SOFTWARE, SOF_TIMESTAMPING_SOFTWARE,
};
use socketcan::{CanSocket, Socket, SocketOptions};

use super::{Bus, BusError, CanFilter, Received};
use crate::frame::CanFrame;

/// `CAN_EFF_FLAG` of `linux/can.h`: set in a filter's id and mask to match 29-bit frames.
const CAN_EFF_FLAG: u32 = 0x8000_0000;

/// A raw CAN socket bound to one interface.
#[derive(Debug)]
pub struct SocketCanBus {
    iface: String,
    socket: CanSocket,
    /// Error frames read and not yet taken ([`Bus::take_error`]), at most
    /// [`ERROR_BACKLOG`].
    errors: std::sync::Mutex<std::collections::VecDeque<socketcan::CanError>>,
    /// The kernel stamps each received frame as it enters the network stack
    /// (SO_TIMESTAMPING, software receive stamps): a frame's time is when it arrived, not
    /// when a thread got round to reading it.
    kernel_timestamps: bool,
    /// Frames read without the kernel's arrival stamp, and so stamped when read: shared
    /// with the siblings of this socket ([`Bus::open_sibling`]).
    stamped_on_read: StampedOnRead,
}

/// How many frames a socket and its siblings read without the kernel's arrival stamp, and
/// so stamped when they read them. A handle: it goes on counting after the socket has been
/// handed on as a `dyn Bus`.
#[derive(Clone, Debug, Default)]
pub struct StampedOnRead(Arc<AtomicU64>);

impl StampedOnRead {
    /// The count so far.
    pub fn get(&self) -> u64 {
        self.0.load(Ordering::Relaxed)
    }

    fn add_one(&self) {
        self.0.fetch_add(1, Ordering::Relaxed);
    }
}

/// Error frames kept for [`Bus::take_error`]; older ones beyond it are dropped (a bus
/// in trouble can report thousands a second).
const ERROR_BACKLOG: usize = 256;

impl SocketCanBus {
    /// Opens a raw socket on `iface`. A missing interface is an [`BusError::Open`] naming it.
    pub fn open(iface: &str) -> Result<Self, BusError> {
        Self::open_counting(iface, StampedOnRead::default())
    }

    /// [`Self::open`], counting its frames stamped on read in `stamped_on_read`.
    fn open_counting(iface: &str, stamped_on_read: StampedOnRead) -> Result<Self, BusError> {
        let socket = CanSocket::open(iface).map_err(|source| BusError::Open {
            iface: iface.to_owned(),
            source,
        })?;
        // Every class of error frame (linux/can/error.h): bus-off, controller state,
        // protocol, transceiver, ACK, ... decoded by the socketcan crate on read.
        socket
            .set_error_filter_accept_all()
            .map_err(|source| BusError::Open {
                iface: iface.to_owned(),
                source,
            })?;
        // SO_TIMESTAMPING rather than SO_TIMESTAMPNS: a frame that entered the stack before
        // the kernel's stamping was on (the first socket to ask turns it on from a work
        // queue, a little later) comes without a stamp, where SO_TIMESTAMPNS gives it the
        // time it is read, indistinguishable from a real arrival stamp. Where the kernel
        // cannot stamp frames at all, they are stamped when read.
        let kernel_timestamps = socket
            .set_timestamping(
                SOF_TIMESTAMPING_RX_SOFTWARE
                    | SOF_TIMESTAMPING_SOFTWARE
                    | SOF_TIMESTAMPING_OPT_CMSG,
            )
            .is_ok();
        Ok(Self {
            iface: iface.to_owned(),
            socket,
            errors: std::sync::Mutex::new(std::collections::VecDeque::new()),
            kernel_timestamps,
            stamped_on_read,
        })
    }

    /// The count of frames this socket and its siblings read without the kernel's arrival
    /// stamp, which they stamped when they read them: all of them where the kernel cannot
    /// stamp frames, and otherwise those that arrived before the kernel's stamping was on,
    /// in the moments after the first socket of the system asked for it. A handle, to read
    /// after the socket has been handed on.
    pub fn stamped_on_read(&self) -> StampedOnRead {
        self.stamped_on_read.clone()
    }

    /// Waits until a frame can be read, up to `timeout` (microsecond resolution: ppoll).
    fn readable(&self, timeout: Duration) -> io::Result<bool> {
        let mut fd = libc::pollfd {
            fd: self.socket.as_raw_fd(),
            events: libc::POLLIN,
            revents: 0,
        };
        let ts = libc::timespec {
            tv_sec: timeout.as_secs().min(i64::MAX as u64) as libc::time_t,
            tv_nsec: libc::c_long::from(timeout.subsec_nanos() as i32),
        };
        // SAFETY: one valid pollfd and a valid timespec for the duration of the call; no
        // signal mask is changed (null).
        let r = unsafe { libc::ppoll(&mut fd, 1, &ts, std::ptr::null()) };
        match r {
            0 => Ok(false),
            r if r > 0 => Ok(true),
            _ => Err(io::Error::last_os_error()),
        }
    }

    /// Reads the frame that is there, with the instant it arrived.
    fn read_stamped(&self) -> io::Result<(socketcan::CanFrame, Instant)> {
        let (frame, arrived) = if self.kernel_timestamps {
            let (frame, ts) = self.socket.read_frame_with_timestamps()?;
            (frame, ts.sw)
        } else {
            (self.socket.read_frame()?, None)
        };
        // A frame that came without its stamp is stamped now, and counted, never lost.
        Ok((
            frame,
            arrived.map_or_else(
                || {
                    self.stamped_on_read.add_one();
                    Instant::now()
                },
                instant_of,
            ),
        ))
    }

    fn io(&self, op: &'static str, source: io::Error) -> BusError {
        BusError::Io {
            iface: self.iface.clone(),
            op,
            source,
        }
    }
}

/// A kernel receive time (CLOCK_REALTIME) as an instant of the monotonic clock: its age
/// now, taken from now. A time in the future (the wall clock stepped) counts as now.
fn instant_of(at: SystemTime) -> Instant {
    map_to_monotonic(at, || {
        let before = Instant::now();
        let wall = SystemTime::now();
        (before, wall, Instant::now())
    })
}

/// Readings of the two clocks closer than this map one onto the other.
const CLOCK_PAIR_SPREAD: Duration = Duration::from_micros(20);

/// How often a pair of clock readings is taken again when a preemption split it.
const CLOCK_PAIR_TRIES: usize = 3;

/// [`instant_of`] with the clocks read by `read` (a monotonic reading, the wall clock, a
/// monotonic reading). The pair maps the clocks only if nothing ran between its readings:
/// the thread preempted there for 5 ms would put every frame it stamps 5 ms early. So the
/// wall reading is bracketed by two monotonic ones, read again when they are more than
/// [`CLOCK_PAIR_SPREAD`] apart, and the tightest of [`CLOCK_PAIR_TRIES`] is used.
fn map_to_monotonic(
    at: SystemTime,
    mut read: impl FnMut() -> (Instant, SystemTime, Instant),
) -> Instant {
    let mut best: Option<(Duration, Instant, SystemTime)> = None;
    for _ in 0..CLOCK_PAIR_TRIES {
        let (before, wall, after) = read();
        let spread = after.saturating_duration_since(before);
        if best.is_none_or(|(s, ..)| spread < s) {
            best = Some((spread, before + spread / 2, wall));
        }
        if spread <= CLOCK_PAIR_SPREAD {
            break;
        }
    }
    let (_, now, wall) = best.expect("at least one reading");
    wall.duration_since(at)
        .ok()
        .and_then(|age| now.checked_sub(age))
        .unwrap_or(now)
}

impl Bus for SocketCanBus {
    fn name(&self) -> &str {
        &self.iface
    }

    fn write_frame(&self, frame: &CanFrame) -> Result<(), BusError> {
        let sc = socketcan::CanFrame::from(frame);
        loop {
            match self.socket.write_frame(&sc) {
                Ok(()) => return Ok(()),
                Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
                Err(e) if e.raw_os_error() == Some(libc::ENOBUFS) => {
                    return Err(BusError::QueueFull {
                        iface: self.name().to_owned(),
                    });
                }
                Err(e) => return Err(self.io("write", e)),
            }
        }
    }

    fn read_frame_deadline(&self, deadline: Instant) -> Result<Option<Received>, BusError> {
        loop {
            let timeout = deadline.saturating_duration_since(Instant::now());
            match self.readable(timeout) {
                Ok(true) => {}
                Ok(false) => return Ok(None),
                Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
                Err(e) => return Err(self.io("poll", e)),
            }
            match self.read_stamped() {
                Ok((frame, timestamp)) => {
                    if let socketcan::CanFrame::Error(e) = frame {
                        let mut q = self.errors.lock().unwrap_or_else(|p| p.into_inner());
                        if q.len() >= ERROR_BACKLOG {
                            q.pop_front();
                        }
                        q.push_back(e.into_error());
                        continue;
                    }
                    match CanFrame::try_from(&frame) {
                        Ok(frame) => return Ok(Some(Received { frame, timestamp })),
                        Err(_) => continue,
                    }
                }
                Err(e)
                    if matches!(
                        e.kind(),
                        io::ErrorKind::TimedOut | io::ErrorKind::WouldBlock
                    ) =>
                {
                    return Ok(None);
                }
                Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
                Err(e) => return Err(self.io("read", e)),
            }
        }
    }

    fn set_filters(&self, filters: &[CanFilter]) -> Result<(), BusError> {
        let raw: Vec<socketcan::CanFilter> = filters
            .iter()
            .map(|f| {
                let (id, mask) = if f.extended {
                    (f.id | CAN_EFF_FLAG, f.mask | CAN_EFF_FLAG)
                } else {
                    (f.id, f.mask | CAN_EFF_FLAG)
                };
                socketcan::CanFilter::new(id, mask)
            })
            .collect();
        let result = if raw.is_empty() {
            self.socket.set_filter_drop_all()
        } else {
            self.socket.set_filters(&raw)
        };
        result.map_err(|e| self.io("set filters", e))
    }

    fn open_sibling(&self) -> Result<Box<dyn Bus>, BusError> {
        Ok(Box::new(Self::open_counting(
            &self.iface,
            self.stamped_on_read.clone(),
        )?))
    }

    fn take_error(&self) -> Option<socketcan::CanError> {
        self.errors
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .pop_front()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_clock_pair_split_by_a_preemption_is_read_again() {
        // The first pair: the thread was off the CPU for 5 ms between its readings; the
        // second is tight. The frame arrived 1 ms before the wall reading.
        let t0 = Instant::now();
        let w0 = SystemTime::now();
        let mut pairs = vec![
            (
                t0 + Duration::from_millis(10),
                w0 + Duration::from_millis(10),
                t0 + Duration::from_millis(10) + Duration::from_micros(1),
            ),
            (
                t0,
                w0 + Duration::from_millis(5),
                t0 + Duration::from_millis(5),
            ),
        ];
        let at = w0 + Duration::from_millis(9);
        let got = map_to_monotonic(at, || pairs.pop().expect("read at most twice"));
        assert_eq!(pairs.len(), 0, "read again");
        let want = t0 + Duration::from_millis(9);
        let off = got.max(want) - got.min(want);
        assert!(off < Duration::from_micros(2), "off by {off:?}");
    }

    #[test]
    fn a_tight_clock_pair_is_read_once() {
        let t0 = Instant::now();
        let w0 = SystemTime::now();
        let mut reads = 0;
        let got = map_to_monotonic(w0 - Duration::from_millis(3), || {
            reads += 1;
            (t0, w0, t0 + Duration::from_micros(2))
        });
        assert_eq!(reads, 1);
        assert_eq!(
            got,
            t0 + Duration::from_micros(1) - Duration::from_millis(3)
        );
    }

    #[test]
    fn a_missing_interface_is_named_in_the_error() {
        let err = SocketCanBus::open("nosuchcan7").expect_err("no such interface");
        let text = err.to_string();
        assert!(text.contains("nosuchcan7"), "{text}");
        assert!(matches!(err, BusError::Open { .. }));
    }
}
