//! Allocations by the cycle thread once its first cycle with the drive's feedback is done
//! (the line saying the drive is under control is its last allocation), up to its stop: the
//! cycle path allocates nothing in steady state, and this counts it. The binary's
//! global allocator calls [`note_allocation`]; without it (the library in
//! tests, a sweep) nothing is counted and the report says `null`.

use std::cell::Cell;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

thread_local! {
    static WATCHED: Cell<bool> = const { Cell::new(false) };
}
static COUNTING: AtomicBool = AtomicBool::new(false);
static COUNT: AtomicU64 = AtomicU64::new(0);

/// The global allocator counts (call once, at start).
pub fn enable() {
    COUNTING.store(true, Ordering::Relaxed);
}

/// Called by the global allocator on every allocation; allocates nothing itself.
pub fn note_allocation() {
    if WATCHED.with(Cell::get) {
        COUNT.fetch_add(1, Ordering::Relaxed);
    }
}

pub(super) fn watch(on: bool) {
    WATCHED.with(|w| w.set(on));
}

/// Allocations counted so far, if the allocator counts.
pub fn count() -> Option<u64> {
    COUNTING
        .load(Ordering::Relaxed)
        .then(|| COUNT.load(Ordering::Relaxed))
}
