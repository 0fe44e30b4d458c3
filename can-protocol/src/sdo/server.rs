//! Sans-IO SDO server (CiA 301 v4.2, 7.2.4.3) over anything that implements [`SdoTarget`].

use std::time::{Duration, Instant};

use super::abort::SdoAbortCode;
use super::codec::{InitiateData, SdoRequest, SdoResponse, Segment};
use crate::cob::{self, NodeId};
use crate::frame::CanFrame;

/// The largest segmented download the server buffers; longer ones abort with "out of memory".
pub const MAX_SEGMENTED_BYTES: usize = 64 * 1024;

/// What an SDO server reads from and writes to: normally an object dictionary, possibly
/// wrapped by a device that reacts to writes.
pub trait SdoTarget {
    /// Reads an object's bytes (little endian, as on the wire).
    fn sdo_upload(&mut self, index: u16, sub: u8) -> Result<Vec<u8>, SdoAbortCode>;

    /// Checks, before a segmented download starts, that the object may be written with
    /// `size` bytes. The default accepts everything and leaves the checks to the write.
    fn sdo_download_check(
        &mut self,
        index: u16,
        sub: u8,
        size: Option<u32>,
    ) -> Result<(), SdoAbortCode> {
        let _ = (index, sub, size);
        Ok(())
    }

    /// Writes an object.
    fn sdo_download(&mut self, index: u16, sub: u8, data: &[u8]) -> Result<(), SdoAbortCode>;
}

#[derive(Clone, Debug)]
enum State {
    Idle,
    Uploading {
        index: u16,
        sub: u8,
        data: Vec<u8>,
        offset: usize,
        toggle: bool,
        deadline: Instant,
    },
    Downloading {
        index: u16,
        sub: u8,
        size: Option<u32>,
        data: Vec<u8>,
        toggle: bool,
        deadline: Instant,
    },
}

/// The server side of one SDO channel (default COB-IDs `0x600+n` in, `0x580+n` out).
#[derive(Clone, Debug)]
pub struct SdoServer {
    request_cob: u16,
    response_cob: u16,
    timeout: Duration,
    state: State,
}

impl SdoServer {
    /// The default server of `node`, aborting a segmented transfer idle for `timeout`.
    pub fn new(node: NodeId, timeout: Duration) -> Self {
        Self {
            request_cob: cob::sdo_rx(node),
            response_cob: cob::sdo_tx(node),
            timeout,
            state: State::Idle,
        }
    }

    /// The COB-ID the server listens on.
    pub fn request_cob_id(&self) -> u16 {
        self.request_cob
    }

    /// Drops any transfer in progress (NMT reset communication).
    pub fn reset(&mut self) {
        self.state = State::Idle;
    }

    /// When a segmented transfer in progress times out.
    pub fn next_deadline(&self) -> Option<Instant> {
        match &self.state {
            State::Idle => None,
            State::Uploading { deadline, .. } | State::Downloading { deadline, .. } => {
                Some(*deadline)
            }
        }
    }

    /// Aborts a segmented transfer whose client went silent (0x05040000).
    pub fn poll(&mut self, now: Instant) -> Option<CanFrame> {
        let (index, sub) = match &self.state {
            State::Uploading {
                index,
                sub,
                deadline,
                ..
            }
            | State::Downloading {
                index,
                sub,
                deadline,
                ..
            } if now >= *deadline => (*index, *sub),
            _ => return None,
        };
        self.state = State::Idle;
        Some(self.abort(index, sub, SdoAbortCode::Timeout))
    }

    fn abort(&self, index: u16, sub: u8, code: SdoAbortCode) -> CanFrame {
        SdoResponse::Abort { index, sub, code }.encode(self.response_cob)
    }

    fn respond(&self, r: SdoResponse) -> CanFrame {
        r.encode(self.response_cob)
    }

    /// Handles a frame and returns the response to send, if any. Frames on other ids, and
    /// frames on the request id that are not 8 bytes long, are ignored, as CiA 301 devices do.
    pub fn on_frame(
        &mut self,
        frame: &CanFrame,
        target: &mut dyn SdoTarget,
        now: Instant,
    ) -> Option<CanFrame> {
        if frame.id() != crate::CanId::Standard(self.request_cob)
            || frame.is_remote()
            || frame.dlc() != 8
        {
            return None;
        }
        let mut raw = [0u8; 8];
        raw.copy_from_slice(frame.data());
        let request = match SdoRequest::from_bytes(&raw) {
            Ok(r) => r,
            Err(_) => {
                // Block transfer (ccs 5, 6) and ccs 7 are not supported.
                self.state = State::Idle;
                let index = u16::from_le_bytes([raw[1], raw[2]]);
                return Some(self.abort(index, raw[3], SdoAbortCode::InvalidCommand));
            }
        };
        let deadline = now + self.timeout;
        let state = std::mem::replace(&mut self.state, State::Idle);
        match (state, request) {
            (_, SdoRequest::Abort { .. }) => None,
            (_, SdoRequest::InitiateUpload { index, sub }) => {
                Some(self.initiate_upload(target, index, sub, deadline))
            }
            (
                State::Uploading {
                    index,
                    sub,
                    data,
                    offset,
                    toggle,
                    ..
                },
                SdoRequest::UploadSegment { toggle: requested },
            ) => {
                if requested != toggle {
                    return Some(self.abort(index, sub, SdoAbortCode::ToggleBit));
                }
                let upload = Upload {
                    index,
                    sub,
                    data,
                    offset,
                    toggle,
                };
                Some(self.upload_segment(upload, deadline))
            }
            (_, SdoRequest::InitiateDownload { index, sub, data }) => {
                Some(self.initiate_download(target, index, sub, data, deadline))
            }
            (
                State::Downloading {
                    index,
                    sub,
                    size,
                    data,
                    toggle,
                    ..
                },
                SdoRequest::DownloadSegment(seg),
            ) => {
                let download = Download {
                    index,
                    sub,
                    size,
                    data,
                    toggle,
                };
                Some(self.download_segment(target, download, &seg, deadline))
            }
            // A segment request with no transfer of that kind running.
            (_, SdoRequest::UploadSegment { .. } | SdoRequest::DownloadSegment(_)) => {
                Some(self.abort(0, 0, SdoAbortCode::InvalidCommand))
            }
        }
    }

