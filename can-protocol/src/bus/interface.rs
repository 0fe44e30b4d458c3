//! The interface, checked before a run (netlink, through the socketcan crate): it exists and
//! is up; a real CAN controller's bit rate matches the config, its state and restart-ms are
//! reported. A mismatch is an error that prints the `ip link` command that fixes it.

use ::socketcan::CanInterface;
use ::socketcan::Socket;
use ::socketcan::nl::CanState;
use serde::Serialize;

/// What the check found.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct InterfaceReport {
    /// The interface.
    pub name: String,
    /// A real CAN controller (it has bit timing), or virtual (vcan: no bit rate).
    pub virtual_interface: bool,
    /// Its bit rate [bit/s] (real controllers).
    pub bitrate: Option<u32>,
    /// Its error state (`error_active`, `error_warning`, `error_passive`, `bus_off`,
    /// `stopped`, `sleeping`), where the driver reports one.
    pub state: Option<&'static str>,
    /// Its automatic restart after bus-off \[ms\] (0: none).
    pub restart_ms: Option<u32>,
    /// What was not checked, and warnings.
    pub notes: Vec<String>,
}

/// Why the interface cannot be used.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum InterfaceError {
    /// No such interface.
    #[error("CAN interface `{name}` does not exist{hint}")]
    Missing {
        /// The interface.
        name: String,
        /// The fix, as opening a socket on it says (a vcan to make, where to look, a
        /// kernel without SocketCAN), with its leading space.
        hint: String,
    },
    /// Down.
    #[error("CAN interface `{name}` is down: bring it up with `{fix}`")]
    Down {
        /// The interface.
        name: String,
        /// The command that brings it up.
        fix: String,
    },
    /// The wrong bit rate.
    #[error(
        "CAN interface `{name}` runs at {actual} bit/s, the config says bus.bitrate = {expected}: `{fix}`"
    )]
    Bitrate {
        /// The interface.
        name: String,
        /// Its bit rate.
        actual: u32,
        /// The config's.
        expected: u32,
        /// The command that sets it.
        fix: String,
    },
    /// The controller is bus-off or stopped.
    #[error("CAN interface `{name}` is {state}: restart it with `{fix}`")]
    NotRunning {
        /// The interface.
        name: String,
        /// Its state.
        state: &'static str,
        /// The command.
        fix: String,
    },
    /// Netlink failed.
    #[error("CAN interface `{name}`: netlink query failed: {message}")]
    Netlink {
        /// The interface.
        name: String,
        /// What failed.
        message: String,
    },
}

fn state_name(s: CanState) -> &'static str {
    match s {
        CanState::ErrorActive => "error_active",
        CanState::ErrorWarning => "error_warning",
        CanState::ErrorPassive => "error_passive",
        CanState::BusOff => "bus_off",
        CanState::Stopped => "stopped",
        CanState::Sleeping => "sleeping",
    }
}

/// The command that (re)configures a real controller at `bitrate` and brings it up.
pub fn setup_command(name: &str, bitrate: u32) -> String {
    format!(
        "ip link set {name} down && ip link set {name} type can bitrate {bitrate} restart-ms 100 && ip link set {name} up"
    )
}

/// Checks `name` against the expected bit rate.
pub fn check(name: &str, expected_bitrate: u32) -> Result<InterfaceReport, InterfaceError> {
    let iface = CanInterface::open(name).map_err(|_| InterfaceError::Missing {
        name: name.to_owned(),
        // What a socket on it fails with tells which fix applies.
        hint: ::socketcan::CanSocket::open(name)
            .err()
            .map(|e| super::open_hint(name, &e))
            .unwrap_or_default(),
    })?;
    let details = iface.details().map_err(|e| InterfaceError::Netlink {
        name: name.to_owned(),
        message: e.to_string(),
    })?;
    let timing = details.can.bit_timing;
    let virtual_interface = timing.is_none_or(|t| t.bitrate == 0);
    if !details.is_up {
        let fix = if virtual_interface {
            format!("ip link set {name} up")
        } else {
            setup_command(name, expected_bitrate)
        };
        return Err(InterfaceError::Down {
            name: name.to_owned(),
            fix,
        });
    }
    let mut report = InterfaceReport {
        name: name.to_owned(),
        virtual_interface,
        bitrate: None,
        state: details.can.state.map(state_name),
        restart_ms: details.can.restart_ms,
        notes: Vec::new(),
    };
    if virtual_interface {
        report
            .notes
            .push("virtual interface (no bit timing): bit-rate check skipped".into());
        return Ok(report);
    }
    let actual = timing.map_or(0, |t| t.bitrate);
    report.bitrate = Some(actual);
    if actual != expected_bitrate {
        return Err(InterfaceError::Bitrate {
            name: name.to_owned(),
            actual,
            expected: expected_bitrate,
            fix: setup_command(name, expected_bitrate),
        });
    }
    if let Some(state @ ("bus_off" | "stopped")) = report.state {
        return Err(InterfaceError::NotRunning {
            name: name.to_owned(),
            state,
            fix: setup_command(name, expected_bitrate),
        });
    }
    if report.restart_ms == Some(0) {
        report.notes.push(format!(
            "restart-ms is 0: after a bus-off the controller stays off until restarted by hand (`ip link set {name} type can restart-ms 100` restarts it by itself)"
        ));
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_missing_interface_is_named() {
        // With the fix a socket's error gives, whatever this kernel has.
        let e = check("nosuchcan7", 1_000_000).unwrap_err();
        let hint = match ::socketcan::CanSocket::open("nosuchcan7") {
            Err(e) if e.raw_os_error() == Some(libc::EAFNOSUPPORT) => "`modprobe can_raw`",
            _ => "`ip -details link show` lists them",
        };
        assert!(matches!(&e, InterfaceError::Missing { name, .. } if name == "nosuchcan7"));
        assert!(
            e.to_string()
                .starts_with("CAN interface `nosuchcan7` does not exist (")
                && e.to_string().contains(hint),
            "{e}"
        );
        let e = check("vcannosuch7", 1_000_000).unwrap_err().to_string();
        assert!(
            e.contains("`modprobe can_raw`")
                || e.contains("`ip link add dev vcannosuch7 type vcan"),
            "{e}"
        );
        let e = InterfaceError::Bitrate {
            name: "can0".into(),
            actual: 500_000,
            expected: 1_000_000,
            fix: setup_command("can0", 1_000_000),
        };
        assert_eq!(
            e.to_string(),
            "CAN interface `can0` runs at 500000 bit/s, the config says bus.bitrate = 1000000: `ip link set can0 down && ip link set can0 type can bitrate 1000000 restart-ms 100 && ip link set can0 up`"
        );
    }
}
