//! Scenario files: what to simulate, how to control it and how to run it.
//!
//! The launcher loads one TOML file (or the built-in default), applies command-line
//! overrides, validates everything, and hands the resolved scenario to each child process.
//! Sections that only a model or a law understands (`[reference]`, law parameters in
//! `[[controller]]`) are kept as TOML tables here and validated by the crate that owns them,
//! so this crate needs to know no model and no law.

use std::path::{Path, PathBuf};
use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::wait::WaitStrategy;
use crate::wire::MAX_DRIVES;

/// The built-in default scenario (`scenarios/default.toml`).
pub const DEFAULT_SCENARIO_TOML: &str = include_str!("../../scenarios/default.toml");

/// A scenario, as read from TOML.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    /// How the run is executed.
    pub run: RunConfig,
    /// The simulated plant.
    pub plant: PlantConfig,
    /// The reference trajectory (validated by `controllers`).
    #[serde(default)]
    pub reference: toml::Table,
    /// Controller processes, at least one.
    #[serde(rename = "controller", default)]
    pub controllers: Vec<ControllerConfig>,
    /// The controllers' nominal model, when it is not the plant's own parameter file.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub nominal: Option<NominalConfig>,
    /// Controllers that run on another host, reached through the Zenoh bridge.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub remote: Option<RemoteConfig>,
    /// `[[expect]]`: pass/fail criteria of `hil test` (a metric, a comparison, a limit),
    /// validated by the `hiltest` crate; a run (`hil run`) does not use them.
    #[serde(rename = "expect", default, skip_serializing_if = "Vec::is_empty")]
    pub expectations: Vec<toml::Table>,
    /// `[can]`: the controller reaches the plant over a CANopen CiA 402 bus (drive-sim and
    /// master bridges on a SocketCAN interface) instead of shared memory.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub can: Option<CanConfig>,
}

/// `[can]`: run the loop over a CAN bus. `hil run` then starts, besides the plant-server,
/// a drive-sim bridge (the plant's drives as CiA 402 nodes on `interface`) and a master
/// bridge (the CANopen master, serving the controller in an instance of its own), and the
/// controller talks to the master:
/// controller -> master -> CAN -> drive-sim -> plant-server and back.
///
/// ```toml
/// [can]
/// interface = "vcan0"      # a SocketCAN interface (`ip link add vcan0 type vcan`)
/// bitrate = 1000000        # [bit/s], for the bus load and the cycle budget
/// emulate_bitrate = false  # delay each frame by its wire time (vcan has none)
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CanConfig {
    /// The SocketCAN interface.
    pub interface: String,
    /// Bus bitrate [bit/s].
    #[serde(default = "default_can_bitrate")]
    pub bitrate: u32,
    /// Delay each frame by its frame time at `bitrate`, as a real bus would.
    #[serde(default)]
    pub emulate_bitrate: bool,
}

fn default_can_bitrate() -> u32 {
    1_000_000
}

/// Longest network interface name Linux accepts (IFNAMSIZ - 1).
const MAX_INTERFACE_NAME: usize = 15;

/// `[remote]`: controllers that run on another host and reach the plant through the Zenoh
/// bridge (`hil-zenoh`), with the Zenoh session's settings. Absent fields keep Zenoh's
/// defaults where they serve (peer mode); the listen endpoint defaults to Zenoh's port.
///
/// ```toml
/// [remote]
/// controllers = [1]                       # run by `hil bridge zenoh controller` on the other host
/// listen = ["tcp/0.0.0.0:7447"]           # the plant side listens here (the default)
/// # connect = ["tcp/plant-host:7447"]     # or connects (then the controller side listens)
/// # mode = "peer"                         # or "client" (through a Zenoh router)
/// # multicast_scouting = false            # Zenoh's LAN discovery (off: endpoints only)
/// # lowlatency = true                     # Zenoh's low-latency unicast transport
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RemoteConfig {
    /// Ids of the `[[controller]]`s that run remotely.
    pub controllers: Vec<u32>,
    /// Zenoh mode of the plant side's session: `peer` or `client`.
    #[serde(default = "default_zenoh_mode")]
    pub mode: String,
    /// Endpoints the plant side listens on (`tcp/HOST:PORT`).
    #[serde(default = "default_zenoh_listen")]
    pub listen: Vec<String>,
    /// Endpoints the plant side connects to (a router, or a listening controller side).
    #[serde(default)]
    pub connect: Vec<String>,
    /// Zenoh's multicast scouting (discovery on the LAN).
    #[serde(default)]
    pub multicast_scouting: bool,
    /// Zenoh's low-latency unicast transport (both sides must enable it to use it).
    #[serde(default = "default_true")]
    pub lowlatency: bool,
}

/// Zenoh's registered port, where the plant side listens unless the scenario says otherwise.
pub const DEFAULT_ZENOH_LISTEN: &str = "tcp/0.0.0.0:7447";

fn default_zenoh_mode() -> String {
    "peer".to_string()
}
fn default_zenoh_listen() -> Vec<String> {
    vec![DEFAULT_ZENOH_LISTEN.to_string()]
}
fn default_true() -> bool {
    true
}

impl RemoteConfig {
    /// The `[remote]` section for `controllers` with every default.
    pub fn new(controllers: Vec<u32>) -> Self {
        Self {
            controllers,
            mode: default_zenoh_mode(),
            listen: default_zenoh_listen(),
            connect: Vec::new(),
            multicast_scouting: false,
            lowlatency: true,
        }
    }
}

/// `[nominal]`: the model the control laws design from, separate from the simulated plant.
///
/// Without this section every law designs from the plant's own parameter file
/// (`plant.params_file`): a perfect model. With it, the laws design from `params_file` (the
/// seed's parameters when absent) with each field named in `scale` multiplied by its
/// factor, while the plant keeps `plant.params_file` (whose `[effects]` table the laws do
/// not model). Field names and their validation belong to the model (`models`), checked
/// when the laws are built.
///
/// ```toml
/// [nominal]
/// scale = { mass_crossbeam_kg = 0.8 }   # the controller believes the beam 20 % lighter
/// ```
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NominalConfig {
    /// Parameter file of the nominal model; the seed's parameters if absent.
    #[serde(default)]
    pub params_file: Option<PathBuf>,
    /// Factors on fields of the nominal parameters, `field = factor` (arrays are scaled
    /// element by element).
    #[serde(default)]
    pub scale: toml::Table,
}

