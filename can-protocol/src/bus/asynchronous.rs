//! An `async` face over any [`Bus`], for tokio code (bring-up, monitoring).
//!
//! A small reader thread blocks on the endpoint and forwards frames into a bounded tokio
//! channel; writes go straight to the endpoint (they do not block). This keeps one
//! implementation for every backend and keeps tokio's timers out of frame reception.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use tokio::sync::mpsc;

use super::{Bus, BusError, CanFilter, Received};
use crate::frame::CanFrame;

/// How often the reader thread checks whether it should stop, on an endpoint without a
/// [`ReaderWaker`](super::ReaderWaker) (a socket). One with a waker is woken by the drop.
const STOP_POLL: Duration = Duration::from_millis(20);
/// Frames buffered between the reader thread and the async side.
const CHANNEL_DEPTH: usize = 1024;

/// An endpoint read with `.await`.
pub struct AsyncBus {
    bus: Arc<dyn Bus>,
    rx: mpsc::Receiver<Result<Received, BusError>>,
    stop: Arc<AtomicBool>,
    reader: Option<JoinHandle<()>>,
    waker: Option<super::ReaderWaker>,
}

impl std::fmt::Debug for AsyncBus {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("AsyncBus")
            .field("bus", &self.bus.name())
            .finish()
    }
}

impl AsyncBus {
    /// Wraps an endpoint; its frames are read by a thread named after the bus.
    pub fn new(bus: Box<dyn Bus>) -> Result<Self, BusError> {
        let bus: Arc<dyn Bus> = Arc::from(bus);
        let (tx, rx) = mpsc::channel(CHANNEL_DEPTH);
        let stop = Arc::new(AtomicBool::new(false));
        let waker = bus.reader_waker();
        let (reader_bus, reader_stop) = (Arc::clone(&bus), Arc::clone(&stop));
        let reader = std::thread::Builder::new()
            .name(format!("{}-rx", bus.name()))
            .spawn(move || {
                while !reader_stop.load(Ordering::Relaxed) {
                    match reader_bus.read_frame_deadline(Instant::now() + STOP_POLL) {
                        Ok(Some(frame)) => {
                            if tx.blocking_send(Ok(frame)).is_err() {
                                return;
                            }
                        }
                        Ok(None) => {}
                        Err(e) => {
                            let _ = tx.blocking_send(Err(e));
                            return;
                        }
                    }
                }
            })
            .map_err(|source| BusError::Io {
                iface: bus.name().to_owned(),
                op: "spawn reader thread",
                source,
            })?;
        Ok(Self {
            bus,
            rx,
            stop,
            reader: Some(reader),
            waker,
        })
    }

    /// The bus name.
    pub fn name(&self) -> &str {
        self.bus.name()
    }

    /// The next frame. An I/O error is returned once; after it, [`BusError::Closed`].
    pub async fn read_frame(&mut self) -> Result<Received, BusError> {
        match self.rx.recv().await {
            Some(r) => r,
            None => Err(BusError::Closed {
                iface: self.bus.name().to_owned(),
            }),
        }
    }

    /// The next frame, or `None` if none arrives within `timeout`.
    pub async fn read_frame_timeout(
        &mut self,
        timeout: Duration,
    ) -> Result<Option<Received>, BusError> {
        match tokio::time::timeout(timeout, self.read_frame()).await {
            Ok(r) => r.map(Some),
            Err(_) => Ok(None),
        }
    }

    /// Sends a frame.
    pub fn write_frame(&self, frame: &CanFrame) -> Result<(), BusError> {
        self.bus.write_frame(frame)
    }

    /// Replaces the acceptance filters.
    pub fn set_filters(&self, filters: &[CanFilter]) -> Result<(), BusError> {
        self.bus.set_filters(filters)
    }

    /// The endpoint underneath, e.g. to open a sibling.
    pub fn bus(&self) -> &Arc<dyn Bus> {
        &self.bus
    }
}

