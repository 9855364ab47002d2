//! The CiA 402 power drive system state machine: controlword in, statusword out.
//!
//! Transition numbers follow CiA 402-2 (IEC 61800-7-201) figure "state machine":
//! 0/1 start-up, 2..=12 and 16 by controlword, 13/14 fault and fault reaction, 15 fault
//! reset on the rising edge of controlword bit 7.
//!
//! The simulated drive has no speed loop, so a "stop" cannot ramp: in quick stop active
//! and fault reaction active the voltage command is forced to zero (short-circuit braking
//! of the PMLSM) for [`StateMachineConfig::stop_hold_ns`], then the state machine moves on
//! (quick stop option code 2 → switch on disabled; fault reaction → fault).
//!
//! ```
//! use can_bridge::cia402::{PowerState, PowerStateMachine, StateMachineConfig};
//! let mut sm = PowerStateMachine::new(StateMachineConfig::default());
//! sm.poll(0); // transition 1: not ready to switch on -> switch on disabled
//! for cw in [0x06, 0x07, 0x0F] {
//!     sm.on_controlword(cw, 0);
//! }
//! assert_eq!(sm.state(), PowerState::OperationEnabled);
//! assert_eq!(sm.statusword() & 0x6F, 0x27);
//! ```

use core::fmt;

/// The states of the CiA 402 power state machine.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PowerState {
    /// Initialising; low-level power may be applied.
    NotReadyToSwitchOn,
    /// Initialised; high voltage may be applied, drive function disabled.
    SwitchOnDisabled,
    /// Waiting for "switch on".
    ReadyToSwitchOn,
    /// High voltage applied, drive function disabled.
    SwitchedOn,
    /// Drive function enabled: commands reach the motor.
    OperationEnabled,
    /// Quick stop: output forced to zero.
    QuickStopActive,
    /// A fault occurred; the fault reaction (zero output) runs.
    FaultReactionActive,
    /// Fault; waits for a fault reset.
    Fault,
}

impl PowerState {
    /// Statusword bits 0..=6 for the state (CiA 402 table "state coding"); bit 4 (voltage
    /// enabled) is set in the states where the simulated DC link is on.
    pub const fn statusword_bits(self) -> u16 {
        match self {
            Self::NotReadyToSwitchOn => 0x0000,
            Self::SwitchOnDisabled => 0x0040,
            Self::ReadyToSwitchOn => 0x0031,
            Self::SwitchedOn => 0x0033,
            Self::OperationEnabled => 0x0037,
            Self::QuickStopActive => 0x0017,
            Self::FaultReactionActive => 0x001F,
            Self::Fault => 0x0008,
        }
    }

    /// Decodes the state from a statusword (masks `0x4F`/`0x6F` of CiA 402); `None` for a
    /// pattern that is no state.
    pub const fn from_statusword(statusword: u16) -> Option<Self> {
        let low = statusword & 0x4F;
        let with_quick_stop = statusword & 0x6F;
        if low == 0x00 {
            Some(Self::NotReadyToSwitchOn)
        } else if low == 0x40 {
            Some(Self::SwitchOnDisabled)
        } else if with_quick_stop == 0x21 {
            Some(Self::ReadyToSwitchOn)
        } else if with_quick_stop == 0x23 {
            Some(Self::SwitchedOn)
        } else if with_quick_stop == 0x27 {
            Some(Self::OperationEnabled)
        } else if with_quick_stop == 0x07 {
            Some(Self::QuickStopActive)
        } else if low == 0x0F {
            Some(Self::FaultReactionActive)
        } else if low == 0x08 {
            Some(Self::Fault)
        } else {
            None
        }
    }
}