/// Run mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// Wall-clock paced; late commands count as deadline misses.
    Realtime,
    /// No wall clock: the plant waits for every command; deterministic.
    Lockstep,
}

impl std::str::FromStr for Mode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "realtime" => Ok(Self::Realtime),
            "lockstep" => Ok(Self::Lockstep),
            other => Err(format!(
                "unknown mode {other:?}; expected realtime or lockstep"
            )),
        }
    }
}

impl std::fmt::Display for Mode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Realtime => "realtime",
            Self::Lockstep => "lockstep",
        })
    }
}

/// What the plant applies after a missed deadline.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum MissPolicy {
    /// Keep the last command's voltages.
    HoldLast,
    /// Apply zero voltage until a command arrives.
    ZeroVoltage,
}

/// What the plant does with a Command from a process the run did not plan for (a publisher
/// that was not connected at the start handshake, or one claiming another controller's id).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ForeignPolicy {
    /// Reject it, count it, and end the run with a fault (the report names the sender).
    #[default]
    Fail,
    /// Reject it and count it; the run goes on (the report names the sender).
    Reject,
}

/// Realtime: when the plant's wall clock starts (`run.start`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RunStart {
    /// When every controller has answered the first Sample: cycle 0 is published as soon
    /// as every controller is connected and waits for its Commands as lockstep does (up to
    /// `run.startup_timeout_s`, dead processes detected); the clock starts at the answer,
    /// cycle 1 one period later. A controller that connects and then initializes, or a CAN
    /// master that still boots its drives, costs no deadlines. Cycle 0 counts in no timing
    /// figure (round trip, tick lateness, deadline misses).
    #[default]
    FirstAnswer,
    /// At once: cycle 0 is due 2 ms after every controller connected, with its deadline.
    Immediately,
}

/// `[run]`: how the run is executed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    /// Plant instance name (service prefix); the launcher makes a unique one if absent.
    #[serde(default)]
    pub instance: Option<String>,
    /// Realtime or lockstep.
    pub mode: Mode,
    /// Cycle rate [Hz].
    pub rate_hz: f64,
    /// Simulated duration [s].
    pub duration_s: f64,
    /// Seed of the measurement-noise generator.
    #[serde(default = "default_seed")]
    pub seed: u64,
    /// Lockstep: delay between a sample and the moment its command takes effect [us].
    #[serde(default = "default_virtual_latency_us")]
    pub virtual_latency_us: f64,
    /// Realtime: the command must arrive within this fraction of the period.
    #[serde(default = "default_deadline_fraction")]
    pub deadline_fraction: f64,
    /// What to apply after a miss.
    #[serde(default = "default_miss_policy")]
    pub miss_policy: MissPolicy,
    /// Fault stop after this many consecutive misses; 0 never stops.
    #[serde(default = "default_fault_after_misses")]
    pub fault_after_misses: u64,
    /// How the plant waits for commands (see `WaitStrategy::parse`).
    #[serde(default = "default_plant_wait")]
    pub plant_wait: WaitStrategy,
    /// How controllers wait for samples, unless a controller sets its own.
    #[serde(default)]
    pub controller_wait: ControllerWait,
    /// Realtime pacing: spin this long before each tick instead of sleeping [us].
    #[serde(default = "default_spin_tail_us")]
    pub spin_tail_us: u64,
    /// How long the plant waits for all controllers to connect [s].
    #[serde(default = "default_startup_timeout_s")]
    pub startup_timeout_s: f64,
    /// What to do with a Command from a process the run did not plan for.
    #[serde(default)]
    pub foreign_publisher: ForeignPolicy,
    /// Realtime: when the wall clock starts.
    #[serde(default)]
    pub start: RunStart,
    /// Real-time settings applied to every process.
    #[serde(default)]
    pub rt: crate::clock::RtConfig,
}

fn default_seed() -> u64 {
    1
}
fn default_virtual_latency_us() -> f64 {
    20.0
}
fn default_deadline_fraction() -> f64 {
    0.8
}
fn default_miss_policy() -> MissPolicy {
    MissPolicy::HoldLast
}
fn default_fault_after_misses() -> u64 {
    1000
}
fn default_plant_wait() -> WaitStrategy {
    WaitStrategy::SpinThenBlock { spin_us: 200 }
}

/// `run.controller_wait = "auto"` (the default): [`AUTO_WAIT_SPINNING`] when the plant and
/// every controller can each have a CPU of their own (under SCHED_FIFO with RT throttling,
/// at high rates with the guard `run.spin_tail_us`: [`Scenario::controller_wait_on`]), else
/// `block`. Measured on two cores (`hil bench scaling`): with one controller the predictive wait gives a 1.5 us round
/// trip; with two or more, spinning controllers take the CPU from the processes they wait
/// for and the round trip jumps to about 1 ms, while blocking waits stay near 30 us.
pub const AUTO_WAIT: &str = "auto";
/// What `auto` resolves to when every process has a CPU.
pub const AUTO_WAIT_SPINNING: WaitStrategy = WaitStrategy::Predictive {
    guard_us: 150,
    spin_us: 300,
};

/// A controller's wait strategy as a scenario gives it: `"auto"` or a [`WaitStrategy`].
/// Parsed once, when the scenario is loaded; written back in the same form.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum ControllerWait {
    /// [`AUTO_WAIT_SPINNING`] when every process has a CPU, else `block`.
    #[default]
    Auto,
    /// This strategy whatever the machine.
    Fixed(WaitStrategy),
}

impl ControllerWait {
    /// Parses `auto` or a wait strategy.
    pub fn parse(text: &str) -> Result<Self, String> {
        if text.trim() == AUTO_WAIT {
            Ok(Self::Auto)
        } else {
            WaitStrategy::parse(text).map(Self::Fixed)
        }
    }

    /// The strategy for `n_controllers` controller processes plus the plant on `n_cpus` CPUs.
    pub fn resolve(self, n_controllers: usize, n_cpus: usize) -> WaitStrategy {
        match self {
            Self::Fixed(strategy) => strategy,
            Self::Auto if n_controllers < n_cpus => AUTO_WAIT_SPINNING,
            Self::Auto => WaitStrategy::Block,
        }
    }
}

impl TryFrom<String> for ControllerWait {
    type Error = String;
    fn try_from(text: String) -> Result<Self, String> {
        Self::parse(&text)
    }
}

