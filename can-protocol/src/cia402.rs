//! CiA 402 drive profile (IEC 61800-7-201 / CiA 402-2): controlword, statusword, the
//! power drive system state machine, modes of operation.
//!
//! The state machine is sans-IO: the drive feeds it controlwords and fault and motion
//! events; it answers with the new state and whether the power stage may produce torque.

use std::fmt;

/// Controlword bits (object 0x6040; CiA 402-2 Table 36).
pub mod cw {
    /// Bit 0: switch on.
    pub const SWITCH_ON: u16 = 1 << 0;
    /// Bit 1: enable voltage.
    pub const ENABLE_VOLTAGE: u16 = 1 << 1;
    /// Bit 2: quick stop (active low: 0 requests a quick stop).
    pub const QUICK_STOP: u16 = 1 << 2;
    /// Bit 3: enable operation.
    pub const ENABLE_OPERATION: u16 = 1 << 3;
    /// Bit 7: fault reset (acts on the rising edge).
    pub const FAULT_RESET: u16 = 1 << 7;
    /// Bit 8: halt.
    pub const HALT: u16 = 1 << 8;
}

/// Statusword bits (object 0x6041; CiA 402-2 Table 38).
pub mod sw {
    /// Bit 0: ready to switch on.
    pub const READY_TO_SWITCH_ON: u16 = 1 << 0;
    /// Bit 1: switched on.
    pub const SWITCHED_ON: u16 = 1 << 1;
    /// Bit 2: operation enabled.
    pub const OPERATION_ENABLED: u16 = 1 << 2;
    /// Bit 3: fault.
    pub const FAULT: u16 = 1 << 3;
    /// Bit 4: voltage enabled.
    pub const VOLTAGE_ENABLED: u16 = 1 << 4;
    /// Bit 5: quick stop (active low: 0 while a quick stop is active).
    pub const QUICK_STOP: u16 = 1 << 5;
    /// Bit 6: switch on disabled.
    pub const SWITCH_ON_DISABLED: u16 = 1 << 6;
    /// Bit 7: warning.
    pub const WARNING: u16 = 1 << 7;
    /// Bit 9: remote (the controlword is processed).
    pub const REMOTE: u16 = 1 << 9;
    /// Bit 10: target reached.
    pub const TARGET_REACHED: u16 = 1 << 10;
    /// Bit 11: internal limit active.
    pub const INTERNAL_LIMIT: u16 = 1 << 11;
}

/// The device control commands a controlword encodes (CiA 402-2 Table 37).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Command {
    /// 0bxxxx_x110: transitions 2, 6, 8.
    Shutdown,
    /// 0bxxxx_0111: transition 3 (also "disable operation", transition 5).
    SwitchOn,
    /// 0bxxxx_1111: transitions 3+4 from ready, 4 from switched on, 16 from quick stop.
    SwitchOnEnableOperation,
    /// 0bxxxx_xx0x: transitions 7, 9, 10, 12.
    DisableVoltage,
    /// 0bxxxx_x01x: transitions 7, 10, 11.
    QuickStop,
    /// 0b1xxx_xxxx rising edge: transition 15.
    FaultReset,
}

impl Command {
    /// The canonical controlword for this command (bits 4-6 and 8-15 zero). For
    /// [`Command::FaultReset`] the master must have sent a word with bit 7 clear first.
    pub fn controlword(self) -> u16 {
        match self {
            Self::Shutdown => 0x0006,
            Self::SwitchOn => 0x0007,
            Self::SwitchOnEnableOperation => 0x000F,
            Self::DisableVoltage => 0x0000,
            Self::QuickStop => 0x0002,
            Self::FaultReset => 0x0080,
        }
    }

