//! A fault-injecting proxy between two in-process buses: the daemon on one, the drive on
//! the other, and a rule deciding what happens to every frame in between.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use can_protocol::CanFrame;
use can_protocol::bus::{Bus, InProcBus, InProcEndpoint};

/// Where a frame comes from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum From {
    /// Sent by the daemon (master side).
    Master,
    /// Sent by the drive.
    Drive,
}

/// What to do with a frame.
#[derive(Clone, Debug, PartialEq)]
pub enum Verdict {
    /// Pass it on unchanged.
    Forward,
    /// Swallow it.
    Drop,
    /// Pass on this frame instead.
    Replace(CanFrame),
    /// Pass it on, then also these frames, in the same direction.
    ForwardThen(Vec<CanFrame>),
    /// Do not pass it on; answer the sender with this frame.
    Reply(CanFrame),
    /// Pass it on, then put these frames on both sides, as a third node on one real bus
    /// would (both hear it).
    ForwardThenBoth(Vec<CanFrame>),
}

type Rule = Arc<Mutex<dyn FnMut(From, &CanFrame) -> Verdict + Send>>;

/// The running proxy; stops on drop.
pub struct Proxy {
    stop: Arc<AtomicBool>,
    threads: Vec<JoinHandle<()>>,
}

impl Proxy {
    /// Starts forwarding between `master` and `drive` under `rule`.
    pub fn spawn(
        master: &InProcBus,
        drive: &InProcBus,
        rule: impl FnMut(From, &CanFrame) -> Verdict + Send + 'static,
    ) -> Self {
        let rule: Rule = Arc::new(Mutex::new(rule));
        let stop = Arc::new(AtomicBool::new(false));
        let (m, d) = (Arc::new(master.endpoint()), Arc::new(drive.endpoint()));
        let pump = |from: From, src: Arc<InProcEndpoint>, dst: Arc<InProcEndpoint>| {
            let (rule, stop) = (Arc::clone(&rule), Arc::clone(&stop));
            std::thread::spawn(move || {
                while !stop.load(Ordering::Relaxed) {
                    let Ok(Some(r)) =
                        src.read_frame_deadline(Instant::now() + Duration::from_millis(20))
                    else {
                        continue;
                    };
                    let verdict = (rule.lock().unwrap_or_else(|e| e.into_inner()))(from, &r.frame);
                    let _ = match verdict {
                        Verdict::Forward => dst.write_frame(&r.frame),
                        Verdict::Drop => Ok(()),
                        Verdict::Replace(f) => dst.write_frame(&f),
                        Verdict::ForwardThen(more) => {
                            let _ = dst.write_frame(&r.frame);
                            more.iter().try_for_each(|f| dst.write_frame(f))
                        }
                        Verdict::Reply(f) => src.write_frame(&f),
                        Verdict::ForwardThenBoth(more) => {
                            let _ = dst.write_frame(&r.frame);
                            more.iter().try_for_each(|f| {
                                src.write_frame(f)?;
                                dst.write_frame(f)
                            })
                        }
                    };
                }
            })
        };
        let threads = vec![
            pump(From::Master, Arc::clone(&m), Arc::clone(&d)),
            pump(From::Drive, d, m),
        ];
        Self { stop, threads }
    }
}

impl Drop for Proxy {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

/// The value of an SDO download to node 1's controlword (0x6040), if `f` is one: what a
/// rule watches to see the daemon step the drive's CiA 402 state machine.
pub fn controlword_written(f: &CanFrame) -> Option<u16> {
    use can_protocol::sdo::SdoRequest;
    match SdoRequest::decode(f, 0x601) {
        Ok(SdoRequest::InitiateDownload {
            index: 0x6040,
            data,
            ..
        }) => data
            .expedited_bytes()
            .and_then(|b| Some(u16::from_le_bytes(b.get(..2)?.try_into().ok()?))),
        _ => None,
    }
}
