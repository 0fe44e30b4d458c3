//! Sans-IO SDO client (CiA 301 v4.2, 7.2.4.3): one transfer at a time, expedited or
//! segmented, upload or download. Time is the caller's: pass `now` in, and call
//! [`SdoClient::poll`] to turn a missing response into a timeout.

use std::fmt;
use std::time::{Duration, Instant};

use super::abort::SdoAbortCode;
use super::codec::{InitiateData, SdoRequest, SdoResponse, Segment};
use crate::cob::{self, NodeId};
use crate::frame::CanFrame;

/// Upload (read from the server) or download (write to it).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SdoOp {
    /// Read.
    Upload,
    /// Write.
    Download,
}

impl fmt::Display for SdoOp {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::Upload => "upload",
            Self::Download => "download",
        })
    }
}

/// Why an SDO transfer failed. Each variant names the object.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum SdoError {
    /// Another transfer is still running on this client.
    #[error("SDO {op} of 0x{index:04X}:{sub:02X} refused: another transfer is in progress")]
    Busy {
        /// Direction.
        op: SdoOp,
        /// Object index.
        index: u16,
        /// Sub-index.
        sub: u8,
    },
    /// The server aborted the transfer.
    #[error("SDO {op} of 0x{index:04X}:{sub:02X} aborted by node {node}: {code}")]
    Aborted {
        /// Direction.
        op: SdoOp,
        /// The server's node id.
        node: NodeId,
        /// Object index.
        index: u16,
        /// Sub-index.
        sub: u8,
        /// The server's abort code.
        code: SdoAbortCode,
    },
    /// The server did not answer in time; the client sent an abort (0x05040000).
    #[error("SDO {op} of 0x{index:04X}:{sub:02X}: node {node} did not answer within {timeout:?}")]
    Timeout {
        /// Direction.
        op: SdoOp,
        /// The server's node id.
        node: NodeId,
        /// Object index.
        index: u16,
        /// Sub-index.
        sub: u8,
        /// The timeout that expired.
        timeout: Duration,
    },
    /// The server answered out of protocol; the client aborted with `code`.
    #[error(
        "SDO {op} of 0x{index:04X}:{sub:02X}: protocol error from node {node}, aborted with {code}"
    )]
    Protocol {
        /// Direction.
        op: SdoOp,
        /// The server's node id.
        node: NodeId,
        /// Object index.
        index: u16,
        /// Sub-index.
        sub: u8,
        /// The abort code the client sent.
        code: SdoAbortCode,
    },
}

impl SdoError {
    /// The abort code involved, if any (the server's or the one the client sent).
    pub fn abort_code(&self) -> Option<SdoAbortCode> {
        match self {
            Self::Aborted { code, .. } | Self::Protocol { code, .. } => Some(*code),
            Self::Timeout { .. } => Some(SdoAbortCode::Timeout),
            Self::Busy { .. } => None,
        }
    }
}

/// What the client wants done after an input: a frame to send, a finished transfer, or both.
#[derive(Clone, Debug, PartialEq, Eq, Default)]
pub struct ClientStep {
    /// Send this frame to the server.
    pub send: Option<CanFrame>,
    /// The transfer ended: the uploaded bytes (empty after a download), or the error.
    pub done: Option<Result<Vec<u8>, SdoError>>,
}

#[derive(Clone, Debug)]
enum Phase {
    /// Waiting for the initiate response.
    Initiate,
    /// Upload: waiting for the segment with this toggle.
    UploadSegment { toggle: bool, size: Option<u32> },
    /// Download: waiting for the response to the segment with this toggle.
    DownloadSegment { toggle: bool, last: bool },
}

#[derive(Clone, Debug)]
struct Transfer {
    op: SdoOp,
    index: u16,
    sub: u8,
    deadline: Instant,
    phase: Phase,
    /// Upload: received bytes. Download: bytes to send.
    data: Vec<u8>,
    /// Download: bytes sent so far.
    sent: usize,
}

/// The client side of one SDO channel (default COB-IDs `0x600+n` / `0x580+n`).
#[derive(Clone, Debug)]
pub struct SdoClient {
    node: NodeId,
    request_cob: u16,
    response_cob: u16,
    timeout: Duration,
    transfer: Option<Transfer>,
    stale: Option<(u16, u8)>,
}

impl SdoClient {
    /// A client for `node`'s default SDO server, with a per-response timeout.
    pub fn new(node: NodeId, timeout: Duration) -> Self {
        Self {
            node,
            request_cob: cob::sdo_rx(node),
            response_cob: cob::sdo_tx(node),
            timeout,
            transfer: None,
            stale: None,
        }
    }

