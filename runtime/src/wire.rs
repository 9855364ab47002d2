//! Wire types exchanged over shared memory, defined once for every process.
//!
//! Architecture invariant: only this module defines types that cross a process boundary.
//! All are `#[repr(C)]`, plain old data, fixed size, and carry a `#[type_name]` so that
//! iceoryx2 refuses to connect processes that disagree about a layout. They derive
//! `bytemuck::Pod`, whose derive refuses a type with padding bytes or a field for which some
//! bit pattern is invalid: transports that move raw bytes (sockets, a seqlock) use
//! [`as_bytes`] and [`from_bytes`] instead of unsafe casts.

use bytemuck::{Pod, Zeroable};
use iceoryx2::prelude::ZeroCopySend;

/// Most drives (motors) a plant may have: 3 for the H-gantry and the 3-DoF stage, one spare.
pub const MAX_DRIVES: usize = 4;
/// Most encoder (position) channels.
pub const MAX_ENCODERS: usize = 4;
/// Most plant states carried in telemetry (hgantry12 has 12).
pub const MAX_STATES: usize = 16;

/// Sample status flag: the plant is in a fault stop (too many consecutive deadline misses).
pub const SAMPLE_FAULT: u32 = 1 << 0;
/// Sample status flag: a drive voltage was clipped at the bus voltage in the last interval.
pub const SAMPLE_SATURATED: u32 = 1 << 1;
/// Sample status flag: the previous cycle missed its command deadline.
pub const SAMPLE_PREV_DEADLINE_MISSED: u32 = 1 << 2;
/// Sample status flag: this is the last sample of the run; controllers should exit after it.
pub const SAMPLE_END_OF_RUN: u32 = 1 << 3;

/// What the plant-server publishes every cycle: what a drive's sensors give a controller.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, Pod, Zeroable)]
#[repr(C)]
#[type_name("gantry_hil::Sample")]
pub struct Sample {
    /// Cycle sequence number, starting at 0 and increasing by one per cycle.
    pub seq: u64,
    /// Simulated time of the sample [ns since the start of the run].
    pub sim_time_ns: u64,
    /// CLOCK_MONOTONIC when the sample was published [ns].
    pub publish_ns: u64,
    /// Encoder positions as integer counts, `n_encoders` valid entries.
    pub encoder_counts: [i64; MAX_ENCODERS],
    /// Measured d-axis current per drive [A].
    pub current_d_a: [f64; MAX_DRIVES],
    /// Measured q-axis current per drive [A] (coil current of a DC-model motor).
    pub current_q_a: [f64; MAX_DRIVES],
    /// Status flags, `SAMPLE_*`.
    pub status: u32,
    /// Number of valid encoder channels.
    pub n_encoders: u16,
    /// Number of valid drives.
    pub n_drives: u16,
}

/// What a controller returns for one Sample.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, Pod, Zeroable)]
#[repr(C)]
#[type_name("gantry_hil::Command")]
pub struct Command {
    /// `Sample::seq` of the sample this command answers.
    pub sample_seq: u64,
    /// CLOCK_MONOTONIC when the controller received the sample [ns].
    pub rx_ns: u64,
    /// CLOCK_MONOTONIC just before the controller published this command [ns].
    pub tx_ns: u64,
    /// d-axis voltage per drive [V]; only drives in `drive_mask` are meaningful.
    pub ud_v: [f64; MAX_DRIVES],
    /// q-axis voltage per drive [V]; only drives in `drive_mask` are meaningful.
    pub uq_v: [f64; MAX_DRIVES],
    /// The reference the controller tracked, per encoder channel [m or rad].
    pub reference_m: [f64; MAX_ENCODERS],
    /// Identifier of the sending controller (from the scenario).
    pub controller_id: u32,
    /// Bit i set: this command sets the voltages of drive i.
    pub drive_mask: u32,
}

