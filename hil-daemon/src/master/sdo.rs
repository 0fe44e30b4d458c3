//! SDO access for the bring-up: expedited and segmented reads and writes, each checked
//! and read back, asking before each transfer whether to stop.

use super::*;

pub(super) fn name(index: u16) -> &'static str {
    match index {
        0x1000 => "device type",
        0x1001 => "error register",
        0x1003 => "pre-defined error field",
        0x1008 => "manufacturer device name",
        0x1009 => "manufacturer hardware version",
        0x100A => "manufacturer software version",
        0x1018 => "identity object",
        0x6071 => "target torque",
        0x6077 => "torque actual value",
        0x60A9 => "SI unit velocity",
        0x60C2 => "interpolation time period",
        0x1006 => "communication cycle period",
        0x1016 => "consumer heartbeat time",
        0x1017 => "producer heartbeat time",
        0x1400..=0x15FF => "RPDO communication parameter",
        0x1600..=0x17FF => "RPDO mapping",
        0x1800..=0x19FF => "TPDO communication parameter",
        0x1A00..=0x1BFF => "TPDO mapping",
        0x6040 => "controlword",
        0x6041 => "statusword",
        0x6060 => "modes of operation",
        0x6061 => "modes of operation display",
        0x6072 => "max torque",
        0x6076 => "motor rated torque",
        0x6502 => "supported drive modes",
        _ => "object",
    }
}

pub(super) fn object(index: u16, sub: u8) -> String {
    format!("0x{index:04X}:{sub:02X} ({})", name(index))
}

/// Asked before each step of a bring-up: a stop, and its cause, if one was asked for.
pub type StopCheck<'a> = &'a (dyn Fn() -> Option<StopCause> + 'a);

/// The SDO channel to one drive over an async bus endpoint.
pub struct Sdo<'a> {
    pub(super) bus: &'a mut AsyncBus,
    pub(super) client: SdoClient,
    pub(super) retries: u32,
    pub(super) stop: Option<StopCheck<'a>>,
}

impl<'a> Sdo<'a> {
    /// A client for `node` with a per-response timeout, no retry.
    pub fn new(bus: &'a mut AsyncBus, node: NodeId, timeout: Duration) -> Self {
        Self {
            bus,
            client: SdoClient::new(node, timeout),
            retries: 0,
            stop: None,
        }
    }

    /// Asks `stop` before each read and write: one it answers with a cause is not begun
    /// ([`BringUpError::Stopped`]). A transfer under way is finished, so the drive's SDO
    /// server is never left in the middle of one.
    pub fn with_stop(mut self, stop: StopCheck<'a>) -> Self {
        self.stop = Some(stop);
        self
    }

    pub(super) fn check_stop(&self) -> Result<(), BringUpError> {
        match self.stop.and_then(|f| f()) {
            Some(cause) => Err(BringUpError::Stopped(cause)),
            None => Ok(()),
        }
    }

    /// Retries a transfer that timed out this many times (a drive busy after a reset
    /// misses the first answer; ARCHITECTURE.md, Real drives).
    pub fn with_retries(mut self, retries: u32) -> Self {
        self.retries = retries;
        self
    }

    /// Reads an object; `Ok(None)` if the drive has no such object or sub-index, or has
    /// one with no value to give: an entry its maker left without a value (python
    /// canopen's and other stacks' "resource not available", CiA 301's "no data
    /// available") or a write-only one. Those are logged with the abort, and read as
    /// absent: a serial number the drive cannot give refuses no drive.
    pub async fn read_optional(
        &mut self,
        index: u16,
        sub: u8,
    ) -> Result<Option<Vec<u8>>, BringUpError> {
        match self.read(index, sub).await {
            Ok(b) => Ok(Some(b)),
            Err(BringUpError::Sdo {
                source:
                    SdoError::Aborted {
                        code: SdoAbortCode::NoObject | SdoAbortCode::NoSubindex,
                        ..
                    },
                ..
            }) => Ok(None),
            Err(BringUpError::Sdo {
                source:
                    SdoError::Aborted {
                        code:
                            code @ (SdoAbortCode::NoResource
                            | SdoAbortCode::NoData
                            | SdoAbortCode::WriteOnly),
                        ..
                    },
                ..
            }) => {
                tracing::warn!(
                    "node {}: {} has no value to read (aborted {code}): taken as absent",
                    self.client.node(),
                    object(index, sub),
                );
                Ok(None)
            }
            Err(e) => Err(e),
        }
    }

