//! What a controller needs to know to join a run: instance, controller id, drives, wait
//! strategy, mode and rate, startup timeout, encoder resolution, and the resolved scenario.
//!
//! `hil run` hands it to a controller it starts (`law = "external"`) in environment
//! variables, and prints them for a controller the user starts (`attach = true`):
//!
//! | variable | meaning |
//! | --- | --- |
//! | `GANTRY_HIL_INSTANCE` | instance name (required) |
//! | `GANTRY_HIL_CONTROLLER_ID` | the `[[controller]] id` (required) |
//! | `GANTRY_HIL_DRIVES` | drives it owns, comma-separated (required) |
//! | `GANTRY_HIL_WAIT` | wait strategy (`block`, `predictive:150:300`, ...; default `block`) |
//! | `GANTRY_HIL_MODE` | `lockstep` or `realtime` (default `lockstep`) |
//! | `GANTRY_HIL_RATE_HZ` | cycle rate [Hz] (default 10000) |
//! | `GANTRY_HIL_PERIOD_NS` | cycle period [ns], the one the plant steps (set with the rate) |
//! | `GANTRY_HIL_STARTUP_TIMEOUT_S` | how long to wait for the plant [s] (default 20) |
//! | `GANTRY_HIL_ENCODER_RESOLUTION_M` | length of one encoder count [m] (default 1e-7) |
//! | `GANTRY_HIL_SCENARIO` | path of the resolved scenario TOML (optional) |

use std::path::PathBuf;
use std::time::Duration;

use runtime::scenario::{Mode, Scenario};
use runtime::wait::WaitStrategy;
use runtime::wire::MAX_DRIVES;

/// `GANTRY_HIL_INSTANCE`.
pub const ENV_INSTANCE: &str = "GANTRY_HIL_INSTANCE";
/// `GANTRY_HIL_CONTROLLER_ID`.
pub const ENV_CONTROLLER_ID: &str = "GANTRY_HIL_CONTROLLER_ID";
/// `GANTRY_HIL_DRIVES`.
pub const ENV_DRIVES: &str = "GANTRY_HIL_DRIVES";
/// `GANTRY_HIL_WAIT`.
pub const ENV_WAIT: &str = "GANTRY_HIL_WAIT";
/// `GANTRY_HIL_MODE`.
pub const ENV_MODE: &str = "GANTRY_HIL_MODE";
/// `GANTRY_HIL_RATE_HZ`.
pub const ENV_RATE_HZ: &str = "GANTRY_HIL_RATE_HZ";
/// `GANTRY_HIL_PERIOD_NS` (derived from the rate; given so that every language uses the
/// same integer period, not its own rounding of `1e9 / rate`).
pub const ENV_PERIOD_NS: &str = "GANTRY_HIL_PERIOD_NS";
/// `GANTRY_HIL_STARTUP_TIMEOUT_S`.
pub const ENV_STARTUP_TIMEOUT_S: &str = "GANTRY_HIL_STARTUP_TIMEOUT_S";
/// `GANTRY_HIL_ENCODER_RESOLUTION_M`.
pub const ENV_ENCODER_RESOLUTION_M: &str = "GANTRY_HIL_ENCODER_RESOLUTION_M";
/// `GANTRY_HIL_SCENARIO`.
pub const ENV_SCENARIO: &str = "GANTRY_HIL_SCENARIO";

/// A configuration value that is missing or wrong, naming the variable or field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{name}: {message}")]
pub struct ConfigError {
    /// The variable or field.
    pub name: String,
    /// What is wrong.
    pub message: String,
}

fn config_error(name: &str, message: String) -> ConfigError {
    ConfigError {
        name: name.to_string(),
        message,
    }
}

/// How a controller joins a run.
#[derive(Debug, Clone, PartialEq)]
pub struct Config {
    /// Instance name.
    pub instance: String,
    /// Controller id (the scenario's `[[controller]] id`).
    pub controller_id: u32,
    /// Drives the controller owns.
    pub drives: Vec<usize>,
    /// How it waits for samples.
    pub wait: WaitStrategy,
    /// Lockstep or realtime (the predictive wait expects samples a period apart in realtime).
    pub mode: Mode,
    /// Cycle rate [Hz].
    pub rate_hz: f64,
    /// The run's `run.startup_timeout_s`: how long to wait for the plant's services; a
    /// sample is waited for longer ([`Config::plant_silence_limit`]).
    pub startup_timeout: Duration,
    /// Length of one encoder count [m].
    pub encoder_resolution_m: f64,
    /// The resolved scenario of the run, if known.
    pub scenario: Option<PathBuf>,
}