impl fmt::Display for PowerState {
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

/// Statusword bit 9, remote: the controlword is processed.
pub const STATUSWORD_REMOTE: u16 = 1 << 9;
/// Statusword bit 7, warning.
pub const STATUSWORD_WARNING: u16 = 1 << 7;
/// Statusword bit 11, internal limit active (used for voltage saturation).
pub const STATUSWORD_INTERNAL_LIMIT: u16 = 1 << 11;
/// Controlword bit 7, fault reset (acts on its rising edge).
pub const CONTROLWORD_FAULT_RESET: u16 = 1 << 7;

/// The device control command a controlword carries (CiA 402 table "command coding").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ControlCommand {
    /// `0xxx x110`: transitions 2, 6, 8.
    Shutdown,
    /// `0xxx 0111`: switch on (3) or, from operation enabled, disable operation (5).
    SwitchOn,
    /// `0xxx 1111`: enable operation (4, 16), or switch on + enable (3 then 4).
    EnableOperation,
    /// `0xxx xx0x`: transitions 7, 9, 10, 12.
    DisableVoltage,
    /// `0xxx x01x`: transitions 7, 10, 11.
    QuickStop,
    /// Bit 7 rising edge: transition 15.
    FaultReset,
    /// Bit 7 held high: no command (the other bits are ignored until bit 7 falls).
    None,
}

impl ControlCommand {
    /// Decodes `controlword`, given the previous one (for the fault reset edge).
    pub const fn decode(controlword: u16, previous: u16) -> Self {
        let reset_now = controlword & CONTROLWORD_FAULT_RESET != 0;
        let reset_before = previous & CONTROLWORD_FAULT_RESET != 0;
        if reset_now {
            return if reset_before {
                Self::None
            } else {
                Self::FaultReset
            };
        }
        let bits = controlword & 0x0F;
        if bits & 0x02 == 0 {
            Self::DisableVoltage
        } else if bits & 0x04 == 0 {
            Self::QuickStop
        } else if bits & 0x01 == 0 {
            Self::Shutdown
        } else if bits & 0x08 == 0 {
            Self::SwitchOn
        } else {
            Self::EnableOperation
        }
    }
}

/// What the drive does after a quick stop (object 0x605A); the subset the simulated drive
/// implements.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum QuickStopOption {
    /// Code 2: stop (zero voltage), then to switch on disabled.
    StopThenDisable,
    /// Code 6: stop (zero voltage), stay in quick stop active (enable operation resumes).
    StopAndStay,
}

impl QuickStopOption {
    /// The 0x605A value.
    pub const fn code(self) -> i16 {
        match self {
            Self::StopThenDisable => 2,
            Self::StopAndStay => 6,
        }
    }

    /// Parses a 0x605A value; `None` for codes the drive does not implement.
    pub const fn from_code(code: i16) -> Option<Self> {
        match code {
            2 => Some(Self::StopThenDisable),
            6 => Some(Self::StopAndStay),
            _ => None,
        }
    }
}

/// A state change, with its CiA 402 transition number.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Transition {
    /// State before.
    pub from: PowerState,
    /// State after.
    pub to: PowerState,
    /// CiA 402 transition number (0..=16); "3+4" is reported as 4.
    pub number: u8,
}

/// Settings of the state machine.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StateMachineConfig {
    /// Quick stop option code.
    pub quick_stop_option: QuickStopOption,
    /// How long quick stop active / fault reaction active hold zero voltage before the
    /// automatic transition (12 or 14) \[ns\].
    pub stop_hold_ns: u64,
}

impl Default for StateMachineConfig {
    fn default() -> Self {
        Self {
            quick_stop_option: QuickStopOption::StopThenDisable,
            stop_hold_ns: 10_000_000,
        }
    }
}

