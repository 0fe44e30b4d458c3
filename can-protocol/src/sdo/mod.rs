//! Service data objects (CiA 301 v4.2, 7.2.4): codecs, abort codes, and sans-IO client
//! and server state machines.

mod abort;
mod client;
mod codec;
mod server;

pub use abort::SdoAbortCode;
pub use client::{ClientStep, SdoClient, SdoError, SdoOp};
pub use codec::{InitiateData, SdoRequest, SdoResponse, Segment};
pub use server::{MAX_SEGMENTED_BYTES, SdoServer, SdoTarget};

#[cfg(test)]
mod tests;