impl From<ControllerWait> for String {
    fn from(wait: ControllerWait) -> String {
        match wait {
            ControllerWait::Auto => AUTO_WAIT.to_string(),
            ControllerWait::Fixed(strategy) => strategy.to_string(),
        }
    }
}

fn default_spin_tail_us() -> u64 {
    40
}
fn default_startup_timeout_s() -> f64 {
    20.0
}

/// `[plant]`: the simulated plant and its sensors and actuators.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlantConfig {
    /// Model name (`gantry6`, `hgantry12`, `stage3`).
    pub model: String,
    /// RK4 substeps per cycle.
    #[serde(default = "default_substeps")]
    pub substeps: u32,
    /// Parameter file of the model; the seed's parameters if absent.
    #[serde(default)]
    pub params_file: Option<PathBuf>,
    /// Load position along the beam (gantry6: l1, distance from Y1) [m].
    #[serde(default)]
    pub load_position_m: Option<f64>,
    /// Length of one encoder count [m].
    #[serde(default = "default_encoder_resolution_m")]
    pub encoder_resolution_m: f64,
    /// Standard deviation of the current measurement noise [A].
    #[serde(default)]
    pub current_noise_a: f64,
    /// Measurement delay in whole cycles (0: the sample shows the state at its tick).
    #[serde(default)]
    pub measurement_delay_cycles: u32,
    /// DC bus voltage `V_dc` of the drives' inverters [V]: each drive's dq voltage is limited
    /// to the circle `|u_dq| <= V_dc / sqrt(3)` (space-vector modulation), 173 V for 300 V.
    #[serde(default = "default_bus_voltage_v")]
    pub bus_voltage_v: f64,
    /// Model-specific extras (e.g. a load trajectory), validated by the model.
    #[serde(default)]
    pub load_trajectory: Option<toml::Table>,
}

fn default_substeps() -> u32 {
    4
}
fn default_encoder_resolution_m() -> f64 {
    1e-7
}
fn default_bus_voltage_v() -> f64 {
    300.0
}

/// The law name of a controller the user provides (`law = "external"`).
pub const EXTERNAL_LAW: &str = "external";

/// `[[controller]]`: one controller process.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ControllerConfig {
    /// Identifier carried in each Command; unique within the scenario.
    pub id: u32,
    /// Law name (`gslqr`, ...), or `external` for the user's own controller program.
    pub law: String,
    /// Drives this controller owns (indices into the plant's drives).
    pub drives: Vec<usize>,
    /// Wait strategy of this controller; `run.controller_wait` if absent.
    #[serde(default)]
    pub wait: Option<ControllerWait>,
    /// `law = "external"`: the program and its arguments that `hil run` starts, supervises
    /// and stops like its own controllers. `{instance}`, `{controller_id}`, `{drives}`,
    /// `{scenario}` and `{hil_dir}` (the directory of the `hil` executable) in an argument are
    /// replaced; the `GANTRY_HIL_*` variables are set too.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub command: Vec<String>,
    /// `law = "external"`: working directory of the program (relative to where `hil run`
    /// runs); `hil run`'s own if absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cwd: Option<PathBuf>,
    /// `law = "external"`: more environment variables for the program.
    #[serde(default, skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    pub env: std::collections::BTreeMap<String, String>,
    /// `law = "external"`: the user starts the program (under a debugger, on another
    /// terminal); `hil run` prints what to run and the plant waits for it up to
    /// `run.startup_timeout_s`.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub attach: bool,
    /// Law parameters, validated by the law.
    #[serde(flatten)]
    pub params: toml::Table,
}

impl ControllerConfig {
    /// Whether this controller is the user's own program.
    pub fn is_external(&self) -> bool {
        self.law == EXTERNAL_LAW
    }

    /// Bit mask of the owned drives.
    pub fn drive_mask(&self) -> u32 {
        self.drives.iter().fold(0, |mask, d| mask | (1 << d))
    }
}

/// Largest scenario file read [bytes]; a scenario is a few kB (a load trajectory table maybe
/// a few hundred), so anything beyond is not one (`/dev/zero` included).
pub const MAX_SCENARIO_BYTES: u64 = 4 << 20;

/// Reads a text file of at most `max_bytes`: larger files (or endless ones such as
/// `/dev/zero`) are an error, not a read until memory runs out.
pub fn read_limited(path: &Path, max_bytes: u64) -> std::io::Result<String> {
    use std::io::Read;
    let file = std::fs::File::open(path)?;
    let mut bytes = Vec::new();
    file.take(max_bytes + 1).read_to_end(&mut bytes)?;
    if bytes.len() as u64 > max_bytes {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            format!("larger than {max_bytes} bytes"),
        ));
    }
    String::from_utf8(bytes)
        .map_err(|_| std::io::Error::new(std::io::ErrorKind::InvalidData, "not UTF-8 text"))
}

/// Highest cycle rate [Hz] a scenario (and every `--rate-hz`) takes.
pub const MAX_RATE_HZ: f64 = 100_000.0;

/// Parses a cycle rate given on a command line: a finite number in (0, [`MAX_RATE_HZ`]]
/// (for clap's `value_parser`).
pub fn parse_rate_hz(text: &str) -> Result<f64, String> {
    let rate: f64 = text
        .parse()
        .map_err(|_| format!("{text:?} is not a number of Hz"))?;
    if rate.is_finite() && rate > 0.0 && rate <= MAX_RATE_HZ {
        Ok(rate)
    } else {
        Err(format!(
            "must be a rate in (0, {MAX_RATE_HZ}] Hz (got {text})"
        ))
    }
}

/// Longest `run.startup_timeout_s` [s]: an hour is far beyond any startup, and every
/// deadline derived from it stays far inside a 64-bit nanosecond clock.
pub const MAX_STARTUP_TIMEOUT_S: f64 = 3600.0;

/// Beyond the plant's longest legitimate silence, what a controller allows before it calls
/// the plant silent ([`plant_silence_limit`]).
pub const PLANT_SILENCE_MARGIN: Duration = Duration::from_secs(1);