    /// The object (index, sub) of the last answer ignored as another object's since the
    /// last call: a stale one, such as the second answer of a server that was slow to
    /// answer a transfer the client then tried again.
    pub fn take_stale(&mut self) -> Option<(u16, u8)> {
        self.stale.take()
    }

    /// The server's node id.
    pub fn node(&self) -> NodeId {
        self.node
    }

    /// The COB-ID on which responses arrive (for acceptance filters).
    pub fn response_cob_id(&self) -> u16 {
        self.response_cob
    }

    /// True while a transfer is running.
    pub fn is_busy(&self) -> bool {
        self.transfer.is_some()
    }

    /// When the running transfer times out.
    pub fn next_deadline(&self) -> Option<Instant> {
        self.transfer.as_ref().map(|t| t.deadline)
    }

    /// Starts reading `index:sub`; returns the initiate frame to send.
    pub fn upload(&mut self, index: u16, sub: u8, now: Instant) -> Result<CanFrame, SdoError> {
        self.start(SdoOp::Upload, index, sub, Vec::new(), now)?;
        Ok(SdoRequest::InitiateUpload { index, sub }.encode(self.request_cob))
    }

    /// Starts writing `data` to `index:sub`; returns the initiate frame to send.
    /// Up to 4 bytes go expedited, longer data segmented.
    pub fn download(
        &mut self,
        index: u16,
        sub: u8,
        data: &[u8],
        now: Instant,
    ) -> Result<CanFrame, SdoError> {
        let init = InitiateData::expedited(data).unwrap_or(InitiateData::Segmented {
            size: Some(data.len() as u32),
        });
        self.start(SdoOp::Download, index, sub, data.to_vec(), now)?;
        Ok(SdoRequest::InitiateDownload {
            index,
            sub,
            data: init,
        }
        .encode(self.request_cob))
    }

    fn start(
        &mut self,
        op: SdoOp,
        index: u16,
        sub: u8,
        data: Vec<u8>,
        now: Instant,
    ) -> Result<(), SdoError> {
        if self.transfer.is_some() {
            return Err(SdoError::Busy { op, index, sub });
        }
        self.transfer = Some(Transfer {
            op,
            index,
            sub,
            deadline: now + self.timeout,
            phase: Phase::Initiate,
            data,
            sent: 0,
        });
        Ok(())
    }

    /// Abandons the running transfer, returning the abort frame to send (if one was running).
    pub fn cancel(&mut self, code: SdoAbortCode) -> Option<CanFrame> {
        let t = self.transfer.take()?;
        Some(self.abort_frame(&t, code))
    }

    fn abort_frame(&self, t: &Transfer, code: SdoAbortCode) -> CanFrame {
        SdoRequest::Abort {
            index: t.index,
            sub: t.sub,
            code,
        }
        .encode(self.request_cob)
    }

    /// Turns an overdue response into a timeout: abort 0x05040000 and the error.
    pub fn poll(&mut self, now: Instant) -> Option<ClientStep> {
        let t = self.transfer.as_ref()?;
        if now < t.deadline {
            return None;
        }
        let t = self.transfer.take()?;
        Some(ClientStep {
            send: Some(self.abort_frame(&t, SdoAbortCode::Timeout)),
            done: Some(Err(SdoError::Timeout {
                op: t.op,
                node: self.node,
                index: t.index,
                sub: t.sub,
                timeout: self.timeout,
            })),
        })
    }

