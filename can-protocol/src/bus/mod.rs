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
mod socketcan;
pub mod wire;

use std::time::Instant;

pub use asynchronous::AsyncBus;
pub use inproc::{InProcBus, InProcEndpoint};
pub use socketcan::SocketCanBus;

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

/// True if `id` passes any of `filters`; an empty slice receives nothing, and `None`
/// (no filters set) receives everything, as on a fresh raw socket.
pub fn accepts(filters: Option<&[CanFilter]>, id: CanId) -> bool {
    filters.is_none_or(|fs| fs.iter().any(|f| f.matches(id)))
}

/// Why a bus operation failed. Each variant names the interface.
#[derive(Debug, thiserror::Error)]
pub enum BusError {
    /// The interface could not be opened (missing, not a CAN interface, no permission).
    #[error("cannot open CAN interface `{iface}`: {source}")]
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

    /// Waits until a frame arrives or `deadline` passes (`Ok(None)`). A deadline in the
    /// past polls without blocking.
    fn read_frame_deadline(&self, deadline: Instant) -> Result<Option<Received>, BusError>;

    /// Replaces the acceptance filters; an empty slice receives nothing.
    fn set_filters(&self, filters: &[CanFilter]) -> Result<(), BusError>;

    /// Opens another endpoint on the same bus (another socket on the same interface).
    fn open_sibling(&self) -> Result<Box<dyn Bus>, BusError>;
}

impl<B: Bus + ?Sized> Bus for Box<B> {
    fn name(&self) -> &str {
        (**self).name()
    }
    fn write_frame(&self, frame: &CanFrame) -> Result<(), BusError> {
        (**self).write_frame(frame)
    }
    fn read_frame_deadline(&self, deadline: Instant) -> Result<Option<Received>, BusError> {
        (**self).read_frame_deadline(deadline)
    }
    fn set_filters(&self, filters: &[CanFilter]) -> Result<(), BusError> {
        (**self).set_filters(filters)
    }
    fn open_sibling(&self) -> Result<Box<dyn Bus>, BusError> {
        (**self).open_sibling()
    }
}

impl<B: Bus + ?Sized> Bus for std::sync::Arc<B> {
    fn name(&self) -> &str {
        (**self).name()
    }
    fn write_frame(&self, frame: &CanFrame) -> Result<(), BusError> {
        (**self).write_frame(frame)
    }
    fn read_frame_deadline(&self, deadline: Instant) -> Result<Option<Received>, BusError> {
        (**self).read_frame_deadline(deadline)
    }
    fn set_filters(&self, filters: &[CanFilter]) -> Result<(), BusError> {
        (**self).set_filters(filters)
    }
    fn open_sibling(&self) -> Result<Box<dyn Bus>, BusError> {
        (**self).open_sibling()
    }
}