/// How long a controller waits for the next sample before it gives up on the plant, for a
/// run whose `run.startup_timeout_s` is `startup_timeout`. Between two samples the plant
/// may legitimately post nothing for two of its waits of `startup_timeout` in a row: in
/// lockstep (and for the first answer under `run.start = "first-answer"`), for the commands
/// of the cycle (every planned controller's, not only this one's), then for the recorders
/// to catch up (the plant-server's lockstep back-pressure); before the first sample, for the
/// other processes to connect. When a wait runs out the plant ends the run and says why, so
/// a controller must wait longer than both, or it ends first, with a vaguer error and the
/// wrong exit code: twice the timeout plus [`PLANT_SILENCE_MARGIN`]. The Python SDK mirrors
/// this rule (`sdk/python/gantry_hil/controller.py`).
pub fn plant_silence_limit(startup_timeout: Duration) -> Duration {
    startup_timeout
        .saturating_mul(2)
        .saturating_add(PLANT_SILENCE_MARGIN)
}

/// A scenario error, naming where it came from and the field.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    /// The file could not be read.
    #[error("cannot read scenario {path}: {source}")]
    Read {
        /// File.
        path: PathBuf,
        /// OS error.
        source: std::io::Error,
    },
    /// The TOML does not parse or has wrong or unknown fields.
    #[error("{origin}: {message}")]
    Parse {
        /// File name or `built-in default scenario`.
        origin: String,
        /// The parser's message (names the field and line).
        message: String,
    },
    /// A field has an invalid value.
    #[error("{origin}: {field} {message}")]
    Invalid {
        /// File name or `built-in default scenario`.
        origin: String,
        /// Dotted field name, e.g. `run.rate_hz`.
        field: String,
        /// What is wrong.
        message: String,
    },
}

impl Scenario {
    /// The built-in default scenario.
    pub fn default_scenario() -> Self {
        Self::parse(DEFAULT_SCENARIO_TOML, "built-in default scenario")
            .expect("the built-in default scenario is valid (tested)")
    }

    /// The scenario of a process: the file if one is given, else the built-in default.
    pub fn load(path: Option<&Path>) -> Result<Self, ScenarioError> {
        match path {
            Some(path) => Self::from_file(path),
            None => Ok(Self::default_scenario()),
        }
    }

    /// The instance a process of this scenario joins: `flag` (its `--instance`) if given, else
    /// `run.instance`, else `default`; checked with [`crate::names::validate_instance`].
    pub fn instance(&self, flag: Option<&str>) -> Result<String, String> {
        let instance = flag
            .or(self.run.instance.as_deref())
            .unwrap_or("default")
            .to_string();
        crate::names::validate_instance(&instance).map_err(|m| format!("--instance: {m}"))?;
        Ok(instance)
    }

    /// Reads and validates a scenario file (at most [`MAX_SCENARIO_BYTES`]).
    pub fn from_file(path: &Path) -> Result<Self, ScenarioError> {
        let text =
            read_limited(path, MAX_SCENARIO_BYTES).map_err(|source| ScenarioError::Read {
                path: path.to_path_buf(),
                source,
            })?;
        Self::parse(&text, &path.display().to_string())
    }

    /// Parses and validates scenario text; `origin` names it in errors.
    pub fn parse(text: &str, origin: &str) -> Result<Self, ScenarioError> {
        let scenario: Scenario = toml::from_str(text).map_err(|e| ScenarioError::Parse {
            origin: origin.to_string(),
            message: e.to_string().trim_end().to_string(),
        })?;
        scenario.validate(origin)?;
        Ok(scenario)
    }