/// Telemetry flag: the command for this cycle missed its deadline.
pub const TELEMETRY_DEADLINE_MISS: u32 = 1 << 0;
/// Telemetry flag: a voltage was clipped at the bus voltage.
pub const TELEMETRY_SATURATED: u32 = 1 << 1;
/// Telemetry flag: the plant is in fault stop.
pub const TELEMETRY_FAULT: u32 = 1 << 2;
/// Telemetry flag: a command was rejected (drive not owned by its sender, or not finite).
pub const TELEMETRY_REJECTED: u32 = 1 << 3;
/// Telemetry flag: a rejected command came from a process the run did not plan for.
pub const TELEMETRY_FOREIGN: u32 = 1 << 4;
/// Telemetry flag: cycle 0 of a realtime run under `run.start = "first-answer"`, answered
/// before the wall clock started; it counts in no timing figure (round trip, lateness).
pub const TELEMETRY_CLOCK_START: u32 = 1 << 5;

/// Per-cycle record the plant-server publishes for recorders and reports: ground truth
/// and timing. Controllers never read it (a real drive has no such channel).
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, Pod, Zeroable)]
#[repr(C)]
#[type_name("gantry_hil::Telemetry")]
pub struct Telemetry {
    /// Cycle sequence number (equals the Sample's).
    pub seq: u64,
    /// Simulated time at the start of the cycle [ns].
    pub sim_time_ns: u64,
    /// CLOCK_MONOTONIC when the sample was published [ns].
    pub sample_publish_ns: u64,
    /// CLOCK_MONOTONIC when the last command needed for this cycle arrived [ns], 0 if none.
    pub command_arrival_ns: u64,
    /// Receive timestamp of that command in the controller [ns], 0 if none.
    pub controller_rx_ns: u64,
    /// Send timestamp of that command in the controller [ns], 0 if none.
    pub controller_tx_ns: u64,
    /// How late the cycle started relative to its absolute deadline [ns] (0 in lockstep).
    pub tick_lateness_ns: i64,
    /// True plant state at the start of the cycle, `n_states` entries (SI units).
    pub state: [f64; MAX_STATES],
    /// True positions at the encoders at the start of the cycle [m or rad].
    pub position_m: [f64; MAX_ENCODERS],
    /// Reference echoed by the controllers for this cycle.
    pub reference_m: [f64; MAX_ENCODERS],
    /// d-axis voltage applied after this cycle's command (after saturation) [V].
    pub applied_ud_v: [f64; MAX_DRIVES],
    /// q-axis voltage applied after this cycle's command (after saturation) [V].
    pub applied_uq_v: [f64; MAX_DRIVES],
    /// Flags, `TELEMETRY_*`.
    pub flags: u32,
    /// Number of valid states.
    pub n_states: u16,
    /// Number of valid encoder channels.
    pub n_encoders: u16,
    /// Number of valid drives.
    pub n_drives: u16,
    /// Padding, always zero.
    pub reserved: [u16; 3],
}

/// A recorder's progress, published to the lockstep plant after every drain: the plant
/// publishes no cycle more than a window ahead of the slowest recorder, so a recording
/// loses nothing, however long the run (back-pressure instead of drops).
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Pod, Zeroable)]
#[repr(C)]
#[type_name("gantry_hil::RecorderProgress")]
pub struct RecorderProgress {
    /// Telemetry messages the recorder has taken out of shared memory (the next sequence
    /// number it expects).
    pub telemetry_taken: u64,
    /// The recorder's process id (to name it in a fault).
    pub pid: u32,
    /// Padding, always zero.
    pub reserved: u32,
}