    /// Decodes the command of a controlword. `previous` is the last controlword, for the
    /// fault reset edge. Returns `None` for a word that encodes no command (e.g. 0x0004).
    pub fn decode(word: u16, previous: u16) -> Option<Self> {
        let rising_reset = word & cw::FAULT_RESET != 0 && previous & cw::FAULT_RESET == 0;
        if rising_reset {
            return Some(Self::FaultReset);
        }
        // Bit 7 held high is no new reset; the low bits still decide, as on real drives.
        let low = word & 0x000F;
        if low & cw::ENABLE_VOLTAGE == 0 {
            return Some(Self::DisableVoltage);
        }
        if low & cw::QUICK_STOP == 0 {
            return Some(Self::QuickStop);
        }
        match low {
            0b0110 | 0b1110 => Some(Self::Shutdown),
            0b0111 => Some(Self::SwitchOn),
            0b1111 => Some(Self::SwitchOnEnableOperation),
            _ => None,
        }
    }
}

/// The states of the power drive system (CiA 402-2 Figure 12).
#[derive(
    Clone,
    Copy,
    Debug,
    PartialEq,
    Eq,
    Hash,
    serde::Serialize,
    serde::Deserialize,
    schemars::JsonSchema,
)]
pub enum State {
    /// Low-level power on, self test; no communication of commands.
    NotReadyToSwitchOn,
    /// Initialised; high voltage may be applied; no torque.
    SwitchOnDisabled,
    /// High voltage may be applied; no torque.
    ReadyToSwitchOn,
    /// Power stage ready; no torque.
    SwitchedOn,
    /// Torque under the control of the mode of operation.
    OperationEnabled,
    /// Quick stop function executing (or, with option 5-8, halted in it).
    QuickStopActive,
    /// Fault reaction executing.
    FaultReactionActive,
    /// Faulted; no torque.
    Fault,
}

impl State {
    /// The state as a number for plots, in CiA 402's order: 0 not ready to switch on,
    /// 1 switch on disabled, 2 ready to switch on, 3 switched on, 4 operation enabled,
    /// 5 quick stop active, 6 fault reaction active, 7 fault.
    pub fn code(self) -> u8 {
        self as u8
    }

    /// Statusword mask and value identifying the state (CiA 402-2 Table 39).
    pub fn mask_and_value(self) -> (u16, u16) {
        match self {
            Self::NotReadyToSwitchOn => (0x004F, 0x0000),
            Self::SwitchOnDisabled => (0x004F, 0x0040),
            Self::ReadyToSwitchOn => (0x006F, 0x0021),
            Self::SwitchedOn => (0x006F, 0x0023),
            Self::OperationEnabled => (0x006F, 0x0027),
            Self::QuickStopActive => (0x006F, 0x0007),
            Self::FaultReactionActive => (0x004F, 0x000F),
            Self::Fault => (0x004F, 0x0008),
        }
    }

    /// Every state.
    pub const ALL: [State; 8] = [
        Self::NotReadyToSwitchOn,
        Self::SwitchOnDisabled,
        Self::ReadyToSwitchOn,
        Self::SwitchedOn,
        Self::OperationEnabled,
        Self::QuickStopActive,
        Self::FaultReactionActive,
        Self::Fault,
    ];

    /// Decodes the state from a statusword; `None` for a word matching no state.
    pub fn from_statusword(word: u16) -> Option<Self> {
        Self::ALL.into_iter().find(|s| {
            let (mask, value) = s.mask_and_value();
            word & mask == value
        })
    }

    /// The state bits of the statusword (bits 0-3, 5, 6 as Table 39 fixes them; bit 4,
    /// voltage enabled, while the power stage has voltage).
    pub fn statusword_bits(self) -> u16 {
        let (_, value) = self.mask_and_value();
        let voltage = match self {
            Self::SwitchedOn
            | Self::OperationEnabled
            | Self::QuickStopActive
            | Self::FaultReactionActive => sw::VOLTAGE_ENABLED,
            _ => 0,
        };
        value | voltage
    }

    /// True if the power stage produces torque in this state (it does while a quick stop
    /// or fault reaction brakes the motor).
    pub fn torque_enabled(self) -> bool {
        matches!(
            self,
            Self::OperationEnabled | Self::QuickStopActive | Self::FaultReactionActive
        )
    }
}