/// The next state for a command in a state, or `None` if the command does not apply
/// there (CiA 402 transitions 2..=12, 15, 16). Pure; the table-driven tests check it.
pub const fn next_state(
    state: PowerState,
    command: ControlCommand,
    quick_stop_option: QuickStopOption,
) -> Option<(PowerState, u8)> {
    use ControlCommand as C;
    use PowerState as S;
    match (state, command) {
        (S::SwitchOnDisabled, C::Shutdown) => Some((S::ReadyToSwitchOn, 2)),
        (S::ReadyToSwitchOn, C::SwitchOn) => Some((S::SwitchedOn, 3)),
        (S::ReadyToSwitchOn, C::EnableOperation) => Some((S::OperationEnabled, 4)),
        (S::SwitchedOn, C::EnableOperation) => Some((S::OperationEnabled, 4)),
        (S::OperationEnabled, C::SwitchOn) => Some((S::SwitchedOn, 5)),
        (S::SwitchedOn, C::Shutdown) => Some((S::ReadyToSwitchOn, 6)),
        (S::ReadyToSwitchOn, C::DisableVoltage | C::QuickStop) => Some((S::SwitchOnDisabled, 7)),
        (S::OperationEnabled, C::Shutdown) => Some((S::ReadyToSwitchOn, 8)),
        (S::OperationEnabled, C::DisableVoltage) => Some((S::SwitchOnDisabled, 9)),
        (S::SwitchedOn, C::DisableVoltage | C::QuickStop) => Some((S::SwitchOnDisabled, 10)),
        (S::OperationEnabled, C::QuickStop) => Some((S::QuickStopActive, 11)),
        (S::QuickStopActive, C::DisableVoltage) => Some((S::SwitchOnDisabled, 12)),
        (S::Fault, C::FaultReset) => Some((S::SwitchOnDisabled, 15)),
        (S::QuickStopActive, C::EnableOperation) => match quick_stop_option {
            QuickStopOption::StopAndStay => Some((S::OperationEnabled, 16)),
            QuickStopOption::StopThenDisable => None,
        },
        _ => None,
    }
}

/// The power state machine of one drive.
#[derive(Debug, Clone, Copy)]
pub struct PowerStateMachine {
    config: StateMachineConfig,
    state: PowerState,
    previous_controlword: u16,
    /// When quick stop active or fault reaction active was entered \[ns\].
    stop_since_ns: u64,
}

impl PowerStateMachine {
    /// A machine in "not ready to switch on"; the first [`poll`](Self::poll) completes
    /// initialisation (transition 1).
    pub const fn new(config: StateMachineConfig) -> Self {
        Self {
            config,
            state: PowerState::NotReadyToSwitchOn,
            previous_controlword: 0,
            stop_since_ns: 0,
        }
    }

    /// The present state.
    pub const fn state(&self) -> PowerState {
        self.state
    }

    /// The settings.
    pub const fn config(&self) -> StateMachineConfig {
        self.config
    }

    /// Changes the quick stop option code (object 0x605A).
    pub fn set_quick_stop_option(&mut self, option: QuickStopOption) {
        self.config.quick_stop_option = option;
    }

    /// Statusword bits of the present state (without remote/warning bits).
    pub const fn statusword(&self) -> u16 {
        self.state.statusword_bits()
    }

    /// Whether voltage commands reach the motor: only in operation enabled.
    pub const fn output_enabled(&self) -> bool {
        matches!(self.state, PowerState::OperationEnabled)
    }

    /// Applies a controlword received at `now_ns`.
    pub fn on_controlword(&mut self, controlword: u16, now_ns: u64) -> Option<Transition> {
        let command = ControlCommand::decode(controlword, self.previous_controlword);
        self.previous_controlword = controlword;
        let (to, number) = next_state(self.state, command, self.config.quick_stop_option)?;
        Some(self.go(to, number, now_ns))
    }

    /// A fault occurred at `now_ns` (transition 13); no effect while already in fault
    /// reaction active or fault.
    pub fn on_fault(&mut self, now_ns: u64) -> Option<Transition> {
        match self.state {
            PowerState::FaultReactionActive | PowerState::Fault => None,
            _ => Some(self.go(PowerState::FaultReactionActive, 13, now_ns)),
        }
    }

