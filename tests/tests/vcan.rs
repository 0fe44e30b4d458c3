//! The vcan0 suite: everything that needs a real kernel CAN interface.
//!
//! Run by `tests/run.sh` (natively where vcan exists, otherwise inside a VM). Every test is
//! ignored in a plain `cargo test`, which has no CAN interface to use.

use std::time::Duration;

use can_protocol::CanFrame;
use can_protocol::bus::Bus;
use hil_tests::{LineProcess, vcan_iface};

#[path = "vcan/bad_input.rs"]
mod bad_input;
#[path = "vcan/bench_bus.rs"]
mod bench_bus;
#[path = "vcan/emulator.rs"]
mod emulator;
#[path = "vcan/faults.rs"]
mod faults;
#[path = "vcan/foreign_stack.rs"]
mod foreign_stack;
#[path = "vcan/foundation.rs"]
mod foundation;
#[path = "vcan/paper.rs"]
mod paper;
#[path = "vcan/real_drives.rs"]
mod real_drives;

/// Starts `candump -L` on the suite's interface and waits until it is listening: a probe
/// frame (`7FF#01`) is repeated through `tx` until candump prints it.
pub fn candump(tx: &dyn Bus) -> LineProcess {
    let iface = vcan_iface();
    let dump = LineProcess::spawn("candump", &["-L", &iface]);
    let probe = CanFrame::standard(0x7FF, &[0x01]);
    for _ in 0..500 {
        tx.write_frame(&probe).expect("write");
        if dump.next_line(Duration::from_millis(20)).is_some() {
            return dump;
        }
    }
    panic!("candump never printed the probe frame");
}