impl Config {
    /// A configuration for `instance` as controller `controller_id` owning `drives`, with
    /// the defaults of the variables' table (block, lockstep, 10 kHz, 20 s, 0.1 um).
    pub fn new(instance: &str, controller_id: u32, drives: &[usize]) -> Self {
        Self {
            instance: instance.to_string(),
            controller_id,
            drives: drives.to_vec(),
            wait: WaitStrategy::Block,
            mode: Mode::Lockstep,
            rate_hz: 10_000.0,
            startup_timeout: Duration::from_secs(20),
            encoder_resolution_m: 1e-7,
            scenario: None,
        }
    }

    /// Controller `index` of `scenario` on `instance`, with the wait strategy the scenario
    /// resolves for this machine.
    pub fn for_scenario(scenario: &Scenario, index: usize, instance: &str) -> Option<Self> {
        let c = scenario.controllers.get(index)?;
        Some(Self {
            instance: instance.to_string(),
            controller_id: c.id,
            drives: c.drives.clone(),
            wait: scenario.controller_wait(index, runtime::clock::online_cpus()),
            mode: scenario.run.mode,
            rate_hz: scenario.run.rate_hz,
            startup_timeout: Duration::from_secs_f64(scenario.run.startup_timeout_s),
            encoder_resolution_m: scenario.plant.encoder_resolution_m,
            scenario: None,
        })
    }

    /// Reads the `GANTRY_HIL_*` variables (see the module docs); an error names the variable.
    pub fn from_env() -> Result<Self, ConfigError> {
        Self::from_vars(|name| std::env::var(name).ok())
    }

    /// [`Config::from_env`] over any source of variables (tests, the C API).
    pub fn from_vars(var: impl Fn(&str) -> Option<String>) -> Result<Self, ConfigError> {
        let required = |name: &str| {
            var(name).ok_or_else(|| {
                config_error(
                    name,
                    "is not set (hil run sets it for the controllers it starts, and prints it \
                     for attached ones)"
                        .to_string(),
                )
            })
        };
        let instance = required(ENV_INSTANCE)?;
        let controller_id = parse(ENV_CONTROLLER_ID, &required(ENV_CONTROLLER_ID)?)?;
        let drives = parse_drives(&required(ENV_DRIVES)?)?;
        let mut config = Self::new(&instance, controller_id, &drives);
        if let Some(text) = var(ENV_WAIT) {
            config.wait = WaitStrategy::parse(&text).map_err(|m| config_error(ENV_WAIT, m))?;
        }
        if let Some(text) = var(ENV_MODE) {
            config.mode = text.parse().map_err(|m| config_error(ENV_MODE, m))?;
        }
        if let Some(text) = var(ENV_RATE_HZ) {
            config.rate_hz = runtime::scenario::parse_rate_hz(&text)
                .map_err(|m| config_error(ENV_RATE_HZ, m))?;
        }
        if let Some(text) = var(ENV_STARTUP_TIMEOUT_S) {
            let seconds: f64 = parse(ENV_STARTUP_TIMEOUT_S, &text)?;
            if !(seconds.is_finite()
                && seconds > 0.0
                && seconds <= runtime::scenario::MAX_STARTUP_TIMEOUT_S)
            {
                return Err(config_error(
                    ENV_STARTUP_TIMEOUT_S,
                    format!(
                        "must be in (0, {}] s (got {text})",
                        runtime::scenario::MAX_STARTUP_TIMEOUT_S
                    ),
                ));
            }
            config.startup_timeout = Duration::from_secs_f64(seconds);
        }
        if let Some(text) = var(ENV_ENCODER_RESOLUTION_M) {
            let resolution: f64 = parse(ENV_ENCODER_RESOLUTION_M, &text)?;
            if !(resolution.is_finite() && resolution > 0.0) {
                return Err(config_error(
                    ENV_ENCODER_RESOLUTION_M,
                    format!("must be a length > 0 (got {text})"),
                ));
            }
            config.encoder_resolution_m = resolution;
        }
        config.scenario = var(ENV_SCENARIO).map(PathBuf::from);
        config.check()?;
        Ok(config)
    }

