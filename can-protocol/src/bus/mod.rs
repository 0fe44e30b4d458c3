//! The bus abstraction: one endpoint on a CAN bus, with SocketCAN semantics.
//!
//! Every frame written by one endpoint reaches every other endpoint of the same bus whose
//! acceptance filters match, never the writer itself (a raw CAN socket with the default
//! `CAN_RAW_LOOPBACK` on and `CAN_RAW_RECV_OWN_MSGS` off). Backends:
//!
//! - [`SocketCanBus`]: a raw socket on a Linux interface (`vcan0`, `can0`).
//! - [`InProcBus`]: any number of endpoints in one process, with an optional wire-time
//!   model so a virtual bus is never faster than a real one.
//!
//! Reads block with a deadline ([`Bus::read_frame_deadline`]) for the cycle thread;
//! [`AsyncBus`] gives tokio code an `async` face over any backend.

mod asynchronous;
mod inproc;
pub mod interface;
mod socketcan;
pub mod wire;

use std::time::{Duration, Instant};

pub use asynchronous::AsyncBus;
pub use inproc::{InProcBus, InProcEndpoint};
pub use socketcan::{SocketCanBus, StampedOnRead};

use crate::frame::{CanFrame, CanId};

/// A frame as received, with the instant it arrived (for the in-process bus with wire
/// time: the instant its last bit left the wire).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Received {
    /// The frame.
    pub frame: CanFrame,
    /// Arrival time on the monotonic clock.
    pub timestamp: Instant,
}

/// An acceptance filter: a frame passes if `frame_id & mask == id & mask` and its id
/// format matches (SocketCAN `struct can_filter` with the EFF flag in both id and mask).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CanFilter {
    /// Identifier to compare with.
    pub id: u32,
    /// Bits that must match.
    pub mask: u32,
    /// Match 29-bit frames (true) or 11-bit frames (false).
    pub extended: bool,
}

impl CanFilter {
    /// Exactly one 11-bit id.
    pub fn standard(id: u16) -> Self {
        Self::standard_masked(id, 0x7FF)
    }

    /// 11-bit ids matching `id` under `mask`.
    pub fn standard_masked(id: u16, mask: u16) -> Self {
        Self {
            id: u32::from(id),
            mask: u32::from(mask),
            extended: false,
        }
    }

    /// 29-bit ids matching `id` under `mask`.
    pub fn extended_masked(id: u32, mask: u32) -> Self {
        Self {
            id,
            mask,
            extended: true,
        }
    }

    /// True if the frame passes this filter.
    pub fn matches(&self, id: CanId) -> bool {
        id.is_extended() == self.extended && id.raw() & self.mask == self.id & self.mask
    }
}

/// The frames `bus` holds already, oldest first, without waiting (a deadline past): up to
/// the first read that finds none or fails.
pub fn queued(bus: &dyn Bus) -> impl Iterator<Item = Received> + '_ {
    let now = Instant::now();
    std::iter::from_fn(move || bus.read_frame_deadline(now).ok().flatten())
}

/// True if `id` passes any of `filters`; an empty slice receives nothing, and `None`
/// (no filters set) receives everything, as on a fresh raw socket.
pub fn accepts(filters: Option<&[CanFilter]>, id: CanId) -> bool {
    filters.is_none_or(|fs| fs.iter().any(|f| f.matches(id)))
}

