//! The process: CPU time for the run reports, the set-up logging needs, and the one line
//! a binary prints for an error it stops on.

/// Makes a file size limit (`ulimit -f`, systemd's `LimitFSIZE`) a write error (EFBIG),
/// which the logs handle as a failed log, instead of SIGXFSZ, which kills the process
/// (with a drive under torque). Call it first thing in `main`.
pub fn survive_file_size_limit() {
    // SAFETY: setting a signal's disposition to SIG_IGN installs no handler code.
    unsafe { libc::signal(libc::SIGXFSZ, libc::SIG_IGN) };
}

/// CPU time of the calling thread \[s\].
pub fn thread_cpu_s() -> f64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid out-pointer; CLOCK_THREAD_CPUTIME_ID always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

/// CPU time of the whole process so far, every thread, user + system \[s\].
pub fn process_cpu_s() -> f64 {
    // SAFETY: an all-zero rusage is a valid value to overwrite.
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: `ru` is a valid out-pointer; RUSAGE_SELF always exists.
    unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut ru) };
    let tv = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
    tv(ru.ru_utime) + tv(ru.ru_stime)
}

/// An error and its causes as one line, each cause once: most of the project's errors say
/// their cause in their own message (for a caller that prints one line) and also give it
/// as their `source`, so a cause whose text is already in the line is not repeated.
pub fn error_line(e: &(dyn std::error::Error + 'static)) -> String {
    let mut line = e.to_string();
    let mut cause = e.source();
    while let Some(c) = cause {
        let text = c.to_string();
        if !line.contains(&text) {
            line.push_str(": ");
            line.push_str(&text);
        }
        cause = c.source();
    }
    line
}

#[cfg(test)]
mod error_line_tests {
    use super::error_line;

    #[derive(Debug, thiserror::Error)]
    #[error("cannot read f.mcap: {source}")]
    struct Says {
        source: std::io::Error,
    }

    #[derive(Debug, thiserror::Error)]
    #[error("reading the run")]
    struct Wraps {
        #[source]
        inner: Says,
    }

    #[test]
    fn each_cause_is_said_once() {
        let io = || std::io::Error::new(std::io::ErrorKind::NotFound, "no such file");
        assert_eq!(
            error_line(&Says { source: io() }),
            "cannot read f.mcap: no such file"
        );
        assert_eq!(
            error_line(&Wraps {
                inner: Says { source: io() }
            }),
            "reading the run: cannot read f.mcap: no such file"
        );
    }
}