    /// The variables that hand this configuration to a controller process.
    pub fn to_env(&self) -> Vec<(&'static str, String)> {
        let drives: Vec<String> = self.drives.iter().map(|d| d.to_string()).collect();
        let mut vars = vec![
            (ENV_INSTANCE, self.instance.clone()),
            (ENV_CONTROLLER_ID, self.controller_id.to_string()),
            (ENV_DRIVES, drives.join(",")),
            (ENV_WAIT, self.wait.to_string()),
            (ENV_MODE, self.mode.to_string()),
            (ENV_RATE_HZ, self.rate_hz.to_string()),
            (ENV_PERIOD_NS, self.period_ns().to_string()),
            (
                ENV_STARTUP_TIMEOUT_S,
                self.startup_timeout.as_secs_f64().to_string(),
            ),
            (
                ENV_ENCODER_RESOLUTION_M,
                self.encoder_resolution_m.to_string(),
            ),
        ];
        if let Some(path) = &self.scenario {
            vars.push((ENV_SCENARIO, path.display().to_string()));
        }
        vars
    }

    /// Checks the fields (also for a configuration built in code).
    pub fn check(&self) -> Result<(), ConfigError> {
        runtime::names::validate_instance(&self.instance)
            .map_err(|m| config_error("instance", m))?;
        if self.drives.is_empty() {
            return Err(config_error(
                "drives",
                "must name at least one drive".into(),
            ));
        }
        if let Some(d) = self.drives.iter().find(|d| **d >= MAX_DRIVES) {
            return Err(config_error(
                "drives",
                format!("names drive {d}; drives are 0..{MAX_DRIVES}"),
            ));
        }
        Ok(())
    }

    /// Bit mask of the owned drives.
    pub fn drive_mask(&self) -> u32 {
        self.drives.iter().fold(0, |mask, d| mask | (1 << d))
    }

    /// Cycle period [ns].
    pub fn period_ns(&self) -> u64 {
        runtime::clock::period_ns(self.rate_hz)
    }

    /// How long without a sample before the plant counts as silent: longer than the plant's
    /// own longest legitimate pause, so that its verdict (which controller or recorder it
    /// waited for) ends the run, not the controller's
    /// ([`runtime::scenario::plant_silence_limit`]).
    pub fn plant_silence_limit(&self) -> Duration {
        runtime::scenario::plant_silence_limit(self.startup_timeout)
    }
}

fn parse<T: std::str::FromStr>(name: &str, text: &str) -> Result<T, ConfigError> {
    text.trim()
        .parse()
        .map_err(|_| config_error(name, format!("{text:?} is not a valid value")))
}

fn parse_drives(text: &str) -> Result<Vec<usize>, ConfigError> {
    text.split(',')
        .map(|d| parse::<usize>(ENV_DRIVES, d))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_configuration_survives_its_variables_and_a_bad_one_is_named() {
        let mut config = Config::new("run-1", 3, &[0, 2]);
        config.wait = WaitStrategy::Predictive {
            guard_us: 20,
            spin_us: 40,
        };
        config.mode = Mode::Realtime;
        config.rate_hz = 2_000.0;
        config.scenario = Some(PathBuf::from("/run/scenario.toml"));
        let vars: std::collections::BTreeMap<&str, String> = config.to_env().into_iter().collect();
        let back = Config::from_vars(|name| vars.get(name).cloned()).unwrap();
        assert_eq!(back, config);

        let err = Config::from_vars(|name| {
            (name == ENV_DRIVES)
                .then(|| "0,x".to_string())
                .or_else(|| vars.get(name).cloned())
        })
        .unwrap_err();
        assert_eq!(err.name, ENV_DRIVES);
        let err = Config::from_vars(|name| {
            (name != ENV_INSTANCE)
                .then(|| vars.get(name).cloned())
                .flatten()
        })
        .unwrap_err();
        assert!(err.to_string().starts_with(ENV_INSTANCE), "{err}");
    }
}