/// Why a bus operation failed. Each variant names the interface.
#[derive(Debug, thiserror::Error)]
pub enum BusError {
    /// The interface could not be opened (missing, not a CAN interface, no permission).
    #[error("cannot open CAN interface `{iface}`: {source}{}", open_hint(.iface, .source))]
    Open {
        /// Interface name.
        iface: String,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// A read, write or option call failed (e.g. the interface went down: ENETDOWN).
    #[error("CAN interface `{iface}`: {op} failed: {source}")]
    Io {
        /// Interface name.
        iface: String,
        /// What was attempted.
        op: &'static str,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// The interface's transmit queue is full (ENOBUFS): the frame was not sent. Not a
    /// failed bus: the queue drains as the bus takes frames (raise `txqueuelen` if it
    /// fills at all).
    #[error("CAN interface `{iface}`: transmit queue full (ENOBUFS), frame not sent")]
    QueueFull {
        /// Interface name.
        iface: String,
    },
    /// The bus (or the reader behind an async face) is gone.
    #[error("CAN bus `{iface}` is closed")]
    Closed {
        /// Bus name.
        iface: String,
    },
}

/// What to do about an interface that cannot be opened, where the error says.
pub(crate) fn open_hint(iface: &str, e: &std::io::Error) -> String {
    match e.raw_os_error() {
        Some(libc::ENODEV) if iface.starts_with("vcan") => format!(
            " (no such interface; a virtual one: `ip link add dev {iface} type vcan && ip link set up {iface}`)"
        ),
        Some(libc::ENODEV) => " (no such interface: `ip -details link show` lists them)".into(),
        Some(libc::EAFNOSUPPORT) => {
            " (this kernel has no SocketCAN: `modprobe can_raw`, and `modprobe vcan` for a virtual bus)".into()
        }
        _ => String::new(),
    }
}

impl BusError {
    /// The transmit queue was full: this frame is lost, the bus is not.
    pub fn is_queue_full(&self) -> bool {
        matches!(self, Self::QueueFull { .. })
    }
}

/// One endpoint on a CAN bus. Methods take `&self` so an endpoint can be shared between a
/// reader and a writer thread (as a socket can).
pub trait Bus: Send + Sync {
    /// The interface or bus name, for messages.
    fn name(&self) -> &str;

    /// Sends a frame to every other endpoint.
    fn write_frame(&self, frame: &CanFrame) -> Result<(), BusError>;

    /// [`Bus::write_frame`], and when the frame went out, on the bus's clock: for a real
    /// bus the time the write returned; for a simulated one (lockstep) the instant its last
    /// bit was through, which the answers it brought come after.
    fn send_frame(&self, frame: &CanFrame) -> Result<Instant, BusError> {
        self.write_frame(frame)?;
        Ok(self.now())
    }

    /// Waits until a frame arrives or `deadline` passes (`Ok(None)`). A deadline in the
    /// past polls without blocking.
    fn read_frame_deadline(&self, deadline: Instant) -> Result<Option<Received>, BusError>;

    /// A frame that has arrived, without waiting: [`Bus::read_frame_deadline`] with its
    /// deadline past. A backend may know sooner that nothing has come.
    fn poll_frame(&self) -> Result<Option<Received>, BusError> {
        self.read_frame_deadline(Instant::now())
    }

    /// Replaces the acceptance filters; an empty slice receives nothing.
    fn set_filters(&self, filters: &[CanFilter]) -> Result<(), BusError>;

    /// Opens another endpoint on the same bus (another socket on the same interface).
    fn open_sibling(&self) -> Result<Box<dyn Bus>, BusError>;

    /// The oldest CAN error frame (bus-off, error-passive, lost arbitration, ...) the
    /// controller reported since the last call, decoded by the socketcan crate. Error
    /// frames never come out of [`Bus::read_frame_deadline`]; a reader collects them here
    /// after its reads. Buses without a controller have none.
    fn take_error(&self) -> Option<::socketcan::CanError> {
        None
    }

    /// A handle that ends a wait in this endpoint's [`Bus::read_frame_deadline`] early (it
    /// returns `Ok(None)` as at its deadline), for a thread that stops the reader and
    /// would otherwise wait out the reader's poll. `None` where the endpoint has no such
    /// thing (a socket): its reader sees its deadline.
    fn reader_waker(&self) -> Option<ReaderWaker> {
        None
    }

    /// The bus's clock, which its frames' timestamps are on: the monotonic clock, or for a
    /// simulated bus (lockstep) its virtual time.
    fn now(&self) -> Instant {
        Instant::now()
    }

    /// A simulated bus: its clock on to `t` if it is behind, the bus idle until then (how
    /// a lockstep run waits for its next period); how far its clock was past `t` already
    /// (the bus still busy at `t`), else zero. A real bus's time passes by itself: nothing,
    /// zero.
    fn idle_until(&self, _t: Instant) -> Duration {
        Duration::ZERO
    }
}

/// Ends a reader's wait on one endpoint early: see [`Bus::reader_waker`].
#[derive(Clone)]
pub struct ReaderWaker(std::sync::Arc<dyn Fn() + Send + Sync>);

impl ReaderWaker {
    /// A waker that calls `wake`.
    pub fn new(wake: impl Fn() + Send + Sync + 'static) -> Self {
        Self(std::sync::Arc::new(wake))
    }

    /// Ends the reader's current wait, or its next one if it is not waiting.
    pub fn wake(&self) {
        (self.0)();
    }
}

impl std::fmt::Debug for ReaderWaker {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("ReaderWaker")
    }
}

/// What a CAN error frame means for a run, one class per cause the kernel set.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum ErrorClass {
    /// The controller went bus-off: it sends and receives nothing until restarted.
    BusOff,
    /// Error-passive (receive or transmit error counter at 128 or more).
    ErrorPassive,
    /// Error-warning (a counter at 96 or more).
    ErrorWarning,
    /// Back to error-active.
    ErrorActive,
    /// The controller restarted after bus-off.
    Restarted,
    /// A frame went unacknowledged (no other node on the bus, or the wrong bit rate).
    NoAck,
    /// Arbitration lost (another node sending at the same time: normal in moderation).
    LostArbitration,
    /// A protocol violation (stuffing, form, bit errors) seen by the controller.
    Protocol,
    /// A transceiver fault on CAN-H or CAN-L (wiring, termination).
    Transceiver,
    /// The driver's transmit timeout.
    TxTimeout,
    /// The controller's receive or transmit buffer overflowed.
    Overflow,
    /// A bus error of another kind.
    BusError,
    /// The error counters (reported with the state changes).
    Counters,
    /// Bits this crate's decoder did not know.
    Unknown,
}