impl fmt::Display for State {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::NotReadyToSwitchOn => "not ready to switch on",
            Self::SwitchOnDisabled => "switch on disabled",
            Self::ReadyToSwitchOn => "ready to switch on",
            Self::SwitchedOn => "switched on",
            Self::OperationEnabled => "operation enabled",
            Self::QuickStopActive => "quick stop active",
            Self::FaultReactionActive => "fault reaction active",
            Self::Fault => "fault",
        })
    }
}

/// Quick stop option code (object 0x605A; CiA 402-2 Table 47), as far as the state machine
/// cares: after stopping, go to switch on disabled (1-4) or stay in quick stop (5-8).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum QuickStopOption {
    /// 0: disable drive function (coast), then switch on disabled.
    DisableDrive,
    /// 1-4: stop (ramp / limit), then switch on disabled.
    StopThenDisable(i16),
    /// 5-8: stop, then stay in quick stop active.
    StopAndStay(i16),
}

impl QuickStopOption {
    /// From the 0x605A value; `None` for values outside -32768..=8 that CiA 402 reserves
    /// (negative values are manufacturer specific and treated as "stop then disable").
    pub fn from_code(code: i16) -> Option<Self> {
        Some(match code {
            0 => Self::DisableDrive,
            1..=4 => Self::StopThenDisable(code),
            5..=8 => Self::StopAndStay(code),
            c if c < 0 => Self::StopThenDisable(c),
            _ => return None,
        })
    }
}

/// A state change with its CiA 402 transition number.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Transition {
    /// Number 0-16 as in CiA 402-2 Figure 12.
    pub number: u8,
    /// Before.
    pub from: State,
    /// After.
    pub to: State,
}

/// The drive-side power state machine.
#[derive(Clone, Debug)]
pub struct PowerStateMachine {
    state: State,
    last_controlword: u16,
    quick_stop: QuickStopOption,
}

impl Default for PowerStateMachine {
    fn default() -> Self {
        Self::new()
    }
}

impl PowerStateMachine {
    /// A machine in `NotReadyToSwitchOn` (transition 0 done: power applied).
    pub fn new() -> Self {
        Self {
            state: State::NotReadyToSwitchOn,
            last_controlword: 0,
            quick_stop: QuickStopOption::StopThenDisable(2),
        }
    }

    /// The current state.
    pub fn state(&self) -> State {
        self.state
    }

    /// Sets the quick stop option (0x605A).
    pub fn set_quick_stop_option(&mut self, option: QuickStopOption) {
        self.quick_stop = option;
    }

    fn go(&mut self, number: u8, to: State) -> Option<Transition> {
        let from = self.state;
        self.state = to;
        Some(Transition { number, from, to })
    }

    /// Transition 1: self test and initialisation finished.
    pub fn initialised(&mut self) -> Option<Transition> {
        (self.state == State::NotReadyToSwitchOn).then_some(())?;
        self.go(1, State::SwitchOnDisabled)
    }

    /// Applies a controlword. Returns the transition it caused, if any. Transition 3+4 from
    /// ready to switch on with 0x0F is reported as 4 (the machine passes through switched
    /// on, as the standard allows).
    pub fn on_controlword(&mut self, word: u16) -> Option<Transition> {
        let previous = std::mem::replace(&mut self.last_controlword, word);
        let command = Command::decode(word, previous)?;
        use Command::*;
        use State::*;
        match (self.state, command) {
            (SwitchOnDisabled, Shutdown) => self.go(2, ReadyToSwitchOn),
            (ReadyToSwitchOn, SwitchOn) => self.go(3, SwitchedOn),
            (ReadyToSwitchOn, SwitchOnEnableOperation) => {
                self.state = SwitchedOn;
                self.go(4, OperationEnabled).map(|t| Transition {
                    from: ReadyToSwitchOn,
                    ..t
                })
            }
            (SwitchedOn, SwitchOnEnableOperation) => self.go(4, OperationEnabled),
            (OperationEnabled, SwitchOn) => self.go(5, SwitchedOn),
            (SwitchedOn, Shutdown) => self.go(6, ReadyToSwitchOn),
            (ReadyToSwitchOn, QuickStop | DisableVoltage) => self.go(7, SwitchOnDisabled),
            (OperationEnabled, Shutdown) => self.go(8, ReadyToSwitchOn),
            (OperationEnabled, DisableVoltage) => self.go(9, SwitchOnDisabled),
            (SwitchedOn, DisableVoltage | QuickStop) => self.go(10, SwitchOnDisabled),
            (OperationEnabled, QuickStop) => self.go(11, QuickStopActive),
            (QuickStopActive, DisableVoltage) => self.go(12, SwitchOnDisabled),
            (QuickStopActive, SwitchOnEnableOperation)
                if matches!(self.quick_stop, QuickStopOption::StopAndStay(_)) =>
            {
                self.go(16, OperationEnabled)
            }
            (Fault, FaultReset) => self.go(15, SwitchOnDisabled),
            _ => None,
        }
    }