/// Running figures of one quantity, as cyclictest prints them: count, minimum, the latest
/// value ("Act"), sum (for the average) and maximum [ns].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend, Pod, Zeroable)]
#[repr(C)]
#[type_name("gantry_hil::LiveStats")]
pub struct LiveStats {
    /// Values recorded.
    pub count: u64,
    /// Smallest value [ns].
    pub min_ns: u64,
    /// The latest value [ns].
    pub act_ns: u64,
    /// Largest value [ns].
    pub max_ns: u64,
    /// Sum of the values [ns] (saturating: 584 years of nanoseconds).
    pub sum_ns: u64,
}

impl LiveStats {
    /// Records one value [ns]; negative values (a tick that started early) count as 0.
    pub fn record(&mut self, value_ns: i64) {
        let v = value_ns.max(0) as u64;
        self.min_ns = if self.count == 0 {
            v
        } else {
            self.min_ns.min(v)
        };
        self.max_ns = self.max_ns.max(v);
        self.act_ns = v;
        self.sum_ns = self.sum_ns.saturating_add(v);
        self.count += 1;
    }

    /// Average [ns], 0 before the first value.
    pub fn avg_ns(&self) -> f64 {
        if self.count == 0 {
            0.0
        } else {
            self.sum_ns as f64 / self.count as f64
        }
    }
}

/// How far a run is, as the plant posts it on the progress board for displays (a few
/// hundred times per second at most, never per cycle): what `hil run`'s progress bar and
/// its cyclictest-style lines show, computed by the plant from every cycle, so that a
/// display costs the run nothing but an occasional board update.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend, Pod, Zeroable)]
#[repr(C)]
#[type_name("gantry_hil::RunProgress")]
pub struct RunProgress {
    /// Cycles done.
    pub cycles_done: u64,
    /// Cycles the run will have if it goes to its end.
    pub n_cycles: u64,
    /// CLOCK_MONOTONIC when the first cycle started [ns]; 0 before.
    pub started_ns: u64,
    /// CLOCK_MONOTONIC when these figures were posted [ns].
    pub posted_ns: u64,
    /// Sample publish -> the plant has the command that answers it, over the cycles whose
    /// commands all arrived before the deadline (as the report counts it).
    pub round_trip: LiveStats,
    /// How late each cycle started (realtime mode; nothing recorded in lockstep).
    pub tick_lateness: LiveStats,
}

impl RunProgress {
    /// Takes one finished cycle's telemetry record into account.
    pub fn record(&mut self, telemetry: &Telemetry, realtime: bool) {
        self.cycles_done = telemetry.seq + 1;
        if telemetry.flags & TELEMETRY_CLOCK_START != 0 {
            return;
        }
        let missed = telemetry.flags & TELEMETRY_DEADLINE_MISS != 0;
        if !missed && telemetry.command_arrival_ns != 0 {
            self.round_trip
                .record(telemetry.command_arrival_ns as i64 - telemetry.sample_publish_ns as i64);
        }
        if realtime {
            self.tick_lateness.record(telemetry.tick_lateness_ns);
        }
    }
}

/// [`RunProgress`] as it lies on the progress board, with the plant's post count.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Pod, Zeroable)]
#[repr(C)]
#[type_name("gantry_hil::PostedProgress")]
pub struct PostedProgress {
    /// The figures.
    pub progress: RunProgress,
    /// Posts on this board so far, this one included; 0: nothing posted yet.
    pub n_posted: u64,
}

impl Posted for PostedProgress {
    type Value = RunProgress;
    fn new(progress: RunProgress, n_posted: u64) -> Self {
        Self { progress, n_posted }
    }
    fn value(&self) -> &RunProgress {
        &self.progress
    }
    fn n_posted(&self) -> u64 {
        self.n_posted
    }
}

/// A Sample as it lies on the plant's sample board (the control path, iceoryx2's blackboard:
/// the latest value only): the Sample and how many the plant has posted so far. A reader
/// takes a value as new when `n_posted` changed (a generation change alone can be
/// spurious), and a jump by more than one tells it how many it missed.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Pod, Zeroable)]
#[repr(C)]
#[type_name("gantry_hil::PostedSample")]
pub struct PostedSample {
    /// The Sample.
    pub sample: Sample,
    /// Posts on this board so far, this one included; 0: nothing posted yet.
    pub n_posted: u64,
}