    /// An upload begins: expedited if the value fits, else the first of its segments.
    fn initiate_upload(
        &mut self,
        target: &mut dyn SdoTarget,
        index: u16,
        sub: u8,
        deadline: Instant,
    ) -> CanFrame {
        let data = match target.sdo_upload(index, sub) {
            Ok(d) => d,
            Err(code) => return self.abort(index, sub, code),
        };
        if let Some(init) = InitiateData::expedited(&data) {
            return self.respond(SdoResponse::InitiateUpload {
                index,
                sub,
                data: init,
            });
        }
        let size = Some(data.len() as u32);
        self.state = State::Uploading {
            index,
            sub,
            data,
            offset: 0,
            toggle: false,
            deadline,
        };
        self.respond(SdoResponse::InitiateUpload {
            index,
            sub,
            data: InitiateData::Segmented { size },
        })
    }

    /// The next segment of a running upload (its toggle checked by the caller).
    fn upload_segment(&mut self, u: Upload, deadline: Instant) -> CanFrame {
        let end = (u.offset + 7).min(u.data.len());
        let last = end == u.data.len();
        let seg = Segment::new(u.toggle, &u.data[u.offset..end], last);
        let frame = self.respond(SdoResponse::UploadSegment(seg));
        if !last {
            self.state = State::Uploading {
                index: u.index,
                sub: u.sub,
                data: u.data,
                offset: end,
                toggle: !u.toggle,
                deadline,
            };
        }
        frame
    }

    /// A download begins: an expedited one is written at once, a segmented one checked
    /// (its size, whether the object takes it) before its segments come.
    fn initiate_download(
        &mut self,
        target: &mut dyn SdoTarget,
        index: u16,
        sub: u8,
        data: InitiateData,
        deadline: Instant,
    ) -> CanFrame {
        match data {
            InitiateData::Expedited { .. } => {
                let bytes = data.expedited_bytes().unwrap_or(&[]);
                match target.sdo_download(index, sub, bytes) {
                    Ok(()) => self.respond(SdoResponse::InitiateDownload { index, sub }),
                    Err(code) => self.abort(index, sub, code),
                }
            }
            InitiateData::Segmented { size } => {
                if size.is_some_and(|s| s as usize > MAX_SEGMENTED_BYTES) {
                    return self.abort(index, sub, SdoAbortCode::OutOfMemory);
                }
                if let Err(code) = target.sdo_download_check(index, sub, size) {
                    return self.abort(index, sub, code);
                }
                self.state = State::Downloading {
                    index,
                    sub,
                    size,
                    data: Vec::with_capacity(size.unwrap_or(0) as usize),
                    toggle: false,
                    deadline,
                };
                self.respond(SdoResponse::InitiateDownload { index, sub })
            }
        }
    }

    /// A segment of a running download: kept, and with the last the value written.
    fn download_segment(
        &mut self,
        target: &mut dyn SdoTarget,
        mut d: Download,
        seg: &Segment,
        deadline: Instant,
    ) -> CanFrame {
        let (index, sub, toggle) = (d.index, d.sub, d.toggle);
        if seg.toggle != toggle {
            return self.abort(index, sub, SdoAbortCode::ToggleBit);
        }
        d.data.extend_from_slice(seg.data());
        if d.size.is_some_and(|s| d.data.len() > s as usize) {
            return self.abort(index, sub, SdoAbortCode::LengthTooHigh);
        }
        if d.data.len() > MAX_SEGMENTED_BYTES {
            return self.abort(index, sub, SdoAbortCode::OutOfMemory);
        }
        if !seg.last {
            self.state = State::Downloading {
                index,
                sub,
                size: d.size,
                data: d.data,
                toggle: !toggle,
                deadline,
            };
            return self.respond(SdoResponse::DownloadSegment { toggle });
        }
        if d.size.is_some_and(|s| d.data.len() < s as usize) {
            return self.abort(index, sub, SdoAbortCode::LengthTooLow);
        }
        match target.sdo_download(index, sub, &d.data) {
            Ok(()) => self.respond(SdoResponse::DownloadSegment { toggle }),
            Err(code) => self.abort(index, sub, code),
        }
    }
}

/// A segmented upload under way.
struct Upload {
    index: u16,
    sub: u8,
    data: Vec<u8>,
    offset: usize,
    toggle: bool,
}

/// A segmented download under way.
struct Download {
    index: u16,
    sub: u8,
    size: Option<u32>,
    data: Vec<u8>,
    toggle: bool,
}