    /// The quick stop ramp (or fault reaction) brought the motor to rest: transition 12
    /// (quick stop options 0-4) or 14 (fault reaction completed).
    pub fn motion_stopped(&mut self) -> Option<Transition> {
        match self.state {
            State::QuickStopActive
                if !matches!(self.quick_stop, QuickStopOption::StopAndStay(_)) =>
            {
                self.go(12, State::SwitchOnDisabled)
            }
            State::FaultReactionActive => self.go(14, State::Fault),
            _ => None,
        }
    }

    /// A fault occurred: transition 13 from any state but the fault states.
    pub fn fault(&mut self) -> Option<Transition> {
        match self.state {
            State::FaultReactionActive | State::Fault => None,
            _ => self.go(13, State::FaultReactionActive),
        }
    }
}

/// Targets the master can bring a drive to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Target {
    /// Switch on disabled (power stage off).
    SwitchOnDisabled,
    /// Ready to switch on.
    ReadyToSwitchOn,
    /// Switched on.
    SwitchedOn,
    /// Operation enabled.
    OperationEnabled,
}

impl Target {
    /// The state this target means.
    pub fn state(self) -> State {
        match self {
            Self::SwitchOnDisabled => State::SwitchOnDisabled,
            Self::ReadyToSwitchOn => State::ReadyToSwitchOn,
            Self::SwitchedOn => State::SwitchedOn,
            Self::OperationEnabled => State::OperationEnabled,
        }
    }
}

/// The master's next step from `current` towards `target`: the command to send, or `None`
/// when the drive is there already or must finish on its own (not ready to switch on,
/// fault reaction active, a quick stop ramp in progress). Each step is one transition of
/// the state machine, so a drive that takes only those (not "switch on + enable operation"
/// from ready to switch on) gets there too. From `Fault` the step is
/// [`Command::FaultReset`]; send a word with bit 7 clear before it for the edge.
pub fn next_command(current: State, target: Target) -> Option<Command> {
    use Command::*;
    use State::*;
    let goal = target.state();
    if current == goal {
        return None;
    }
    Some(match (current, target) {
        (NotReadyToSwitchOn | FaultReactionActive, _) => return None,
        (Fault, _) => FaultReset,
        (_, Target::SwitchOnDisabled) => DisableVoltage,
        (SwitchOnDisabled, _) => Shutdown,
        (ReadyToSwitchOn, Target::SwitchedOn) => SwitchOn,
        // One transition at a time (3, then 4), each confirmed by the caller: CiA 402's
        // 3+4 in one word is not taken by every drive.
        (ReadyToSwitchOn, Target::OperationEnabled) => SwitchOn,
        (SwitchedOn, Target::ReadyToSwitchOn) => Shutdown,
        (SwitchedOn, Target::OperationEnabled) => SwitchOnEnableOperation,
        (OperationEnabled, Target::ReadyToSwitchOn) => Shutdown,
        (OperationEnabled, Target::SwitchedOn) => SwitchOn,
        (QuickStopActive, _) => DisableVoltage,
        _ => return None,
    })
}