impl Drop for AsyncBus {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        self.rx.close();
        // Without this the drop waits out the reader's poll (a run's end took 20 ms more).
        if let Some(w) = &self.waker {
            w.wake();
        }
        if let Some(h) = self.reader.take() {
            let _ = h.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bus::{InProcBus, ReaderWaker};
    use std::sync::atomic::AtomicU64;
    use std::sync::{Condvar, Mutex};

    /// An endpoint whose reads ignore their deadline and return when woken, or after
    /// 30 s, which they count: a drop that did not wake its reader would wait that long.
    #[derive(Default)]
    struct Wake {
        woken: Mutex<bool>,
        cv: Condvar,
        reads: AtomicU64,
        unwoken_reads: AtomicU64,
    }

    struct WakeOnly(Arc<Wake>);

    impl Bus for WakeOnly {
        fn name(&self) -> &str {
            "wake-only"
        }
        fn write_frame(&self, _: &CanFrame) -> Result<(), BusError> {
            Ok(())
        }
        fn read_frame_deadline(&self, _: Instant) -> Result<Option<Received>, BusError> {
            let s = &*self.0;
            let w = s.woken.lock().unwrap();
            s.reads.fetch_add(1, Ordering::Relaxed);
            s.cv.notify_all();
            let (mut w, timeout) =
                s.cv.wait_timeout_while(w, Duration::from_secs(30), |w| !*w)
                    .unwrap();
            if timeout.timed_out() {
                s.unwoken_reads.fetch_add(1, Ordering::Relaxed);
            }
            *w = false;
            Ok(None)
        }
        fn set_filters(&self, _: &[CanFilter]) -> Result<(), BusError> {
            Ok(())
        }
        fn open_sibling(&self) -> Result<Box<dyn Bus>, BusError> {
            Err(BusError::Closed {
                iface: "wake-only".into(),
            })
        }
        fn reader_waker(&self) -> Option<ReaderWaker> {
            let s = Arc::clone(&self.0);
            Some(ReaderWaker::new(move || {
                *s.woken.lock().unwrap() = true;
                s.cv.notify_all();
            }))
        }
    }

    #[test]
    fn dropping_wakes_the_reader_instead_of_waiting_for_its_poll() {
        let wake = Arc::new(Wake::default());
        let bus = AsyncBus::new(Box::new(WakeOnly(Arc::clone(&wake)))).unwrap();
        // Until the reader is in its read (it holds the lock until it waits on `cv`).
        let mut w = wake.woken.lock().unwrap();
        while wake.reads.load(Ordering::Relaxed) == 0 {
            w = wake.cv.wait(w).unwrap();
        }
        drop(w);
        // The drop joins the reader: quickly if it woke it, after 30 s if not.
        drop(bus);
        assert_eq!(wake.unwoken_reads.load(Ordering::Relaxed), 0);
    }

    #[tokio::test]
    async fn frames_arrive_through_the_async_face() {
        let bus = InProcBus::new("async");
        let tx = bus.endpoint();
        let mut rx = AsyncBus::new(Box::new(bus.endpoint())).unwrap();
        tx.write_frame(&CanFrame::standard(0x701, &[0x7F])).unwrap();
        let got = rx.read_frame().await.unwrap();
        assert_eq!(got.frame, CanFrame::standard(0x701, &[0x7F]));
        assert_eq!(
            rx.read_frame_timeout(Duration::from_millis(10))
                .await
                .unwrap(),
            None
        );
        // Writes from the async side reach the other endpoint.
        rx.write_frame(&CanFrame::standard(0x601, &[0; 8])).unwrap();
        let back = tx
            .read_frame_deadline(Instant::now() + Duration::from_secs(1))
            .unwrap();
        assert_eq!(
            back.map(|r| r.frame.id()),
            Some(crate::CanId::Standard(0x601))
        );
    }
}
