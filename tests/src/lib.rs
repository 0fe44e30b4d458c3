//! Helpers for the cross-crate suite: which CAN interface to use, and can-utils processes.
//!
//! The vcan0 tests are `#[ignore]`d in a plain `cargo test`: they need a kernel with CAN.
//! `tests/run.sh` runs them with `--ignored` where vcan exists, natively or inside a
//! throwaway VM (see `tests/vm/`), and fails loudly where it cannot.

pub mod proxy;

use std::io::{BufRead, BufReader, Read};
use std::path::Path;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use serde_json::Value;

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

/// `configs/NAME` of this repository.
pub fn repo_config(name: &str) -> String {
    format!("{}/../configs/{name}", env!("CARGO_MANIFEST_DIR"))
}

/// `configs/NAME` with `extra` TOML appended (a table the config does not have), written
/// into `dir` as NAME: a test's own slack or keys, never the repository's defaults.
pub fn config_with(dir: &Path, name: &str, extra: &str) -> std::path::PathBuf {
    let text = std::fs::read_to_string(repo_config(name)).expect("config");
    let path = dir.join(name);
    std::fs::write(&path, format!("{text}\n{extra}\n")).expect("write config");
    path
}

/// Runs `hil-daemon ARGS...` to its end.
pub fn hil_daemon<S: AsRef<std::ffi::OsStr>>(args: &[S]) -> std::process::Output {
    Command::new(bin_path("hil-daemon"))
        .args(args)
        .output()
        .expect("run hil-daemon")
}

/// `hil-daemon run --json --config CONFIG --mcap MCAP EXTRA...` to its end: its output.
pub fn daemon_run(config: &Path, mcap: &Path, extra: &[&str]) -> std::process::Output {
    let mut args: Vec<&std::ffi::OsStr> = ["run", "--json", "--config"]
        .iter()
        .map(std::ffi::OsStr::new)
        .collect();
    args.extend([config.as_os_str(), "--mcap".as_ref(), mcap.as_os_str()]);
    args.extend(extra.iter().map(std::ffi::OsStr::new));
    hil_daemon(&args)
}

/// A command's stdout as JSON; a panic naming its stderr if it printed none.
pub fn json_of(out: &std::process::Output) -> Value {
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "no JSON ({e}); stderr: {}",
            String::from_utf8_lossy(&out.stderr)
        )
    })
}

/// [`json_of`] a command that must have succeeded.
pub fn json_ok(out: &std::process::Output) -> Value {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    json_of(out)
}

/// A test's scratch directory, fresh and empty, removed when the test is done with it,
/// unless it failed: a failing test's files stay for whoever looks into it. What every
/// scenario of the suite begins and ends with.
pub struct Scratch {
    path: std::path::PathBuf,
}

impl Scratch {
    /// A fresh empty directory named for `test`.
    pub fn new(test: &str) -> Self {
        Self {
            path: scratch_dir(test),
        }
    }
}

impl std::ops::Deref for Scratch {
    type Target = Path;

    fn deref(&self) -> &Path {
        &self.path
    }
}

impl AsRef<Path> for Scratch {
    fn as_ref(&self) -> &Path {
        &self.path
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        if !std::thread::panicking() {
            let _ = std::fs::remove_dir_all(&self.path);
        }
    }
}