    /// One transfer, retried on timeout: `start` builds its first frame each time.
    async fn request(
        &mut self,
        start: impl Fn(&mut SdoClient) -> Result<can_protocol::CanFrame, SdoError>,
    ) -> Result<Vec<u8>, SdoError> {
        let mut tries = 0;
        loop {
            let first = start(&mut self.client)?;
            match self.transfer_once(first).await {
                Err(SdoError::Timeout { index, sub, .. }) if tries < self.retries => {
                    tries += 1;
                    tracing::warn!(
                        "SDO timeout on {}, retry {tries} of {}",
                        object(index, sub),
                        self.retries
                    );
                }
                r => return r,
            }
        }
    }

    async fn transfer_once(&mut self, first: can_protocol::CanFrame) -> Result<Vec<u8>, SdoError> {
        let _ = self.bus.write_frame(&first);
        loop {
            let wait = self
                .client
                .next_deadline()
                .map_or(Duration::from_millis(10), |d| {
                    d.saturating_duration_since(Instant::now())
                });
            let frame = self.bus.read_frame_timeout(wait).await.ok().flatten();
            let now = Instant::now();
            let step = match frame {
                Some(r) => self.client.on_frame(&r.frame, now),
                None => self.client.poll(now),
            };
            if let Some((index, sub)) = self.client.take_stale() {
                tracing::warn!(
                    "node {}: an answer about {} came in a later transfer (the drive answered a transfer that had timed out, or both tries of it): ignored",
                    self.client.node(),
                    object(index, sub)
                );
            }
            if let Some(step) = step {
                if let Some(f) = step.send {
                    let _ = self.bus.write_frame(&f);
                }
                if let Some(done) = step.done {
                    return done;
                }
            }
        }
    }

    /// Reads an object.
    pub async fn read(&mut self, index: u16, sub: u8) -> Result<Vec<u8>, BringUpError> {
        self.check_stop()?;
        self.request(|c| c.upload(index, sub, Instant::now()))
            .await
            .map_err(|source| BringUpError::Sdo {
                what: "reading",
                object: object(index, sub),
                value: None,
                source,
            })
    }

    /// Reads an object of a fixed size as an unsigned integer.
    pub async fn read_uint(
        &mut self,
        index: u16,
        sub: u8,
        size: usize,
    ) -> Result<u64, BringUpError> {
        let b = self.read(index, sub).await?;
        sized(index, sub, &b, size)
    }

    /// [`Self::read_uint`]; `Ok(None)` if the drive has no such object or sub-index.
    pub async fn read_uint_optional(
        &mut self,
        index: u16,
        sub: u8,
        size: usize,
    ) -> Result<Option<u64>, BringUpError> {
        match self.read_optional(index, sub).await? {
            Some(b) => sized(index, sub, &b, size).map(Some),
            None => Ok(None),
        }
    }

    /// Writes a value and reads it back.
    pub async fn write_checked(
        &mut self,
        index: u16,
        sub: u8,
        value: &Value,
    ) -> Result<(), BringUpError> {
        self.write(index, sub, value).await?;
        let back = self.read(index, sub).await?;
        if back != value.to_bytes() {
            return Err(BringUpError::ReadBack {
                object: object(index, sub),
                wrote: drive_plan::show(value),
                read: format!("{back:02X?}"),
            });
        }
        Ok(())
    }

    /// Writes a value without reading it back (controlword: the drive acts on it).
    pub async fn write(&mut self, index: u16, sub: u8, value: &Value) -> Result<(), BringUpError> {
        self.check_stop()?;
        let bytes = value.to_bytes();
        self.request(|c| c.download(index, sub, &bytes, Instant::now()))
            .await
            .map(|_| ())
            .map_err(|source| BringUpError::Sdo {
                what: "writing",
                object: object(index, sub),
                value: Some(drive_plan::show(value)),
                source,
            })
    }
}

/// `bytes` read from `index:sub` as an unsigned integer of `size` bytes, or the error
/// that names the object and both sizes.
pub(super) fn sized(index: u16, sub: u8, bytes: &[u8], size: usize) -> Result<u64, BringUpError> {
    if bytes.len() != size {
        return Err(BringUpError::Size {
            object: object(index, sub),
            got: bytes.len(),
            expected: size,
        });
    }
    Ok(le_u64(bytes))
}

/// An optional 32-bit value as the reports print it: `0x0000ABCD`, or `absent`.
pub(crate) fn hex(v: Option<u32>) -> String {
    v.map_or_else(|| "absent".to_owned(), |v| format!("0x{v:08X}"))
}

/// The unsigned value of up to 8 little-endian bytes (as an SDO upload returns them).
pub(crate) fn le_u64(bytes: &[u8]) -> u64 {
    let mut x = [0u8; 8];
    let n = bytes.len().min(8);
    x[..n].copy_from_slice(&bytes[..n]);
    u64::from_le_bytes(x)
}