impl ErrorClass {
    /// The name in the run report and the MCAP.
    pub fn name(self) -> &'static str {
        match self {
            Self::BusOff => "bus_off",
            Self::ErrorPassive => "error_passive",
            Self::ErrorWarning => "error_warning",
            Self::ErrorActive => "error_active",
            Self::Restarted => "restarted",
            Self::NoAck => "no_ack",
            Self::LostArbitration => "lost_arbitration",
            Self::Protocol => "protocol_violation",
            Self::Transceiver => "transceiver",
            Self::TxTimeout => "tx_timeout",
            Self::Overflow => "controller_overflow",
            Self::BusError => "bus_error",
            Self::Counters => "error_counters",
            Self::Unknown => "unknown",
        }
    }

    /// The classes of every cause of `e`, in the kernel's order (a controller problem can
    /// be several: warning and passive on RX and TX).
    pub fn of(e: &::socketcan::CanError) -> Vec<ErrorClass> {
        use ::socketcan::errors::{ControllerProblems as P, ErrorCause as C};
        let mut out = Vec::new();
        for cause in e.causes() {
            match cause {
                C::BusOff => out.push(Self::BusOff),
                C::Restarted => out.push(Self::Restarted),
                C::NoAck => out.push(Self::NoAck),
                C::LostArbitration(_) => out.push(Self::LostArbitration),
                C::Protocol { .. } => out.push(Self::Protocol),
                C::Transceiver { .. } => out.push(Self::Transceiver),
                C::TransmitTimeout => out.push(Self::TxTimeout),
                C::BusError => out.push(Self::BusError),
                C::Counters { .. } => out.push(Self::Counters),
                C::Controller(p) => {
                    if p.intersects(P::RX_PASSIVE | P::TX_PASSIVE) {
                        out.push(Self::ErrorPassive);
                    }
                    if p.intersects(P::RX_WARNING | P::TX_WARNING) {
                        out.push(Self::ErrorWarning);
                    }
                    if p.contains(P::ACTIVE) {
                        out.push(Self::ErrorActive);
                    }
                    if p.intersects(P::RX_OVERFLOW | P::TX_OVERFLOW) {
                        out.push(Self::Overflow);
                    }
                }
                _ => out.push(Self::Unknown),
            }
        }
        out
    }
}

