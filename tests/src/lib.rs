//! Helpers for the cross-crate suite: which CAN interface to use, and can-utils processes.
//!
//! The vcan0 tests are `#[ignore]`d in a plain `cargo test`: they need a kernel with CAN.
//! `tests/run.sh` runs them with `--ignored` where vcan exists, natively or inside a
//! throwaway VM (see `tests/vm/`), and fails loudly where it cannot.

pub mod proxy;

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::Duration;

/// A binary of this workspace, next to the test executable (`target/<profile>/NAME`).
/// `tests/run.sh` builds them before the suite runs.
pub fn bin_path(name: &str) -> std::path::PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    let dir = exe
        .parent()
        .and_then(|deps| deps.parent())
        .expect("target/<profile>/deps");
    let path = dir.join(name);
    assert!(
        path.exists(),
        "{} is not built: run `cargo build --workspace --bins` (tests/run.sh does)",
        path.display()
    );
    path
}

/// A fresh empty directory for one test's files.
pub fn scratch_dir(test: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("hil-{test}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("create scratch dir");
    dir
}

/// The interface the vcan suite uses: `$HIL_VCAN_IFACE`, default `vcan0`.
pub fn vcan_iface() -> String {
    std::env::var("HIL_VCAN_IFACE").unwrap_or_else(|_| "vcan0".to_owned())
}

/// Runs a can-utils command to completion and fails the test with its stderr if it fails.
pub fn run_tool(program: &str, args: &[&str]) {
    let out = Command::new(program)
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("cannot run `{program}` (install can-utils): {e}"));
    assert!(
        out.status.success(),
        "`{program} {}` failed: {}",
        args.join(" "),
        String::from_utf8_lossy(&out.stderr)
    );
}

/// A child process whose stdout lines arrive on a channel; killed on drop.
pub struct LineProcess {
    child: Child,
    lines: mpsc::Receiver<String>,
}

impl LineProcess {
    /// Spawns `program args` with line-buffered stdout (through `stdbuf -oL`).
    pub fn spawn(program: &str, args: &[&str]) -> Self {
        let mut child = Command::new("stdbuf")
            .arg("-oL")
            .arg(program)
            .args(args)
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start `{program}`: {e}"));
        let stdout = child.stdout.take().expect("piped stdout");
        let (tx, lines) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines() {
                let Ok(line) = line else { return };
                if tx.send(line).is_err() {
                    return;
                }
            }
        });
        Self { child, lines }
    }

    /// The process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Waits for the process to exit (after a signal), up to the drop.
    pub fn wait(&mut self) -> Option<std::process::ExitStatus> {
        self.child.wait().ok()
    }

    /// The next line, or `None` after `timeout`.
    pub fn next_line(&self, timeout: Duration) -> Option<String> {
        self.lines.recv_timeout(timeout).ok()
    }
}

impl Drop for LineProcess {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