    /// Serializes the resolved scenario (for handing it to child processes).
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a validated scenario serializes")
    }

    /// Checks every field this crate understands; `origin` names the source in errors.
    pub fn validate(&self, origin: &str) -> Result<(), ScenarioError> {
        let invalid = |field: &str, message: String| ScenarioError::Invalid {
            origin: origin.to_string(),
            field: field.to_string(),
            message,
        };
        let run = &self.run;
        let positive = |field: &str, value: f64| -> Result<(), ScenarioError> {
            if value.is_finite() && value > 0.0 {
                Ok(())
            } else {
                Err(invalid(
                    field,
                    format!("must be a finite number > 0 (got {value})"),
                ))
            }
        };
        positive("run.rate_hz", run.rate_hz)?;
        if run.rate_hz > MAX_RATE_HZ {
            return Err(invalid(
                "run.rate_hz",
                format!("must be at most {MAX_RATE_HZ} Hz (got {})", run.rate_hz),
            ));
        }
        positive("run.duration_s", run.duration_s)?;
        if (run.duration_s * run.rate_hz).round() < 1.0 {
            return Err(invalid(
                "run.duration_s",
                format!(
                    "gives no cycle at {} Hz ({} s is shorter than half a period)",
                    run.rate_hz, run.duration_s
                ),
            ));
        }
        if run.duration_s * run.rate_hz > 1e9 {
            return Err(invalid(
                "run.duration_s",
                format!(
                    "gives {:.0} cycles at {} Hz; at most 1e9 cycles per run",
                    run.duration_s * run.rate_hz,
                    run.rate_hz
                ),
            ));
        }
        if !(run.deadline_fraction > 0.0 && run.deadline_fraction <= 1.0) {
            return Err(invalid(
                "run.deadline_fraction",
                format!("must be in (0, 1] (got {})", run.deadline_fraction),
            ));
        }
        let period_us = 1e6 / run.rate_hz;
        if !(run.virtual_latency_us >= 0.0 && run.virtual_latency_us <= period_us) {
            return Err(invalid(
                "run.virtual_latency_us",
                format!(
                    "must be between 0 and one period ({period_us} us) (got {})",
                    run.virtual_latency_us
                ),
            ));
        }
        positive("run.startup_timeout_s", run.startup_timeout_s)?;
        if run.startup_timeout_s > MAX_STARTUP_TIMEOUT_S {
            return Err(invalid(
                "run.startup_timeout_s",
                format!(
                    "must be at most {MAX_STARTUP_TIMEOUT_S} s (got {})",
                    run.startup_timeout_s
                ),
            ));
        }
        if run.spin_tail_us > 1_000_000 {
            return Err(invalid(
                "run.spin_tail_us",
                format!("must be at most 1000000 us (got {})", run.spin_tail_us),
            ));
        }
        if let Some(instance) = &run.instance {
            crate::names::validate_instance(instance).map_err(|m| invalid("run.instance", m))?;
        }
        if let Some(p) = run.rt.fifo_priority {
            if !(1..=99).contains(&p) {
                return Err(invalid(
                    "run.rt.fifo_priority",
                    format!("must be 1..=99 (got {p})"),
                ));
            }
        }

        let plant = &self.plant;
        if !(1..=1000).contains(&plant.substeps) {
            return Err(invalid(
                "plant.substeps",
                format!("must be 1..=1000 (got {})", plant.substeps),
            ));
        }
        positive("plant.encoder_resolution_m", plant.encoder_resolution_m)?;
        positive("plant.bus_voltage_v", plant.bus_voltage_v)?;
        if !(plant.current_noise_a.is_finite() && plant.current_noise_a >= 0.0) {
            return Err(invalid(
                "plant.current_noise_a",
                format!(
                    "must be a finite number >= 0 (got {})",
                    plant.current_noise_a
                ),
            ));
        }
        if plant.measurement_delay_cycles > 1000 {
            return Err(invalid(
                "plant.measurement_delay_cycles",
                format!(
                    "must be at most 1000 (got {})",
                    plant.measurement_delay_cycles
                ),
            ));
        }
        if let Some(pos) = plant.load_position_m {
            if !pos.is_finite() {
                return Err(invalid(
                    "plant.load_position_m",
                    format!("must be finite (got {pos})"),
                ));
            }
        }

        if let Some(can) = &self.can {
            let name = &can.interface;
            if name.is_empty()
                || name.len() > MAX_INTERFACE_NAME
                || !name
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-' || c == '.')
            {
                return Err(invalid(
                    "can.interface",
                    format!(
                        "must be a network interface name of 1 to {MAX_INTERFACE_NAME} letters, digits, '_', '-' or '.' (got {name:?})"
                    ),
                ));
            }
            if !(1..=1_000_000).contains(&can.bitrate) {
                return Err(invalid(
                    "can.bitrate",
                    format!(
                        "must be 1..=1000000 bit/s (classical CAN) (got {})",
                        can.bitrate
                    ),
                ));
            }
            if let Some(instance) = run.instance.as_ref().filter(|i| i.len() > 60) {
                return Err(invalid(
                    "run.instance",
                    format!(
                        "a run over CAN needs at most 60 characters (the master's instance adds \"-bus\"); got {}",
                        instance.len()
                    ),
                ));
            }
            if self.remote.is_some() {
                return Err(invalid(
                    "can",
                    "a run over CAN cannot also have [remote] controllers (Zenoh)".to_string(),
                ));
            }
            if self.controllers.len() != 1 {
                return Err(invalid(
                    "can",
                    format!(
                        "a run over CAN has exactly one [[controller]] (its drives are the bus's nodes); the scenario has {}",
                        self.controllers.len()
                    ),
                ));
            }
        }
        if self.controllers.is_empty() {
            return Err(invalid(
                "controller",
                "is missing: a scenario needs at least one [[controller]]".to_string(),
            ));
        }
        if let Some(nominal) = &self.nominal {
            for (field, factor) in &nominal.scale {
                let value = factor.as_float().or(factor.as_integer().map(|i| i as f64));
                if !value.is_some_and(|v| v.is_finite() && v > 0.0) {
                    return Err(invalid(
                        &format!("nominal.scale.{field}"),
                        format!("must be a finite factor > 0 (got {factor})"),
                    ));
                }
            }
        }

        if let Some(remote) = &self.remote {
            self.validate_remote(remote, origin)?;
        }

        let mut owned = 0u32;
        let mut ids = Vec::new();
        for (idx, c) in self.controllers.iter().enumerate() {
            let field = |name: &str| format!("controller[{idx}].{name}");
            if ids.contains(&c.id) {
                return Err(invalid(
                    &field("id"),
                    format!("{} is used by another controller", c.id),
                ));
            }
            ids.push(c.id);
            if c.drives.is_empty() {
                return Err(invalid(
                    &field("drives"),
                    "must name at least one drive".into(),
                ));
            }
            if c.is_external() {
                if c.command.is_empty() != c.attach {
                    return Err(invalid(
                        &field("command"),
                        "law \"external\" needs either `command = [PROGRAM, ARGS...]` (hil run \
                         starts it) or `attach = true` (you start it), not both"
                            .into(),
                    ));
                }
                if c.command.first().is_some_and(|p| p.is_empty()) {
                    return Err(invalid(&field("command"), "names an empty program".into()));
                }
                if let Some(key) = c.params.keys().next() {
                    return Err(invalid(
                        &field(key),
                        "is a law parameter; an external controller takes its parameters from \
                         its own command line or `env`"
                            .into(),
                    ));
                }
            } else if !c.command.is_empty() || c.cwd.is_some() || !c.env.is_empty() || c.attach {
                return Err(invalid(
                    &field("command"),
                    format!(
                        "command, cwd, env and attach are for law = \"external\" (this one is {:?})",
                        c.law
                    ),
                ));
            }
            for &d in &c.drives {
                if d >= MAX_DRIVES {
                    return Err(invalid(
                        &field("drives"),
                        format!("names drive {d}; drives are 0..{MAX_DRIVES}"),
                    ));
                }
                if owned & (1 << d) != 0 {
                    return Err(invalid(
                        &field("drives"),
                        format!("names drive {d}, which another controller already owns"),
                    ));
                }
                owned |= 1 << d;
            }
        }
        Ok(())
    }

    fn validate_remote(&self, remote: &RemoteConfig, origin: &str) -> Result<(), ScenarioError> {
        let invalid = |field: &str, message: String| ScenarioError::Invalid {
            origin: origin.to_string(),
            field: format!("remote.{field}"),
            message,
        };
        if remote.controllers.is_empty() {
            return Err(invalid(
                "controllers",
                "must name at least one controller id".into(),
            ));
        }
        for (idx, id) in remote.controllers.iter().enumerate() {
            if !self.controllers.iter().any(|c| c.id == *id) {
                let known: Vec<String> =
                    self.controllers.iter().map(|c| c.id.to_string()).collect();
                return Err(invalid(
                    "controllers",
                    format!("names controller {id}, which the scenario does not have (its controllers: {})", known.join(", ")),
                ));
            }
            if remote.controllers[..idx].contains(id) {
                return Err(invalid(
                    "controllers",
                    format!("names controller {id} twice"),
                ));
            }
        }
        if remote.mode != "peer" && remote.mode != "client" {
            return Err(invalid(
                "mode",
                format!("must be \"peer\" or \"client\" (got {:?})", remote.mode),
            ));
        }
        if remote.listen.is_empty() && remote.connect.is_empty() && !remote.multicast_scouting {
            return Err(invalid(
                "listen",
                "and remote.connect are both empty and multicast scouting is off: the two sides cannot meet".into(),
            ));
        }
        for (field, endpoints) in [("listen", &remote.listen), ("connect", &remote.connect)] {
            if let Some(bad) = endpoints
                .iter()
                .find(|e| !e.contains('/') || e.ends_with('/'))
            {
                return Err(invalid(field, format!("{bad:?} is not a Zenoh endpoint (PROTOCOL/ADDRESS, e.g. tcp/192.0.2.1:7447)")));
            }
        }
        Ok(())
    }

    /// Whether controller `id` runs on another host (`[remote] controllers`).
    pub fn is_remote(&self, id: u32) -> bool {
        self.remote
            .as_ref()
            .is_some_and(|r| r.controllers.contains(&id))
    }

    /// The wait strategy of controller `index` (its own `wait`, else `run.controller_wait`),
    /// with `auto` resolved for this scenario's controllers on `n_cpus` CPUs of this
    /// machine (its RT throttling read from `/proc`: [`Scenario::controller_wait_on`]).
    pub fn controller_wait(&self, index: usize, n_cpus: usize) -> WaitStrategy {
        self.controller_wait_on(index, n_cpus, crate::clock::rt_throttle())
    }

    /// One warning per controller that runs SCHED_FIFO under RT throttling (`rt_throttle`:
    /// the share of each second SCHED_FIFO tasks may run) with a wait that keeps it awake for
    /// at least that share of each period: the kernel stops it for the rest of each second,
    /// a run of deadline misses every second (`auto` avoids it:
    /// [`Scenario::controller_wait_on`]). Realtime runs only.
    pub fn wait_warnings(&self, n_cpus: usize, rt_throttle: Option<f64>) -> Vec<String> {
        let Some(share) = rt_throttle else {
            return Vec::new();
        };
        if self.run.mode != Mode::Realtime {
            return Vec::new();
        }
        let period_ns = crate::clock::period_ns(self.run.rate_hz);
        (0..self.controllers.len())
            .filter_map(|index| {
                let wait = self.controller_wait_on(index, n_cpus, rt_throttle);
                let awake_ns = match wait {
                    WaitStrategy::Spin => u64::MAX,
                    WaitStrategy::Block => 0,
                    WaitStrategy::SpinThenBlock { spin_us } => spin_us.saturating_mul(1000),
                    WaitStrategy::Predictive { guard_us, .. } => guard_us.saturating_mul(1000),
                };
                self.spins_past_throttle(awake_ns, rt_throttle).then(|| {
                    format!(
                        "controller[{index}] (id {}): wait {wait} spins through (nearly) every \
                         {} us period at {} Hz under SCHED_FIFO, and RT throttling stops \
                         SCHED_FIFO tasks after {:.0} % of each second: a run of deadline \
                         misses every second (`auto`, or a predictive guard well under the \
                         period, sleeps part of each period; or `sysctl \
                         kernel.sched_rt_runtime_us=-1` on a machine whose loop CPUs are \
                         isolated)",
                        self.controllers[index].id,
                        period_ns / 1000,
                        self.run.rate_hz,
                        100.0 * share
                    )
                })
            })
            .collect()
    }

    /// [`Scenario::controller_wait`] on a machine whose kernel lets SCHED_FIFO tasks run
    /// `rt_throttle` of each second (`None`: no throttling).
    ///
    /// Where `auto` spins ([`AUTO_WAIT_SPINNING`]), the controllers run SCHED_FIFO
    /// (`run.rt.fifo_priority`) under RT throttling, and the spinning guard is at least the
    /// share of the period that throttling lets them run (from about 6.3 kHz at 95 %), the
    /// guard is `run.spin_tail_us` (at most the spinning guard): the controller wakes as
    /// early before the expected Sample as the plant wakes before its tick, so it sleeps
    /// part of every period like the plant. With the 150 us guard it never slept at 10 kHz
    /// and above, used its CPU all the time, and the kernel stopped it for 50 ms of each
    /// second (measured: miss rate 3.2e-2 at 10 kHz and 3.6e-2 at 20 kHz, a fault stop
    /// after 1000 misses in a row).
    pub fn controller_wait_on(
        &self,
        index: usize,
        n_cpus: usize,
        rt_throttle: Option<f64>,
    ) -> WaitStrategy {
        let wait = self
            .controllers
            .get(index)
            .and_then(|c| c.wait)
            .unwrap_or(self.run.controller_wait);
        let strategy = wait.resolve(self.controllers.len(), n_cpus);
        match (wait, strategy) {
            (ControllerWait::Auto, WaitStrategy::Predictive { guard_us, spin_us })
                if self.spins_past_throttle(guard_us.saturating_mul(1000), rt_throttle) =>
            {
                WaitStrategy::Predictive {
                    guard_us: guard_us.min(self.run.spin_tail_us),
                    spin_us,
                }
            }
            _ => strategy,
        }
    }

    /// Whether a controller awake `awake_ns` of every period runs longer than RT throttling
    /// lets a SCHED_FIFO task (`rt_throttle` of each second): it runs SCHED_FIFO
    /// (`run.rt.fifo_priority`), the kernel throttles, and `awake_ns` is at least that share
    /// of the period.
    fn spins_past_throttle(&self, awake_ns: u64, rt_throttle: Option<f64>) -> bool {
        let Some(share) = rt_throttle else {
            return false;
        };
        self.run.rt.fifo_priority.is_some()
            && awake_ns as f64 >= share * crate::clock::period_ns(self.run.rate_hz) as f64
    }

    /// Number of cycles of the run.
    pub fn n_cycles(&self) -> u64 {
        (self.run.duration_s * self.run.rate_hz).round() as u64
    }

    /// Mask of all drives owned by some controller.
    pub fn owned_drives_mask(&self) -> u32 {
        self.controllers.iter().fold(0, |m, c| m | c.drive_mask())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_scenario_is_valid_and_round_trips_through_toml() {
        let s = Scenario::default_scenario();
        assert_eq!(s.plant.model, "gantry6");
        assert_eq!(s.n_cycles(), 30_000);
        let again = Scenario::parse(&s.to_toml(), "round trip").unwrap();
        assert_eq!(again, s);
        assert_eq!(again.controllers[0].params["r"].as_float(), Some(0.02));
    }

    fn with(replace: &str, by: &str) -> String {
        assert!(DEFAULT_SCENARIO_TOML.contains(replace), "{replace}");
        DEFAULT_SCENARIO_TOML.replacen(replace, by, 1)
    }

    #[test]
    fn a_can_section_is_checked_naming_its_field() {
        let can = |section: &str| format!("{DEFAULT_SCENARIO_TOML}\n[can]\n{section}\n");
        let s = Scenario::parse(&can("interface = \"vcan0\""), "can.toml").unwrap();
        let config = s.can.as_ref().unwrap();
        assert_eq!(
            (config.interface.as_str(), config.bitrate),
            ("vcan0", 1_000_000)
        );
        assert!(!config.emulate_bitrate);
        assert_eq!(Scenario::parse(&s.to_toml(), "again").unwrap(), s);
        for (section, field) in [
            ("interface = \"\"", "can.interface"),
            ("interface = \"can0; rm -rf\"", "can.interface"),
            ("interface = \"a_very_long_name0\"", "can.interface"),
            ("interface = \"vcan0\"\nbitrate = 0", "can.bitrate"),
            ("interface = \"vcan0\"\nbitrate = 2000000", "can.bitrate"),
            ("interface = \"vcan0\"\nbaud = 5", "baud"),
            ("bitrate = 500000", "interface"),
        ] {
            let error = Scenario::parse(&can(section), "can.toml")
                .unwrap_err()
                .to_string();
            assert!(error.contains(field), "{section}: {error}");
        }
    }

    #[test]
    fn bad_values_are_reported_with_file_and_field() {
        let cases = [
            ("rate_hz = 10000.0", "rate_hz = -5.0", "run.rate_hz"),
            ("duration_s = 3.0", "duration_s = nan", "run.duration_s"),
            (
                "deadline_fraction = 0.8",
                "deadline_fraction = 1.5",
                "run.deadline_fraction",
            ),
            ("substeps = 4", "substeps = 0", "plant.substeps"),
            ("drives = [0, 1]", "drives = [0, 7]", "controller[0].drives"),
            (
                "miss_policy = \"hold-last\"",
                "miss_policy = \"pray\"",
                "miss_policy",
            ),
            ("mode = \"lockstep\"", "mode = \"fast\"", "mode"),
            ("seed = 1", "seed = 1\nspeed = 2", "speed"),
            // Numbers that would overflow a nanosecond timer or give no run at all.
            (
                "startup_timeout_s = 20.0",
                "startup_timeout_s = 1e12",
                "run.startup_timeout_s",
            ),
            (
                "startup_timeout_s = 20.0",
                "startup_timeout_s = inf",
                "run.startup_timeout_s",
            ),
            ("duration_s = 3.0", "duration_s = 1e-6", "run.duration_s"),
            (
                "spin_tail_us = 40",
                "spin_tail_us = 99999999999",
                "run.spin_tail_us",
            ),
            (
                "plant_wait = \"spin-then-block:200\"",
                "plant_wait = \"spin-then-block:18446744073709551615\"",
                "plant_wait",
            ),
        ];
        for (from, to, field) in cases {
            let err = Scenario::parse(&with(from, to), "my.toml")
                .unwrap_err()
                .to_string();
            assert!(err.starts_with("my.toml"), "{err}");
            assert!(err.contains(field), "{field} not in: {err}");
        }
    }

    #[test]
    fn a_nominal_section_round_trips_and_its_factors_must_be_positive() {
        let text =
            format!("{DEFAULT_SCENARIO_TOML}\n[nominal]\nscale = {{ mass_crossbeam_kg = 1.2 }}\n");
        let s = Scenario::parse(&text, "n.toml").unwrap();
        let nominal = s.nominal.as_ref().unwrap();
        assert_eq!(nominal.params_file, None);
        assert_eq!(nominal.scale["mass_crossbeam_kg"].as_float(), Some(1.2));
        assert_eq!(Scenario::parse(&s.to_toml(), "again").unwrap(), s);
        assert_eq!(Scenario::default_scenario().nominal, None);
        let bad =
            format!("{DEFAULT_SCENARIO_TOML}\n[nominal]\nscale = {{ mass_crossbeam_kg = -1.0 }}\n");
        let err = Scenario::parse(&bad, "n.toml").unwrap_err().to_string();
        assert!(err.contains("nominal.scale.mass_crossbeam_kg"), "{err}");
    }

    #[test]
    fn a_remote_section_names_controllers_of_the_scenario_and_zenoh_endpoints() {
        let text = format!("{DEFAULT_SCENARIO_TOML}\n[remote]\ncontrollers = [1]\n");
        let s = Scenario::parse(&text, "r.toml").unwrap();
        assert_eq!(s.remote, Some(RemoteConfig::new(vec![1])));
        assert!(s.is_remote(1) && !s.is_remote(2));
        assert_eq!(Scenario::parse(&s.to_toml(), "again").unwrap(), s);
        assert_eq!(Scenario::default_scenario().remote, None);
        for (extra, field) in [
            ("controllers = [7]", "remote.controllers"),
            ("controllers = []", "remote.controllers"),
            ("controllers = [1]\nmode = \"router\"", "remote.mode"),
            ("controllers = [1]\nlisten = [\"7447\"]", "remote.listen"),
            ("controllers = [1]\nlisten = []", "remote.listen"),
            ("controllers = [1]\nport = 1", "port"),
        ] {
            let text = format!("{DEFAULT_SCENARIO_TOML}\n[remote]\n{extra}\n");
            let err = Scenario::parse(&text, "r.toml").unwrap_err().to_string();
            assert!(err.contains(field), "{field} not in: {err}");
        }
    }

    #[test]
    fn expectations_are_kept_as_tables_and_round_trip_through_toml() {
        let text = format!(
            "{DEFAULT_SCENARIO_TOML}\n[[expect]]\nmetric = \"max_sync_error_mm\"\nop = \"<=\"\nlimit = 0.8\n\n\
             [[expect]]\nmetric = \"rise_time_s\"\naxis = \"y1\"\nop = \"<\"\nlimit = 0.1\nwindow_s = [0.9, 2.0]\n"
        );
        let s = Scenario::parse(&text, "e.toml").unwrap();
        assert_eq!(s.expectations.len(), 2);
        assert_eq!(s.expectations[1]["axis"].as_str(), Some("y1"));
        assert_eq!(Scenario::parse(&s.to_toml(), "again").unwrap(), s);
        // Without expectations the resolved scenario has no `expect` key at all.
        assert!(!Scenario::default_scenario().to_toml().contains("expect"));
    }

    #[test]
    fn two_controllers_may_not_own_the_same_drive() {
        let text = format!(
            "{DEFAULT_SCENARIO_TOML}\n[[controller]]\nid = 2\nlaw = \"pid\"\ndrives = [1]\n"
        );
        let err = Scenario::parse(&text, "x.toml").unwrap_err().to_string();
        assert!(err.contains("controller[1].drives"), "{err}");
        assert!(err.contains("already owns"), "{err}");
    }

    #[test]
    fn auto_controller_wait_spins_only_when_every_process_has_a_cpu() {
        let spinning = AUTO_WAIT_SPINNING;
        let auto = ControllerWait::Auto;
        assert_eq!(auto.resolve(1, 2), spinning);
        assert_eq!(auto.resolve(2, 2), WaitStrategy::Block);
        assert_eq!(auto.resolve(3, 4), spinning);
        assert_eq!(auto.resolve(4, 4), WaitStrategy::Block);
        // An explicit strategy is kept whatever the machine.
        let spin = ControllerWait::parse("spin").unwrap();
        assert_eq!(spin.resolve(4, 1), WaitStrategy::Spin);
        let mut s = Scenario::default_scenario();
        assert_eq!(s.run.controller_wait, ControllerWait::Auto);
        assert_eq!(s.controller_wait(0, 2), spinning);
        s.controllers[0].wait = Some(ControllerWait::Fixed(WaitStrategy::Block));
        assert_eq!(s.controller_wait(0, 64), WaitStrategy::Block);
    }

    #[test]
    fn auto_under_rt_throttling_wakes_the_controller_as_early_as_the_plants_spin_tail() {
        let mut s = Scenario::default_scenario();
        let throttled = Some(0.95);
        // The normal scheduler is not throttled: the spinning guard stays.
        assert_eq!(s.controller_wait_on(0, 2, throttled), AUTO_WAIT_SPINNING);
        s.run.rt.fifo_priority = Some(80);
        s.run.spin_tail_us = 40;
        let short = WaitStrategy::Predictive {
            guard_us: 40,
            spin_us: 300,
        };
        assert_eq!(s.controller_wait_on(0, 2, throttled), short);
        // Where the guard leaves more than the throttled share of the period asleep (5 kHz:
        // 150 of 200 us awake, under 95 %), it stays; just past it, it does not.
        s.run.rate_hz = 5_000.0;
        assert_eq!(s.controller_wait_on(0, 2, throttled), AUTO_WAIT_SPINNING);
        s.run.rate_hz = 6_500.0;
        assert_eq!(s.controller_wait_on(0, 2, throttled), short);
        s.run.rate_hz = 10_000.0;
        // No throttling (sched_rt_runtime_us = -1), or more processes than CPUs: as before.
        assert_eq!(s.controller_wait_on(0, 2, None), AUTO_WAIT_SPINNING);
        assert_eq!(s.controller_wait_on(0, 1, throttled), WaitStrategy::Block);
        // A tail longer than the guard keeps the guard.
        s.run.spin_tail_us = 500;
        assert_eq!(s.controller_wait_on(0, 2, throttled), AUTO_WAIT_SPINNING);
        // A strategy the scenario names is kept whatever the machine.
        s.run.spin_tail_us = 40;
        s.run.controller_wait = ControllerWait::Fixed(AUTO_WAIT_SPINNING);
        assert_eq!(s.controller_wait_on(0, 2, throttled), AUTO_WAIT_SPINNING);
    }

    #[test]
    fn a_controller_that_spins_through_every_period_under_rt_throttling_is_warned_about() {
        let mut s = Scenario::default_scenario();
        s.run.mode = Mode::Realtime;
        s.run.rate_hz = 10_000.0;
        s.run.rt.fifo_priority = Some(80);
        let throttled = Some(0.95);
        // `auto` sleeps part of each period under throttling: nothing to say.
        assert!(s.wait_warnings(2, throttled).is_empty());
        s.run.controller_wait = ControllerWait::Fixed(AUTO_WAIT_SPINNING);
        let warnings = s.wait_warnings(2, throttled);
        assert_eq!(warnings.len(), 1, "{warnings:?}");
        assert!(
            warnings[0].starts_with(
                "controller[0] (id 1): wait predictive:150:300 spins through (nearly) every 100 us period"
            ),
            "{warnings:?}"
        );
        assert!(warnings[0].contains("95 %"), "{warnings:?}");
        // A guard shorter than the period sleeps; at 5 kHz 150 us is.
        s.run.rate_hz = 5_000.0;
        assert!(s.wait_warnings(2, throttled).is_empty());
        s.run.controller_wait = ControllerWait::Fixed(WaitStrategy::Spin);
        assert_eq!(s.wait_warnings(2, throttled).len(), 1);
        // No throttling, the normal scheduler, or lockstep: nothing is stopped.
        assert!(s.wait_warnings(2, None).is_empty());
        s.run.rt.fifo_priority = None;
        assert!(s.wait_warnings(2, throttled).is_empty());
        s.run.rt.fifo_priority = Some(80);
        s.run.mode = Mode::Lockstep;
        assert!(s.wait_warnings(2, throttled).is_empty());
    }

    #[test]
    fn wait_strategies_are_parsed_when_the_scenario_is_loaded_and_written_back_as_text() {
        let text = with(
            "plant_wait = \"spin-then-block:200\"\ncontroller_wait = \"auto\"",
            "plant_wait = \"spin\"\ncontroller_wait = \"predictive:20:40\"",
        );
        let s = Scenario::parse(&text, "w.toml").unwrap();
        assert_eq!(s.run.plant_wait, WaitStrategy::Spin);
        assert_eq!(
            s.run.controller_wait,
            ControllerWait::Fixed(WaitStrategy::Predictive {
                guard_us: 20,
                spin_us: 40
            })
        );
        let toml = s.to_toml();
        assert!(
            toml.contains("controller_wait = \"predictive:20:40\""),
            "{toml}"
        );
        assert_eq!(Scenario::parse(&toml, "again").unwrap(), s);
        for (field, from, to) in [
            (
                "plant_wait",
                "plant_wait = \"spin-then-block:200\"",
                "plant_wait = \"poll\"",
            ),
            (
                "controller_wait",
                "controller_wait = \"auto\"",
                "controller_wait = \"predictive:x\"",
            ),
        ] {
            let err = Scenario::parse(&with(from, to), "w.toml")
                .unwrap_err()
                .to_string();
            assert!(err.starts_with("w.toml"), "{err}");
            assert!(err.contains(field), "{field} not in: {err}");
        }
    }
}