/// A Command as it lies on its controller's command board: the Command and how many that
/// board's writer has posted so far (see [`PostedSample`]). The plant counts a jump by more
/// than one as overwritten commands, and a count that goes back as a new writer.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Pod, Zeroable)]
#[repr(C)]
#[type_name("gantry_hil::PostedCommand")]
pub struct PostedCommand {
    /// The Command.
    pub command: Command,
    /// Posts on this board so far, this one included; 0: nothing posted yet.
    pub n_posted: u64,
}

/// A value of a board together with its post count: [`PostedSample`], [`PostedCommand`].
pub trait Posted: Copy + Default + core::fmt::Debug + ZeroCopySend + Pod + 'static {
    /// What is posted.
    type Value: Copy + Default + core::fmt::Debug + 'static;
    /// The value and its post count.
    fn new(value: Self::Value, n_posted: u64) -> Self;
    /// The value.
    fn value(&self) -> &Self::Value;
    /// Posts so far, this one included (0: nothing posted yet).
    fn n_posted(&self) -> u64;
}

impl Posted for PostedSample {
    type Value = Sample;
    fn new(sample: Sample, n_posted: u64) -> Self {
        Self { sample, n_posted }
    }
    fn value(&self) -> &Sample {
        &self.sample
    }
    fn n_posted(&self) -> u64 {
        self.n_posted
    }
}

impl Posted for PostedCommand {
    type Value = Command;
    fn new(command: Command, n_posted: u64) -> Self {
        Self { command, n_posted }
    }
    fn value(&self) -> &Command {
        &self.command
    }
    fn n_posted(&self) -> u64 {
        self.n_posted
    }
}

// Layout is part of the protocol: changing it must be a deliberate act.
const _: () = assert!(core::mem::size_of::<Sample>() == 128);
const _: () = assert!(core::mem::align_of::<Sample>() == 8);
const _: () = assert!(core::mem::size_of::<Command>() == 128);
const _: () = assert!(core::mem::align_of::<Command>() == 8);
const _: () = assert!(core::mem::size_of::<Telemetry>() == 328);
const _: () = assert!(core::mem::align_of::<Telemetry>() == 8);
const _: () = assert!(core::mem::size_of::<RecorderProgress>() == 16);
const _: () = assert!(core::mem::size_of::<PostedSample>() == 136);
const _: () = assert!(core::mem::size_of::<PostedCommand>() == 136);
const _: () = assert!(core::mem::size_of::<LiveStats>() == 40);
const _: () = assert!(core::mem::size_of::<RunProgress>() == 112);
const _: () = assert!(core::mem::size_of::<PostedProgress>() == 120);

