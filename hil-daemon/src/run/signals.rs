//! SIGINT and SIGTERM from the command's start: a signal before a run's supervisor
//! listens stops it before its bring-up, and a sweep starts no run after one.

use super::*;

/// SIGINT and SIGTERM, seen as flags from when the command began ([`watch_signals`]).
pub(super) static SIGNALS: std::sync::OnceLock<[Arc<std::sync::atomic::AtomicBool>; 2]> =
    std::sync::OnceLock::new();

/// Takes SIGINT and SIGTERM from now on, as flags [`signalled`] reads: a Ctrl-C while the
/// config is read and the gains designed, or between a sweep's runs, is not lost (the
/// default action would end the process with its logs unfinished), and a run whose
/// supervisor begins after it stops before its bring-up. A run's supervisor also takes
/// them itself, for its safe stop.
pub fn watch_signals() -> std::io::Result<()> {
    let flags = [0, 1].map(|_| Arc::new(std::sync::atomic::AtomicBool::new(false)));
    for (sig, flag) in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM]
        .into_iter()
        .zip(&flags)
    {
        signal_hook::flag::register(sig, Arc::clone(flag))?;
    }
    let _ = SIGNALS.set(flags);
    Ok(())
}

/// SIGINT (first) or SIGTERM, if either came since [`watch_signals`].
pub fn signalled() -> Option<StopCause> {
    let [int, term] = SIGNALS.get()?;
    let seen = |f: &std::sync::atomic::AtomicBool| f.load(std::sync::atomic::Ordering::Relaxed);
    if seen(int) {
        Some(StopCause::Sigint)
    } else {
        seen(term).then_some(StopCause::Sigterm)
    }
}
