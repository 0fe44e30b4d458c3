//! Why a run ends: one cause, one safe stop.

use serde::Serialize;

/// Why a run ended. Every cause goes through the same safe stop.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum StopCause {
    /// The configured duration was reached: the normal end.
    Duration,
    /// Too many consecutive cycles without feedback.
    NoFeedback,
    /// The drive's heartbeat was lost.
    HeartbeatLost,
    /// The drive sent an EMCY.
    Emcy,
    /// The statusword reported a fault or the drive left operation enabled.
    DriveFault,
    /// |q_M| exceeded its limit.
    PositionLimit,
    /// |qdot_M| exceeded its limit.
    VelocityLimit,
    /// SIGINT.
    Sigint,
    /// SIGTERM.
    Sigterm,
    /// The bus failed (e.g. the interface went down).
    BusError,
    /// The drive rebooted mid-run (its boot-up message, or its heartbeat left
    /// operational): no setpoint goes into it again.
    DriveRebooted,
    /// An NMT command to the drive from someone else (stop, pre-operational, reset).
    ForeignNmt,
    /// SYNCs from a second producer while the daemon produces them.
    SecondSyncProducer,
    /// Another master's setpoint for the drive, which it takes beside the run's: a frame on
    /// the run's RPDO COB-ID, or an SDO write of [`SETPOINT_OBJECTS`](super::SETPOINT_OBJECTS).
    ForeignSetpoint,
    /// The SYNC a realtime follower follows stopped coming every `cycle.period_us`, the
    /// period its gains are for (the median of its last intervals off by more than 10 %):
    /// its producer changed its period, or a second producer joined it.
    SyncPeriod,
    /// The transmit queue stayed full (ENOBUFS) for `limits.max_tx_queue_full` cycles
    /// in a row.
    TxQueueFull,
    /// The CAN controller went bus-off (an error frame said so).
    BusOff,
    /// The controller went error-passive and `bus.stop_on_error_passive` is set.
    ErrorPassive,
    /// An MCAP log could not be written (a full disk, a removed device) and
    /// `logging.on_error` is `stop`.
    LogFailed,
}

impl StopCause {
    /// The name in the run report and the MCAP (`duration`, `position_limit`, ...).
    pub fn name(self) -> &'static str {
        match self {
            Self::Duration => "duration",
            Self::NoFeedback => "no_feedback",
            Self::HeartbeatLost => "heartbeat_lost",
            Self::Emcy => "emcy",
            Self::DriveFault => "drive_fault",
            Self::PositionLimit => "position_limit",
            Self::VelocityLimit => "velocity_limit",
            Self::Sigint => "sigint",
            Self::Sigterm => "sigterm",
            Self::BusError => "bus_error",
            Self::DriveRebooted => "drive_rebooted",
            Self::ForeignNmt => "foreign_nmt",
            Self::SecondSyncProducer => "second_sync_producer",
            Self::ForeignSetpoint => "foreign_setpoint",
            Self::SyncPeriod => "sync_period",
            Self::TxQueueFull => "tx_queue_full",
            Self::BusOff => "bus_off",
            Self::ErrorPassive => "error_passive",
            Self::LogFailed => "log_failed",
        }
    }

    /// The process exit code for this cause: 0 only for the normal end.
    pub fn exit_code(self) -> u8 {
        match self {
            Self::Duration => 0,
            Self::Sigint => 130,
            Self::Sigterm => 143,
            _ => 1,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stop_cause_names_are_the_report_s() {
        for c in [
            StopCause::Duration,
            StopCause::NoFeedback,
            StopCause::HeartbeatLost,
            StopCause::Emcy,
            StopCause::DriveFault,
            StopCause::PositionLimit,
            StopCause::VelocityLimit,
            StopCause::Sigint,
            StopCause::Sigterm,
            StopCause::BusError,
            StopCause::DriveRebooted,
            StopCause::ForeignNmt,
            StopCause::SecondSyncProducer,
            StopCause::ForeignSetpoint,
            StopCause::SyncPeriod,
            StopCause::TxQueueFull,
            StopCause::BusOff,
            StopCause::ErrorPassive,
            StopCause::LogFailed,
        ] {
            assert_eq!(serde_json::to_value(c).unwrap(), c.name());
        }
    }
}