/// Size, alignment and field offsets of a wire type, as another language must mirror them
/// (`hil wire-layout --json`; the Python SDK's ctypes structures are checked against it).
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct TypeLayout {
    /// The iceoryx2 type name.
    pub type_name: &'static str,
    /// Size [bytes].
    pub size: usize,
    /// Alignment [bytes].
    pub align: usize,
    /// Field name and byte offset, in declaration order.
    pub fields: Vec<(&'static str, usize)>,
}

macro_rules! layout_of {
    ($ty:ty, $name:literal, [$($field:ident),* $(,)?]) => {
        TypeLayout {
            type_name: $name,
            size: core::mem::size_of::<$ty>(),
            align: core::mem::align_of::<$ty>(),
            fields: vec![$((stringify!($field), core::mem::offset_of!($ty, $field))),*],
        }
    };
}

/// The layouts of the types a controller in another language exchanges: Sample, Command,
/// and the two as they lie on their boards.
pub fn layouts() -> Vec<TypeLayout> {
    vec![
        layout_of!(
            Sample,
            "gantry_hil::Sample",
            [
                seq,
                sim_time_ns,
                publish_ns,
                encoder_counts,
                current_d_a,
                current_q_a,
                status,
                n_encoders,
                n_drives
            ]
        ),
        layout_of!(
            Command,
            "gantry_hil::Command",
            [
                sample_seq,
                rx_ns,
                tx_ns,
                ud_v,
                uq_v,
                reference_m,
                controller_id,
                drive_mask
            ]
        ),
        layout_of!(PostedSample, "gantry_hil::PostedSample", [sample, n_posted]),
        layout_of!(
            PostedCommand,
            "gantry_hil::PostedCommand",
            [command, n_posted]
        ),
    ]
}

/// The bytes of a wire value, as they lie in shared memory.
pub fn as_bytes<T: Pod>(value: &T) -> &[u8] {
    bytemuck::bytes_of(value)
}

/// A wire value from exactly `size_of::<T>()` bytes (any alignment).
pub fn from_bytes<T: Pod>(bytes: &[u8]) -> Result<T, WrongSize> {
    bytemuck::try_pod_read_unaligned(bytes).map_err(|_| WrongSize {
        got: bytes.len(),
        want: core::mem::size_of::<T>(),
    })
}

/// Bytes that do not have the size of the wire type they should hold.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("received {got} bytes, expected a {want}-byte message")]
pub struct WrongSize {
    /// Bytes received.
    pub got: usize,
    /// Size of the type.
    pub want: usize,
}

impl Default for Sample {
    fn default() -> Self {
        Self {
            seq: 0,
            sim_time_ns: 0,
            publish_ns: 0,
            encoder_counts: [0; MAX_ENCODERS],
            current_d_a: [0.0; MAX_DRIVES],
            current_q_a: [0.0; MAX_DRIVES],
            status: 0,
            n_encoders: 0,
            n_drives: 0,
        }
    }
}

impl Default for Command {
    fn default() -> Self {
        Self {
            sample_seq: 0,
            rx_ns: 0,
            tx_ns: 0,
            ud_v: [0.0; MAX_DRIVES],
            uq_v: [0.0; MAX_DRIVES],
            reference_m: [0.0; MAX_ENCODERS],
            controller_id: 0,
            drive_mask: 0,
        }
    }
}

impl Default for Telemetry {
    fn default() -> Self {
        Self {
            seq: 0,
            sim_time_ns: 0,
            sample_publish_ns: 0,
            command_arrival_ns: 0,
            controller_rx_ns: 0,
            controller_tx_ns: 0,
            tick_lateness_ns: 0,
            state: [0.0; MAX_STATES],
            position_m: [0.0; MAX_ENCODERS],
            reference_m: [0.0; MAX_ENCODERS],
            applied_ud_v: [0.0; MAX_DRIVES],
            applied_uq_v: [0.0; MAX_DRIVES],
            flags: 0,
            n_states: 0,
            n_encoders: 0,
            n_drives: 0,
            reserved: [0; 3],
        }
    }
}

/// Why a received command is not applied.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum CommandError {
    /// The command sets a drive its sender does not own.
    #[error("controller {controller_id} sent a command for drive {drive_idx}, which it does not own (owned mask {owned_mask:#b})")]
    DriveNotOwned {
        /// Sender.
        controller_id: u32,
        /// First offending drive.
        drive_idx: usize,
        /// Drives the sender owns.
        owned_mask: u32,
    },
    /// The command names a drive the plant does not have.
    #[error("controller {controller_id} sent a command for drive {drive_idx}, but the plant has {n_drives} drives")]
    NoSuchDrive {
        /// Sender.
        controller_id: u32,
        /// Offending drive.
        drive_idx: usize,
        /// Drives the plant has.
        n_drives: usize,
    },
    /// A voltage is NaN or infinite.
    #[error("controller {controller_id} sent a non-finite voltage for drive {drive_idx} ({axis} = {value})")]
    NonFinite {
        /// Sender.
        controller_id: u32,
        /// Offending drive.
        drive_idx: usize,
        /// `ud_v` or `uq_v`.
        axis: &'static str,
        /// The value.
        value: f64,
    },
}