    /// Forces a quick stop (e.g. the NMT master took the node out of operational); acts
    /// only in operation enabled (transition 11).
    pub fn quick_stop(&mut self, now_ns: u64) -> Option<Transition> {
        match self.state {
            PowerState::OperationEnabled => Some(self.go(PowerState::QuickStopActive, 11, now_ns)),
            _ => None,
        }
    }

    /// Back to "not ready to switch on", as after power-up (NMT reset node).
    pub fn reset(&mut self) {
        self.state = PowerState::NotReadyToSwitchOn;
        self.previous_controlword = 0;
    }

    /// Runs the automatic transitions due at `now_ns` (1, 12 with option 2, 14).
    pub fn poll(&mut self, now_ns: u64) -> Option<Transition> {
        let held = now_ns.saturating_sub(self.stop_since_ns) >= self.config.stop_hold_ns;
        match self.state {
            PowerState::NotReadyToSwitchOn => {
                Some(self.go(PowerState::SwitchOnDisabled, 1, now_ns))
            }
            PowerState::FaultReactionActive if held => Some(self.go(PowerState::Fault, 14, now_ns)),
            PowerState::QuickStopActive
                if held && self.config.quick_stop_option == QuickStopOption::StopThenDisable =>
            {
                Some(self.go(PowerState::SwitchOnDisabled, 12, now_ns))
            }
            _ => None,
        }
    }