/// Modes of operation (object 0x6060 / 0x6061; CiA 402-2 Table 58).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Mode {
    /// 0: no mode.
    NoMode,
    /// 1: profile position.
    ProfilePosition,
    /// 2: velocity.
    Velocity,
    /// 3: profile velocity.
    ProfileVelocity,
    /// 4: profile torque.
    ProfileTorque,
    /// 6: homing.
    Homing,
    /// 7: interpolated position.
    InterpolatedPosition,
    /// 8: cyclic synchronous position.
    CyclicSyncPosition,
    /// 9: cyclic synchronous velocity.
    CyclicSyncVelocity,
    /// 10: cyclic synchronous torque.
    CyclicSyncTorque,
    /// Negative: manufacturer specific.
    Manufacturer(i8),
}

impl Mode {
    /// The 0x6060 value.
    pub fn code(self) -> i8 {
        match self {
            Self::NoMode => 0,
            Self::ProfilePosition => 1,
            Self::Velocity => 2,
            Self::ProfileVelocity => 3,
            Self::ProfileTorque => 4,
            Self::Homing => 6,
            Self::InterpolatedPosition => 7,
            Self::CyclicSyncPosition => 8,
            Self::CyclicSyncVelocity => 9,
            Self::CyclicSyncTorque => 10,
            Self::Manufacturer(c) => c,
        }
    }

    /// The mode of a 0x6060 value; `None` for reserved values (5, 11..=127).
    pub fn from_code(code: i8) -> Option<Self> {
        Some(match code {
            0 => Self::NoMode,
            1 => Self::ProfilePosition,
            2 => Self::Velocity,
            3 => Self::ProfileVelocity,
            4 => Self::ProfileTorque,
            6 => Self::Homing,
            7 => Self::InterpolatedPosition,
            8 => Self::CyclicSyncPosition,
            9 => Self::CyclicSyncVelocity,
            10 => Self::CyclicSyncTorque,
            c if c < 0 => Self::Manufacturer(c),
            _ => return None,
        })
    }

    /// Bit of this mode in 0x6502 supported drive modes (CiA 402-2 Table 60).
    pub fn supported_bit(self) -> Option<u32> {
        Some(
            1 << match self {
                Self::ProfilePosition => 0,
                Self::Velocity => 1,
                Self::ProfileVelocity => 2,
                Self::ProfileTorque => 3,
                Self::Homing => 5,
                Self::InterpolatedPosition => 6,
                Self::CyclicSyncPosition => 7,
                Self::CyclicSyncVelocity => 8,
                Self::CyclicSyncTorque => 9,
                Self::NoMode | Self::Manufacturer(_) => return None,
            },
        )
    }
}

impl fmt::Display for Mode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::NoMode => "no mode",
            Self::ProfilePosition => "profile position",
            Self::Velocity => "velocity",
            Self::ProfileVelocity => "profile velocity",
            Self::ProfileTorque => "profile torque",
            Self::Homing => "homing",
            Self::InterpolatedPosition => "interpolated position",
            Self::CyclicSyncPosition => "cyclic synchronous position",
            Self::CyclicSyncVelocity => "cyclic synchronous velocity",
            Self::CyclicSyncTorque => "cyclic synchronous torque",
            Self::Manufacturer(_) => "manufacturer specific",
        })
    }
}

/// 0x6502 supported drive modes from a list of modes.
pub fn supported_modes(modes: &[Mode]) -> u32 {
    modes
        .iter()
        .filter_map(|m| m.supported_bit())
        .fold(0, |a, b| a | b)
}

/// True if the 0x6502 value says `mode` is supported.
pub fn supports(supported: u32, mode: Mode) -> bool {
    mode.supported_bit().is_some_and(|b| supported & b != 0)
}

/// CiA 402 device type (0x1000) for a servo drive: profile 402 (0x0192) in the low word,
/// "servo drive" (0x0002) in the type field.
pub const DEVICE_TYPE_SERVO: u32 = 0x0002_0192;