    /// Handles a frame. Frames that are not a response on this channel, and any frame while
    /// no transfer runs, are ignored (`None`).
    pub fn on_frame(&mut self, frame: &CanFrame, now: Instant) -> Option<ClientStep> {
        let response = SdoResponse::decode(frame, self.response_cob);
        let mut t = self.transfer.take()?;
        let Ok(response) = response else {
            // A malformed frame on our response id: abort (CiA 301 leaves the choice to the
            // client; stacks abort with "command specifier not valid").
            if frame.id() == crate::CanId::Standard(self.response_cob) {
                return Some(self.fail(&t, SdoAbortCode::InvalidCommand));
            }
            self.transfer = Some(t);
            return None;
        };
        // An answer about another object is not this transfer's: a stale one (a slow server
        // answers both a timed-out request and its retry), ignored. An abort without an
        // object (0x0000:00, a server's answer to a request it could not parse) is taken.
        let other = match response {
            SdoResponse::InitiateUpload { index, sub, .. }
            | SdoResponse::InitiateDownload { index, sub } => {
                ((index, sub) != (t.index, t.sub)).then_some((index, sub))
            }
            SdoResponse::Abort { index, sub, .. } => {
                ((index, sub) != (0, 0) && (index, sub) != (t.index, t.sub)).then_some((index, sub))
            }
            _ => None,
        };
        if other.is_some() {
            self.stale = other;
            self.transfer = Some(t);
            return None;
        }
        if let SdoResponse::Abort { code, .. } = response {
            return Some(ClientStep {
                send: None,
                done: Some(Err(SdoError::Aborted {
                    op: t.op,
                    node: self.node,
                    index: t.index,
                    sub: t.sub,
                    code,
                })),
            });
        }
        t.deadline = now + self.timeout;
        let step = match (&t.phase, t.op, response) {
            (Phase::Initiate, SdoOp::Upload, SdoResponse::InitiateUpload { index, sub, data })
                if index == t.index && sub == t.sub =>
            {
                match data {
                    InitiateData::Expedited { .. } => {
                        let bytes = data.expedited_bytes().unwrap_or(&[]).to_vec();
                        return Some(done(Ok(bytes)));
                    }
                    InitiateData::Segmented { size } => {
                        t.phase = Phase::UploadSegment {
                            toggle: false,
                            size,
                        };
                        send(SdoRequest::UploadSegment { toggle: false }.encode(self.request_cob))
                    }
                }
            }
            (
                Phase::UploadSegment { toggle, size },
                SdoOp::Upload,
                SdoResponse::UploadSegment(seg),
            ) => {
                let (toggle, size) = (*toggle, *size);
                if seg.toggle != toggle {
                    return Some(self.fail(&t, SdoAbortCode::ToggleBit));
                }
                t.data.extend_from_slice(seg.data());
                if size.is_some_and(|s| t.data.len() > s as usize) {
                    return Some(self.fail(&t, SdoAbortCode::LengthTooHigh));
                }
                if seg.last {
                    if size.is_some_and(|s| t.data.len() != s as usize) {
                        return Some(self.fail(&t, SdoAbortCode::LengthMismatch));
                    }
                    return Some(done(Ok(std::mem::take(&mut t.data))));
                }
                t.phase = Phase::UploadSegment {
                    toggle: !toggle,
                    size,
                };
                send(SdoRequest::UploadSegment { toggle: !toggle }.encode(self.request_cob))
            }
            (Phase::Initiate, SdoOp::Download, SdoResponse::InitiateDownload { index, sub })
                if index == t.index && sub == t.sub =>
            {
                if t.data.len() <= 4 && !t.data.is_empty() {
                    return Some(done(Ok(Vec::new())));
                }
                self.next_segment(&mut t, false)
            }
            (
                Phase::DownloadSegment { toggle, last },
                SdoOp::Download,
                SdoResponse::DownloadSegment { toggle: echoed },
            ) => {
                let (toggle, last) = (*toggle, *last);
                if echoed != toggle {
                    return Some(self.fail(&t, SdoAbortCode::ToggleBit));
                }
                if last {
                    return Some(done(Ok(Vec::new())));
                }
                self.next_segment(&mut t, !toggle)
            }
            _ => return Some(self.fail(&t, SdoAbortCode::InvalidCommand)),
        };
        self.transfer = Some(t);
        Some(step)
    }

    fn next_segment(&self, t: &mut Transfer, toggle: bool) -> ClientStep {
        let end = (t.sent + 7).min(t.data.len());
        let last = end == t.data.len();
        let seg = Segment::new(toggle, &t.data[t.sent..end], last);
        t.sent = end;
        t.phase = Phase::DownloadSegment { toggle, last };
        send(SdoRequest::DownloadSegment(seg).encode(self.request_cob))
    }

    fn fail(&self, t: &Transfer, code: SdoAbortCode) -> ClientStep {
        ClientStep {
            send: Some(self.abort_frame(t, code)),
            done: Some(Err(SdoError::Protocol {
                op: t.op,
                node: self.node,
                index: t.index,
                sub: t.sub,
                code,
            })),
        }
    }
}

fn send(frame: CanFrame) -> ClientStep {
    ClientStep {
        send: Some(frame),
        done: None,
    }
}

fn done(result: Result<Vec<u8>, SdoError>) -> ClientStep {
    ClientStep {
        send: None,
        done: Some(result),
    }
}