impl<B: Bus + ?Sized> Bus for Box<B> {
    fn name(&self) -> &str {
        (**self).name()
    }
    fn write_frame(&self, frame: &CanFrame) -> Result<(), BusError> {
        (**self).write_frame(frame)
    }
    fn send_frame(&self, frame: &CanFrame) -> Result<Instant, BusError> {
        (**self).send_frame(frame)
    }
    fn read_frame_deadline(&self, deadline: Instant) -> Result<Option<Received>, BusError> {
        (**self).read_frame_deadline(deadline)
    }
    fn poll_frame(&self) -> Result<Option<Received>, BusError> {
        (**self).poll_frame()
    }
    fn set_filters(&self, filters: &[CanFilter]) -> Result<(), BusError> {
        (**self).set_filters(filters)
    }
    fn open_sibling(&self) -> Result<Box<dyn Bus>, BusError> {
        (**self).open_sibling()
    }
    fn take_error(&self) -> Option<::socketcan::CanError> {
        (**self).take_error()
    }
    fn reader_waker(&self) -> Option<ReaderWaker> {
        (**self).reader_waker()
    }
    fn now(&self) -> Instant {
        (**self).now()
    }
    fn idle_until(&self, t: Instant) -> Duration {
        (**self).idle_until(t)
    }
}

impl<B: Bus + ?Sized> Bus for std::sync::Arc<B> {
    fn name(&self) -> &str {
        (**self).name()
    }
    fn write_frame(&self, frame: &CanFrame) -> Result<(), BusError> {
        (**self).write_frame(frame)
    }
    fn send_frame(&self, frame: &CanFrame) -> Result<Instant, BusError> {
        (**self).send_frame(frame)
    }
    fn read_frame_deadline(&self, deadline: Instant) -> Result<Option<Received>, BusError> {
        (**self).read_frame_deadline(deadline)
    }
    fn poll_frame(&self) -> Result<Option<Received>, BusError> {
        (**self).poll_frame()
    }
    fn set_filters(&self, filters: &[CanFilter]) -> Result<(), BusError> {
        (**self).set_filters(filters)
    }
    fn open_sibling(&self) -> Result<Box<dyn Bus>, BusError> {
        (**self).open_sibling()
    }
    fn take_error(&self) -> Option<::socketcan::CanError> {
        (**self).take_error()
    }
    fn reader_waker(&self) -> Option<ReaderWaker> {
        (**self).reader_waker()
    }
    fn now(&self) -> Instant {
        (**self).now()
    }
    fn idle_until(&self, t: Instant) -> Duration {
        (**self).idle_until(t)
    }
}

#[cfg(test)]
mod error_frame_tests {
    use super::*;
    use ::socketcan::CanErrorFrame;
    use proptest::prelude::*;

    /// Class bits and data bytes of `linux/can/error.h`.
    fn classes(can_id: u32, data: &[u8]) -> Vec<ErrorClass> {
        ErrorClass::of(&CanErrorFrame::new_error(can_id, data).unwrap().into_error())
    }