impl Command {
    /// Checks the command against the drives its sender owns and the plant's drive count.
    pub fn validate(&self, owned_mask: u32, n_drives: usize) -> Result<(), CommandError> {
        for drive_idx in 0..MAX_DRIVES {
            if self.drive_mask & (1 << drive_idx) == 0 {
                continue;
            }
            if drive_idx >= n_drives {
                return Err(CommandError::NoSuchDrive {
                    controller_id: self.controller_id,
                    drive_idx,
                    n_drives,
                });
            }
            if owned_mask & (1 << drive_idx) == 0 {
                return Err(CommandError::DriveNotOwned {
                    controller_id: self.controller_id,
                    drive_idx,
                    owned_mask,
                });
            }
            for (axis, value) in [
                ("ud_v", self.ud_v[drive_idx]),
                ("uq_v", self.uq_v[drive_idx]),
            ] {
                if !value.is_finite() {
                    return Err(CommandError::NonFinite {
                        controller_id: self.controller_id,
                        drive_idx,
                        axis,
                        value,
                    });
                }
            }
        }
        if self.drive_mask >> MAX_DRIVES != 0 {
            return Err(CommandError::NoSuchDrive {
                controller_id: self.controller_id,
                drive_idx: (self.drive_mask >> MAX_DRIVES).trailing_zeros() as usize + MAX_DRIVES,
                n_drives,
            });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wire_values_survive_their_byte_view_and_a_wrong_size_is_an_error() {
        let sample = Sample {
            seq: 7,
            current_q_a: [0.1, -2.5, f64::MAX, 0.0],
            n_drives: 3,
            ..Sample::default()
        };
        let bytes = as_bytes(&sample);
        assert_eq!(bytes.len(), 128);
        assert_eq!(from_bytes::<Sample>(bytes), Ok(sample));
        // Unaligned input is fine.
        let mut shifted = [0u8; 129];
        shifted[1..].copy_from_slice(bytes);
        assert_eq!(from_bytes::<Sample>(&shifted[1..]), Ok(sample));
        assert_eq!(
            from_bytes::<Command>(&bytes[..100]),
            Err(WrongSize {
                got: 100,
                want: 128
            })
        );
    }

    fn command(mask: u32) -> Command {
        Command {
            controller_id: 7,
            drive_mask: mask,
            ..Command::default()
        }
    }

    #[test]
    fn command_for_unowned_drive_is_rejected_naming_controller_and_drive() {
        let err = command(0b110).validate(0b011, 3).unwrap_err();
        assert_eq!(
            err,
            CommandError::DriveNotOwned {
                controller_id: 7,
                drive_idx: 2,
                owned_mask: 0b011
            }
        );
        assert!(err.to_string().contains("drive 2"));
    }

    #[test]
    fn command_for_missing_drive_and_nan_voltage_are_rejected() {
        assert!(matches!(
            command(0b100).validate(0b111, 2),
            Err(CommandError::NoSuchDrive { drive_idx: 2, .. })
        ));
        assert!(matches!(
            command(1 << 9).validate(u32::MAX, 2),
            Err(CommandError::NoSuchDrive { drive_idx: 9, .. })
        ));
        let mut nan = command(0b1);
        nan.uq_v[0] = f64::NAN;
        assert!(matches!(
            nan.validate(0b1, 2),
            Err(CommandError::NonFinite { axis: "uq_v", .. })
        ));
        // A NaN in a drive the command does not set is ignored: it is not applied.
        let mut masked = command(0b1);
        masked.uq_v[1] = f64::NAN;
        assert!(masked.validate(0b11, 2).is_ok());
    }
}
