#![deny(missing_docs)]
//! What `hil-daemon` and `plant-emulator` share: CAN frames, CiA 301 codecs and sans-IO state
//! machines, the CiA 402 drive profile, the object dictionary, and the bus abstraction.
//!
//! Everything except [`bus`] is pure: codecs map between typed messages and [`CanFrame`]s,
//! and state machines take `(input, now)` and return what to send. Only `bus` does I/O.
//!
//! ```
//! use can_protocol::{CanFrame, NodeId, sdo::{SdoClient, SdoServer}, od::{ObjectDictionary, Entry, Value}};
//! use std::time::{Duration, Instant};
//!
//! // A device with one object, and a client reading it: all in memory, no bus.
//! let node = NodeId::new(2).unwrap();
//! let mut od = ObjectDictionary::new();
//! od.insert(0x1000, 0, Entry::constant("device type", Value::U32(0x0002_0192)));
//! let mut server = SdoServer::new(node, Duration::from_millis(100));
//! let mut client = SdoClient::new(node, Duration::from_millis(100));
//! let now = Instant::now();
//!
//! let request = client.upload(0x1000, 0, now).unwrap();
//! assert_eq!(request.to_string(), "602#4000100000000000");
//! let response = server.on_frame(&request, &mut od, now).unwrap();
//! assert_eq!(response.to_string(), "582#4300100092010200");
//! let step = client.on_frame(&response, now).unwrap();
//! assert_eq!(step.done, Some(Ok(vec![0x92, 0x01, 0x02, 0x00])));
//! ```

pub mod bus;
pub mod cia402;
pub mod cob;
pub mod decode;
pub mod drive_config;
pub mod eds;
pub mod emcy;
pub mod frame;
pub mod heartbeat;
pub mod makers;
pub mod nmt;
pub mod od;
pub mod pdo;
pub mod profile;
pub mod sdo;
pub mod sync;
pub mod text;

#[cfg(test)]
mod arbitrary;

pub use cob::NodeId;
pub use decode::DecodeError;
pub use frame::{CanFrame, CanId, FrameError};