    fn go(&mut self, to: PowerState, number: u8, now_ns: u64) -> Transition {
        let from = self.state;
        self.state = to;
        if matches!(
            to,
            PowerState::QuickStopActive | PowerState::FaultReactionActive
        ) {
            self.stop_since_ns = now_ns;
        }
        Transition { from, to, number }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ControlCommand as C;
    use PowerState as S;

    /// Every (state, command) pair of CiA 402 with its expected outcome; pairs not listed
    /// must leave the state unchanged.
    const TABLE: &[(PowerState, ControlCommand, PowerState, u8)] = &[
        (S::SwitchOnDisabled, C::Shutdown, S::ReadyToSwitchOn, 2),
        (S::ReadyToSwitchOn, C::SwitchOn, S::SwitchedOn, 3),
        (
            S::ReadyToSwitchOn,
            C::EnableOperation,
            S::OperationEnabled,
            4,
        ),
        (S::SwitchedOn, C::EnableOperation, S::OperationEnabled, 4),
        (S::OperationEnabled, C::SwitchOn, S::SwitchedOn, 5),
        (S::SwitchedOn, C::Shutdown, S::ReadyToSwitchOn, 6),
        (
            S::ReadyToSwitchOn,
            C::DisableVoltage,
            S::SwitchOnDisabled,
            7,
        ),
        (S::ReadyToSwitchOn, C::QuickStop, S::SwitchOnDisabled, 7),
        (S::OperationEnabled, C::Shutdown, S::ReadyToSwitchOn, 8),
        (
            S::OperationEnabled,
            C::DisableVoltage,
            S::SwitchOnDisabled,
            9,
        ),
        (S::SwitchedOn, C::DisableVoltage, S::SwitchOnDisabled, 10),
        (S::SwitchedOn, C::QuickStop, S::SwitchOnDisabled, 10),
        (S::OperationEnabled, C::QuickStop, S::QuickStopActive, 11),
        (
            S::QuickStopActive,
            C::DisableVoltage,
            S::SwitchOnDisabled,
            12,
        ),
        (S::Fault, C::FaultReset, S::SwitchOnDisabled, 15),
    ];

    const STATES: [PowerState; 8] = [
        S::NotReadyToSwitchOn,
        S::SwitchOnDisabled,
        S::ReadyToSwitchOn,
        S::SwitchedOn,
        S::OperationEnabled,
        S::QuickStopActive,
        S::FaultReactionActive,
        S::Fault,
    ];
    const COMMANDS: [ControlCommand; 7] = [
        C::Shutdown,
        C::SwitchOn,
        C::EnableOperation,
        C::DisableVoltage,
        C::QuickStop,
        C::FaultReset,
        C::None,
    ];

    #[test]
    fn every_state_command_pair_follows_the_cia402_table() {
        for state in STATES {
            for command in COMMANDS {
                let expected = TABLE
                    .iter()
                    .find(|(s, c, _, _)| *s == state && *c == command)
                    .map(|(_, _, to, n)| (*to, *n));
                assert_eq!(
                    next_state(state, command, QuickStopOption::StopThenDisable),
                    expected,
                    "{state} + {command:?}"
                );
            }
        }
        assert_eq!(
            next_state(
                S::QuickStopActive,
                C::EnableOperation,
                QuickStopOption::StopAndStay
            ),
            Some((S::OperationEnabled, 16))
        );
    }

    #[test]
    fn controlword_patterns_decode_per_cia402_command_coding() {
        let cases = [
            (0x0006, 0, C::Shutdown),
            (0x000E, 0, C::Shutdown),
            (0x0007, 0, C::SwitchOn),
            (0x000F, 0, C::EnableOperation),
            (0x0000, 0, C::DisableVoltage),
            (0x000D, 0, C::DisableVoltage),
            (0x0002, 0, C::QuickStop),
            (0x000B, 0, C::QuickStop),
            (0x0080, 0x0000, C::FaultReset),
            (0x008F, 0x000F, C::FaultReset),
            (0x0080, 0x0080, C::None),
            (0x0006, 0x0080, C::Shutdown),
        ];
        for (cw, prev, expected) in cases {
            assert_eq!(ControlCommand::decode(cw, prev), expected, "cw {cw:#06x}");
        }
    }

    #[test]
    fn statusword_of_every_state_decodes_back_to_it() {
        for state in STATES {
            let sw = state.statusword_bits() | STATUSWORD_REMOTE | STATUSWORD_WARNING;
            assert_eq!(PowerState::from_statusword(sw), Some(state), "{state}");
        }
    }

    #[test]
    fn fault_reaction_holds_zero_output_then_faults_and_needs_a_reset_edge() {
        let mut sm = PowerStateMachine::new(StateMachineConfig {
            stop_hold_ns: 1_000,
            ..StateMachineConfig::default()
        });
        sm.poll(0);
        for cw in [0x06, 0x0F] {
            sm.on_controlword(cw, 0);
        }
        assert!(sm.output_enabled());
        assert_eq!(sm.on_fault(100).map(|t| t.number), Some(13));
        assert!(!sm.output_enabled());
        assert_eq!(sm.poll(500), None);
        assert_eq!(sm.poll(1_100).map(|t| t.to), Some(S::Fault));
        // Holding bit 7 does not reset twice; a fresh edge is needed.
        assert_eq!(sm.on_controlword(0x0000, 2_000), None);
        assert_eq!(sm.on_controlword(0x0080, 2_000).map(|t| t.number), Some(15));
        assert_eq!(sm.state(), S::SwitchOnDisabled);
    }

    #[test]
    fn quick_stop_with_option_2_ends_in_switch_on_disabled() {
        let mut sm = PowerStateMachine::new(StateMachineConfig {
            stop_hold_ns: 1_000,
            quick_stop_option: QuickStopOption::StopThenDisable,
        });
        sm.poll(0);
        for cw in [0x06, 0x07, 0x0F, 0x02] {
            sm.on_controlword(cw, 0);
        }
        assert_eq!(sm.state(), S::QuickStopActive);
        assert_eq!(sm.statusword() & 0x6F, 0x07);
        assert_eq!(sm.poll(999), None);
        assert_eq!(sm.poll(1_000).map(|t| t.number), Some(12));
    }
}