    #[test]
    fn literal_error_frames_are_classified() {
        // CAN_ERR_BUSOFF.
        assert_eq!(classes(0x040, &[]), vec![ErrorClass::BusOff]);
        // CAN_ERR_CRTL | CAN_ERR_CNT, data[1] = RX_PASSIVE | TX_PASSIVE, counters 130/10.
        let passive = CanErrorFrame::new_error(0x204, &[0, 0x30, 0, 0, 0, 0, 130, 10])
            .unwrap()
            .into_error();
        assert_eq!(
            ErrorClass::of(&passive),
            vec![ErrorClass::ErrorPassive, ErrorClass::Counters]
        );
        assert_eq!(passive.counters(), Some((130, 10)));
        // data[1] = RX_WARNING | TX_WARNING; ACTIVE; RX_OVERFLOW.
        assert_eq!(classes(0x004, &[0, 0x0C]), vec![ErrorClass::ErrorWarning]);
        assert_eq!(classes(0x004, &[0, 0x40]), vec![ErrorClass::ErrorActive]);
        assert_eq!(classes(0x004, &[0, 0x01]), vec![ErrorClass::Overflow]);
        // CAN_ERR_RESTARTED, CAN_ERR_ACK, CAN_ERR_LOSTARB (bit 5), CAN_ERR_TX_TIMEOUT.
        assert_eq!(classes(0x100, &[]), vec![ErrorClass::Restarted]);
        assert_eq!(classes(0x020, &[]), vec![ErrorClass::NoAck]);
        assert_eq!(classes(0x002, &[5]), vec![ErrorClass::LostArbitration]);
        assert_eq!(classes(0x001, &[]), vec![ErrorClass::TxTimeout]);
        // CAN_ERR_PROT (bit stuffing error in the data field), CAN_ERR_TRX (CANH short to
        // ground), CAN_ERR_BUSERROR.
        assert_eq!(
            classes(0x008, &[0, 0, 0x04, 0x0A]),
            vec![ErrorClass::Protocol]
        );
        assert_eq!(
            classes(0x010, &[0, 0, 0, 0, 0x04]),
            vec![ErrorClass::Transceiver]
        );
        assert_eq!(classes(0x080, &[]), vec![ErrorClass::BusError]);
        // Bus-off with the restart in one frame: both.
        assert_eq!(
            classes(0x140, &[]),
            vec![ErrorClass::BusOff, ErrorClass::Restarted]
        );
    }

    #[test]
    fn the_in_process_bus_reports_error_frames_to_every_endpoint() {
        let bus = InProcBus::new("t");
        let (a, b) = (bus.endpoint(), bus.endpoint());
        assert!(a.take_error().is_none());
        bus.report_error(CanErrorFrame::new_error(0x040, &[]).unwrap());
        for ep in [&a, &b] {
            let e = ep.take_error().expect("reported");
            assert_eq!(ErrorClass::of(&e), vec![ErrorClass::BusOff]);
            assert!(ep.take_error().is_none());
        }
        // Boxed, as the daemon holds its endpoints.
        let boxed: Box<dyn Bus> = Box::new(bus.endpoint());
        bus.report_error(CanErrorFrame::new_error(0x020, &[]).unwrap());
        assert!(boxed.take_error().is_some());
    }

    #[test]
    fn an_interface_that_cannot_be_opened_is_said_with_the_fix() {
        // No such interface, whatever this kernel has.
        let e = SocketCanBus::open("vcannosuch9").expect_err("no such interface");
        assert!(
            e.to_string().ends_with(
                "(no such interface; a virtual one: `ip link add dev vcannosuch9 type vcan && ip link set up vcannosuch9`)"
            ),
            "{e}"
        );
        let e = SocketCanBus::open("cannosuch9").expect_err("no such interface");
        assert!(
            e.to_string()
                .ends_with("(no such interface: `ip -details link show` lists them)"),
            "{e}"
        );
        // A kernel without SocketCAN at all.
        let e = BusError::Open {
            iface: "can0".into(),
            source: std::io::Error::from_raw_os_error(libc::EAFNOSUPPORT),
        };
        assert!(e.to_string().contains("`modprobe can_raw`"), "{e}");
    }

    proptest! {
        #[test]
        fn arbitrary_error_frames_never_panic(id in 0u32..0x2000_0000, data in proptest::collection::vec(any::<u8>(), 0..=8)) {
            if let Ok(f) = CanErrorFrame::new_error(id, &data) {
                let e = f.into_error();
                let _ = ErrorClass::of(&e);
                let _ = e.to_string();
            }
        }
    }
}