/// A fresh empty directory for one test's files.
fn scratch_dir(test: &str) -> std::path::PathBuf {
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

/// A child process whose stdout lines arrive on a channel, and whose stderr is echoed and
/// kept; killed on drop.
pub struct LineProcess {
    child: Child,
    lines: mpsc::Receiver<String>,
    stderr: Option<std::thread::JoinHandle<String>>,
}

impl LineProcess {
    /// Spawns `program args` with line-buffered stdout (through `stdbuf -oL`).
    pub fn spawn(program: &str, args: &[&str]) -> Self {
        let mut child = Command::new("stdbuf")
            .arg("-oL")
            .arg(program)
            .args(args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start `{program}`: {e}"));
        let stdout = child.stdout.take().expect("piped stdout");
        let err = child.stderr.take().expect("piped stderr");
        let stderr = std::thread::spawn(move || {
            let mut kept = String::new();
            for line in BufReader::new(err).lines() {
                let Ok(line) = line else { break };
                eprintln!("{line}");
                kept.push_str(&line);
                kept.push('\n');
            }
            kept
        });
        let (tx, lines) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines() {
                let Ok(line) = line else { return };
                if tx.send(line).is_err() {
                    return;
                }
            }
        });
        Self {
            child,
            lines,
            stderr: Some(stderr),
        }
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

    /// Everything it wrote to stderr, once it has exited.
    pub fn stderr(&mut self) -> String {
        self.stderr
            .take()
            .and_then(|h| h.join().ok())
            .unwrap_or_default()
    }
}

impl Drop for LineProcess {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The interpreter that has python canopen (and python-can): `HIL_PYTHON` (tests/run.sh
/// resolves it on the host, where a version manager's shim may not work in the VM), else
/// `python3`.
pub fn python() -> String {
    std::env::var("HIL_PYTHON").unwrap_or_else(|_| "python3".into())
}

/// Starts `plant-emulator --config CONFIG --iface <suite's> --mcap MCAP EXTRA...`.
pub fn emulator(config: &str, mcap: &Path, extra: &[&str]) -> LineProcess {
    let iface = vcan_iface();
    let mut args = vec![
        "--config",
        config,
        "--iface",
        &iface,
        "--mcap",
        mcap.to_str().expect("utf-8 path"),
    ];
    args.extend_from_slice(extra);
    LineProcess::spawn(bin_path("plant-emulator").to_str().expect("utf-8"), &args)
}

/// Ends an emulator with SIGTERM and asserts it finished cleanly (its MCAP is complete);
/// what it wrote to stderr (its summary is the last line).
pub fn stop_emulator(mut emu: LineProcess) -> String {
    run_tool("kill", &["-TERM", &emu.pid().to_string()]);
    // stdbuf execs the emulator, so this is its exit: the MCAP is finished after it.
    assert!(
        emu.wait().is_some_and(|s| s.success()),
        "the emulator ends cleanly on SIGTERM"
    );
    emu.stderr()
}

/// A `hil-daemon run --iface <suite's> --json` process: its stderr lines on a channel
/// (and echoed), its stdout (the JSON summary) collected at the end.
pub struct Daemon {
    child: Child,
    lines: mpsc::Receiver<String>,
    stdout: Option<std::thread::JoinHandle<String>>,
}

impl Daemon {
    /// Starts `hil-daemon run --config CONFIG --iface <suite's> --json --mcap MCAP EXTRA...`.
    pub fn spawn(config: &str, mcap: &Path, extra: &[&str]) -> Self {
        let iface = vcan_iface();
        let mut child = Command::new(bin_path("hil-daemon"))
            .args([
                "run", "--config", config, "--iface", &iface, "--json", "--mcap",
            ])
            .arg(mcap)
            .args(extra)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("start hil-daemon");
        let err = child.stderr.take().expect("stderr");
        let mut out = child.stdout.take().expect("stdout");
        let (tx, lines) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(err).lines().map_while(Result::ok) {
                eprintln!("daemon: {line}");
                let _ = tx.send(line);
            }
        });
        let stdout = std::thread::spawn(move || {
            let mut s = String::new();
            let _ = out.read_to_string(&mut s);
            s
        });
        Self {
            child,
            lines,
            stdout: Some(stdout),
        }
    }

    /// The process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Waits for the process to exit (after a signal), without its summary.
    pub fn wait(&mut self) {
        let _ = self.child.wait();
    }

    /// Waits for a stderr line containing `needle`.
    pub fn wait_for(&self, needle: &str) {
        let end = Instant::now() + Duration::from_secs(60);
        while Instant::now() < end {
            if let Ok(l) = self.lines.recv_timeout(Duration::from_millis(200))
                && l.contains(needle)
            {
                return;
            }
        }
        panic!("the daemon never said `{needle}`");
    }

    /// Waits for the exit; its status and JSON summary.
    pub fn finish(mut self) -> (ExitStatus, Value) {
        let status = self.child.wait().expect("wait");
        let out = self
            .stdout
            .take()
            .map(|h| h.join().expect("stdout reader"))
            .unwrap_or_default();
        (
            status,
            serde_json::from_str(&out).unwrap_or_else(|e| panic!("no JSON summary ({e}): {out}")),
        )
    }
}

/// A test that fails mid-run must not leave its daemon on the bus: its heartbeats and
/// SDOs would reach every later test of the suite (they did once, after a timeout).
impl Drop for Daemon {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// `hil-daemon analyze DAEMON [EMULATOR] --json`, parsed.
pub fn analyze(daemon: &Path, emulator: Option<&Path>) -> Value {
    let mut cmd = Command::new(bin_path("hil-daemon"));
    cmd.arg("analyze").arg(daemon);
    if let Some(e) = emulator {
        cmd.arg(e);
    }
    let out = cmd.arg("--json").output().expect("run hil-daemon analyze");
    assert!(
        out.status.success(),
        "analyze failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("analyze JSON")
}

/// Runs this workspace's `program args`; asserts it fails, its stderr names `needle`, and
/// it left no file at `output`.
pub fn refused(program: &str, args: &[&str], needle: &str, output: &Path) {
    let out = Command::new(bin_path(program))
        .args(args)
        .output()
        .expect("run the binary");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{program} {args:?} succeeded: {err}");
    assert!(
        err.contains(needle),
        "{program} {args:?}: the error does not name `{needle}`: {err}"
    );
    assert!(
        !output.exists(),
        "{program} {args:?} left {}",
        output.display()
    );
}

/// A DCF made of the maker's EDS `eds`: each `(section, value)` sets that entry's
/// `ParameterValue` (`("6076", "512871")`, `("3001sub5", "107746")`), as the maker's tool
/// saves a commissioned drive's. Panics on a section the file does not have.
pub fn dcf_of(eds: &str, values: &[(&str, &str)]) -> String {
    let newline = if eds.contains("\r\n") { "\r\n" } else { "\n" };
    let mut text = eds.to_owned();
    for (section, value) in values {
        let header = format!("[{section}]{newline}");
        let at = text
            .find(&header)
            .unwrap_or_else(|| panic!("no [{section}] in the EDS"))
            + header.len();
        text.insert_str(at, &format!("ParameterValue={value}{newline}"));
    }
    text
}

/// `tests/fixtures/eds/NAME`, as text.
pub fn fixture_eds(name: &str) -> String {
    std::fs::read_to_string(format!(
        "{}/fixtures/eds/{name}",
        env!("CARGO_MANIFEST_DIR")
    ))
    .expect("fixture EDS")
}

/// A run's JSON report stopped for `cause` (its `stop_cause`); the report in the failure.
#[track_caller]
pub fn assert_stop(report: &Value, cause: &str) {
    assert_eq!(report["stop_cause"], cause, "{report}");
}
