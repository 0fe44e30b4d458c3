//! A log's health: a write error seen by the writer, at once, for the supervisor.

use super::*;

/// Whether a log still writes, shared by its writer thread and whoever supervises it: a
/// write error (a full disk, a removed device) is seen here as soon as the writer meets it.
#[derive(Clone, Debug, Default)]
pub struct LogHealth(Arc<HealthInner>);

#[derive(Debug, Default)]
pub(super) struct HealthInner {
    failed: AtomicBool,
    error: Mutex<Option<String>>,
}

impl LogHealth {
    /// The log has failed (one atomic load: cheap enough for every cycle).
    pub fn failed(&self) -> bool {
        self.0.failed.load(Ordering::Acquire)
    }

    /// What failed, naming the file.
    pub fn error(&self) -> Option<String> {
        self.0.error.lock().ok().and_then(|e| e.clone())
    }

    pub(crate) fn fail(&self, e: &LogError) {
        if let Ok(mut slot) = self.0.error.lock()
            && slot.is_none()
        {
            *slot = Some(e.to_string());
        }
        self.0.failed.store(true, Ordering::Release);
    }
}