/// True if a 0x1000 value says the device implements CiA 402.
pub fn is_cia402_device(device_type: u32) -> bool {
    device_type & 0xFFFF == 0x0192
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn statusword_decoding_per_table_39() {
        // Typical words from drive manuals: 0x0250 switch on disabled (+remote),
        // 0x0231 ready, 0x0233 switched on, 0x0637 operation enabled + target reached,
        // 0x0217 quick stop active, 0x021F fault reaction, 0x0218 fault.
        assert_eq!(
            State::from_statusword(0x0250),
            Some(State::SwitchOnDisabled)
        );
        assert_eq!(State::from_statusword(0x0231), Some(State::ReadyToSwitchOn));
        assert_eq!(State::from_statusword(0x0233), Some(State::SwitchedOn));
        assert_eq!(
            State::from_statusword(0x0637),
            Some(State::OperationEnabled)
        );
        assert_eq!(State::from_statusword(0x0217), Some(State::QuickStopActive));
        assert_eq!(
            State::from_statusword(0x021F),
            Some(State::FaultReactionActive)
        );
        assert_eq!(State::from_statusword(0x0218), Some(State::Fault));
        assert_eq!(
            State::from_statusword(0x0000),
            Some(State::NotReadyToSwitchOn)
        );
        assert_eq!(State::from_statusword(0x0001), None);
        for s in State::ALL {
            assert_eq!(State::from_statusword(s.statusword_bits()), Some(s), "{s}");
        }
    }

    #[test]
    fn controlword_commands_per_table_37() {
        assert_eq!(Command::decode(0x0006, 0), Some(Command::Shutdown));
        assert_eq!(Command::decode(0x000E, 0), Some(Command::Shutdown));
        assert_eq!(Command::decode(0x0007, 0), Some(Command::SwitchOn));
        assert_eq!(
            Command::decode(0x000F, 0),
            Some(Command::SwitchOnEnableOperation)
        );
        assert_eq!(Command::decode(0x0000, 0), Some(Command::DisableVoltage));
        assert_eq!(Command::decode(0x0005, 0), Some(Command::DisableVoltage));
        assert_eq!(Command::decode(0x0002, 0), Some(Command::QuickStop));
        assert_eq!(Command::decode(0x000B, 0), Some(Command::QuickStop));
        assert_eq!(Command::decode(0x0080, 0x0000), Some(Command::FaultReset));
        // No edge: bit 7 held is not another reset; the low bits decide.
        assert_eq!(
            Command::decode(0x0080, 0x0080),
            Some(Command::DisableVoltage)
        );
        assert_eq!(Command::decode(0x0004, 0), Some(Command::DisableVoltage));
        for c in [
            Command::Shutdown,
            Command::SwitchOn,
            Command::SwitchOnEnableOperation,
            Command::DisableVoltage,
            Command::QuickStop,
            Command::FaultReset,
        ] {
            assert_eq!(Command::decode(c.controlword(), 0), Some(c));
        }
    }

    fn at(state: State) -> PowerStateMachine {
        let mut m = PowerStateMachine::new();
        m.initialised();
        let path: &[u16] = match state {
            State::SwitchOnDisabled => &[],
            State::ReadyToSwitchOn => &[0x06],
            State::SwitchedOn => &[0x06, 0x07],
            State::OperationEnabled => &[0x06, 0x07, 0x0F],
            State::QuickStopActive => &[0x06, 0x07, 0x0F, 0x02],
            _ => &[],
        };
        for &w in path {
            m.on_controlword(w);
        }
        if matches!(state, State::FaultReactionActive | State::Fault) {
            m.fault();
            if state == State::Fault {
                m.motion_stopped();
            }
        }
        assert_eq!(m.state(), state);
        m
    }

    #[test]
    fn every_transition_of_figure_12() {
        use State::*;
        let n = |t: Option<Transition>| t.map(|t| (t.number, t.to));
        let mut m = PowerStateMachine::new();
        assert_eq!(n(m.initialised()), Some((1, SwitchOnDisabled)));
        assert_eq!(
            n(at(SwitchOnDisabled).on_controlword(0x06)),
            Some((2, ReadyToSwitchOn))
        );
        assert_eq!(
            n(at(ReadyToSwitchOn).on_controlword(0x07)),
            Some((3, SwitchedOn))
        );
        assert_eq!(
            n(at(SwitchedOn).on_controlword(0x0F)),
            Some((4, OperationEnabled))
        );
        assert_eq!(
            n(at(ReadyToSwitchOn).on_controlword(0x0F)),
            Some((4, OperationEnabled))
        );
        assert_eq!(
            n(at(OperationEnabled).on_controlword(0x07)),
            Some((5, SwitchedOn))
        );
        assert_eq!(
            n(at(SwitchedOn).on_controlword(0x06)),
            Some((6, ReadyToSwitchOn))
        );
        assert_eq!(
            n(at(ReadyToSwitchOn).on_controlword(0x00)),
            Some((7, SwitchOnDisabled))
        );
        assert_eq!(
            n(at(ReadyToSwitchOn).on_controlword(0x02)),
            Some((7, SwitchOnDisabled))
        );
        assert_eq!(
            n(at(OperationEnabled).on_controlword(0x06)),
            Some((8, ReadyToSwitchOn))
        );
        assert_eq!(
            n(at(OperationEnabled).on_controlword(0x00)),
            Some((9, SwitchOnDisabled))
        );
        assert_eq!(
            n(at(SwitchedOn).on_controlword(0x00)),
            Some((10, SwitchOnDisabled))
        );
        assert_eq!(
            n(at(SwitchedOn).on_controlword(0x02)),
            Some((10, SwitchOnDisabled))
        );
        assert_eq!(
            n(at(OperationEnabled).on_controlword(0x02)),
            Some((11, QuickStopActive))
        );
        assert_eq!(
            n(at(QuickStopActive).motion_stopped()),
            Some((12, SwitchOnDisabled))
        );
        assert_eq!(
            n(at(QuickStopActive).on_controlword(0x00)),
            Some((12, SwitchOnDisabled))
        );
        for s in [
            SwitchOnDisabled,
            ReadyToSwitchOn,
            SwitchedOn,
            OperationEnabled,
            QuickStopActive,
        ] {
            assert_eq!(n(at(s).fault()), Some((13, FaultReactionActive)), "{s}");
        }
        assert_eq!(at(Fault).fault(), None);
        assert_eq!(
            n(at(FaultReactionActive).motion_stopped()),
            Some((14, Fault))
        );
        let mut f = at(Fault);
        assert_eq!(n(f.on_controlword(0x80)), Some((15, SwitchOnDisabled)));
        let mut q = at(OperationEnabled);
        q.set_quick_stop_option(QuickStopOption::StopAndStay(6));
        q.on_controlword(0x02);
        assert_eq!(q.motion_stopped(), None);
        assert_eq!(n(q.on_controlword(0x0F)), Some((16, OperationEnabled)));
        // Without option 5-8, enable operation does not leave quick stop.
        assert_eq!(at(QuickStopActive).on_controlword(0x0F), None);
    }

    #[test]
    fn fault_reset_needs_a_rising_edge() {
        let mut f = at(State::Fault);
        f.on_controlword(0x80);
        f.fault();
        f.motion_stopped();
        // Bit 7 still high from before: no edge, no reset.
        assert_eq!(f.on_controlword(0x80), None);
        f.on_controlword(0x00);
        assert!(f.on_controlword(0x80).is_some());
    }

    #[test]
    fn master_helper_reaches_every_target_from_every_state() {
        for start in State::ALL {
            for target in [
                Target::SwitchOnDisabled,
                Target::ReadyToSwitchOn,
                Target::SwitchedOn,
                Target::OperationEnabled,
            ] {
                let mut m = if start == State::NotReadyToSwitchOn {
                    let mut m = PowerStateMachine::new();
                    m.initialised();
                    m
                } else {
                    at(start)
                };
                if m.state() == State::FaultReactionActive {
                    m.motion_stopped();
                }
                for _ in 0..8 {
                    let Some(cmd) = next_command(m.state(), target) else {
                        break;
                    };
                    if cmd == Command::FaultReset {
                        m.on_controlword(0);
                    }
                    m.on_controlword(cmd.controlword());
                    if m.state() == State::QuickStopActive {
                        m.motion_stopped();
                    }
                }
                assert_eq!(m.state(), target.state(), "from {start} to {target:?}");
            }
        }
    }

    /// Every step is a single transition of CiA 402's table, so a drive that takes no
    /// combined one (3+4 from ready to switch on) is walked to every target.
    #[test]
    fn master_helper_takes_one_transition_a_step() {
        // (from, command) -> to, for the transitions of CiA 402-2 Figure 6 one word makes.
        let single = |from: State, cmd: Command| -> Option<State> {
            use Command::*;
            use State::*;
            match (from, cmd) {
                (SwitchOnDisabled, Shutdown) => Some(ReadyToSwitchOn),
                (ReadyToSwitchOn, SwitchOn) => Some(SwitchedOn),
                (SwitchedOn, SwitchOnEnableOperation) => Some(OperationEnabled),
                (OperationEnabled, SwitchOn) => Some(SwitchedOn),
                (SwitchedOn | OperationEnabled, Shutdown) => Some(ReadyToSwitchOn),
                (
                    ReadyToSwitchOn | SwitchedOn | OperationEnabled | QuickStopActive,
                    DisableVoltage,
                ) => Some(SwitchOnDisabled),
                (Fault, FaultReset) => Some(SwitchOnDisabled),
                _ => None,
            }
        };
        let from = [
            State::SwitchOnDisabled,
            State::ReadyToSwitchOn,
            State::SwitchedOn,
            State::OperationEnabled,
            State::QuickStopActive,
            State::Fault,
        ];
        for start in from {
            for target in [
                Target::SwitchOnDisabled,
                Target::ReadyToSwitchOn,
                Target::SwitchedOn,
                Target::OperationEnabled,
            ] {
                let mut state = start;
                let mut steps = 0;
                while let Some(cmd) = next_command(state, target) {
                    state = single(state, cmd).unwrap_or_else(|| {
                        panic!("{start} to {target:?}: {cmd:?} in {state} is no single transition")
                    });
                    steps += 1;
                    assert!(steps <= 4, "{start} to {target:?}: no end");
                }
                assert_eq!(state, target.state(), "from {start} to {target:?}");
            }
        }
    }

    #[test]
    fn modes_and_supported_bits() {
        assert_eq!(Mode::from_code(10), Some(Mode::CyclicSyncTorque));
        assert_eq!(Mode::from_code(5), None);
        assert_eq!(Mode::from_code(-3), Some(Mode::Manufacturer(-3)));
        // CSP + CSV + CST = bits 7, 8, 9 = 0x0380.
        let s = supported_modes(&[
            Mode::CyclicSyncPosition,
            Mode::CyclicSyncVelocity,
            Mode::CyclicSyncTorque,
        ]);
        assert_eq!(s, 0x0380);
        assert!(supports(s, Mode::CyclicSyncTorque));
        assert!(!supports(s, Mode::ProfilePosition));
        assert!(is_cia402_device(DEVICE_TYPE_SERVO));
        assert!(!is_cia402_device(0x0000_0191));
    }

    proptest! {
        #[test]
        fn arbitrary_controlwords_never_panic(words in proptest::collection::vec(any::<u16>(), 0..64), faults in any::<u64>()) {
            let mut m = PowerStateMachine::new();
            m.initialised();
            for (i, w) in words.iter().enumerate() {
                m.on_controlword(*w);
                if faults >> (i % 64) & 1 == 1 { m.fault(); }
                if faults >> ((i + 7) % 64) & 1 == 1 { m.motion_stopped(); }
                let _ = State::from_statusword(*w);
                prop_assert_eq!(State::from_statusword(m.state().statusword_bits()), Some(m.state()));
            }
        }

        #[test]
        fn mode_round_trip(c in any::<i8>()) {
            if let Some(m) = Mode::from_code(c) { prop_assert_eq!(m.code(), c); }
        }
    }
}
