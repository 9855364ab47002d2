//! Building a law by name from a scenario's `[[controller]]` parameters.
//!
//! The parameters are the keys of the `[[controller]]` entry other than the process keys
//! (`id`, `law`, `drives`, `wait`), which `runtime::scenario` strips. Each law has a typed
//! parameter struct with `deny_unknown_fields`; every error names the field, e.g.
//! `controller.q: expected 6 weights, got 5`.
//!
//! ```
//! use controllers::factory::{build_law, LawContext};
//! let params: toml::Table = toml::from_str("q = [500, 500, 1, 1, 0.1, 0.1]\nr = 0.02").unwrap();
//! let law = build_law("gslqr", &params, &LawContext::gantry6(1e-4, 1e-7, 0.2)).unwrap();
//! assert_eq!(law.name(), "gslqr");
//! ```

use std::path::PathBuf;

use models::gantry6::{Gantry6Options, Gantry6Params};
use serde::de::DeserializeOwned;
use serde::Deserialize;

use crate::gslqr::{
    design_gslqr, DesignError, Gslqr, GslqrOptions, DEFAULT_OBSERVER_BANDWIDTH_HZ, SEED_Q_DIAG,
    SEED_R,
};
use crate::gslqr_ff::{CouplingModel, GslqrFf, DEFAULT_FF_OBSERVER_BANDWIDTH_HZ, SEED_FF_GAIN};
use crate::law::ControlLaw;
use crate::pid::{Pid, PidGains};
use crate::thrust_allocation::{AllocationGeometry, ThrustAllocation};

/// Every law [`build_law`] knows, as written in scenarios and on the command line.
pub const LAW_NAMES: &[&str] = &[
    "gslqr",
    "gslqr-ff",
    "pid",
    "thrust-allocation",
    "decoupled-k0",
    "decoupled-k1",
    "decoupled-k2",
    "flatness",
];

/// Plant models whose drives 0, 1 are Y1, Y2 and whose encoders 0, 1 are y1, y2: the
/// gantry laws accept these (they design from the seed-000 `gantry6` model).
pub const GANTRY_MODELS: &[&str] = &["gantry6", "hgantry12"];

/// What the controller process knows when it builds its law.
#[derive(Debug, Clone, PartialEq)]
pub struct LawContext {
    /// Controller period [s].
    pub period_s: f64,
    /// Length of one encoder count [m].
    pub encoder_resolution_m: f64,
    /// Plant model name (`gantry6`, `hgantry12`, `stage3`).
    pub model: String,
    /// The plant's load position `l1` [m], if the scenario sets one; the default design
    /// position of the gantry laws.
    pub load_position_m: Option<f64>,
    /// The plant's parameter file; the gantry laws design from it when the model is
    /// `gantry6` (the nominal model equals the simulated one), else from Table 1.
    pub params_file: Option<PathBuf>,
    /// Drives this controller owns.
    pub drives: Vec<usize>,
}

impl LawContext {
    /// Context for the seed-000 gantry with both drives and Table 1 parameters.
    pub fn gantry6(period_s: f64, encoder_resolution_m: f64, l1_m: f64) -> Self {
        Self {
            period_s,
            encoder_resolution_m,
            model: "gantry6".to_string(),
            load_position_m: Some(l1_m),
            params_file: None,
            drives: vec![0, 1],
        }
    }
}

/// Why a law could not be built from its configuration.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LawConfigError {
    /// No law has this name.
    #[error("unknown law `{name}`; known laws: {}", LAW_NAMES.join(", "))]
    UnknownLaw {
        /// Name given.
        name: String,
    },
    /// The parameters do not deserialise (unknown field, wrong type).
    #[error("controller: {message}")]
    Parse {
        /// Deserialiser message naming the field.
        message: String,
    },
    /// A parameter has an invalid value.
    #[error("controller.{field}: {message}")]
    InvalidField {
        /// Field name as in the scenario.
        field: &'static str,
        /// What is wrong, with the value.
        message: String,
    },
    /// The law cannot drive this plant or this set of drives.
    #[error("law `{law}` cannot run here: {reason}")]
    Unsupported {
        /// Law name.
        law: &'static str,
        /// Why (model, drives).
        reason: String,
    },
    /// The plant's parameter file could not be read for the design model.
    #[error("plant.params_file {path}: {message}")]
    ParamsFile {
        /// File.
        path: String,
        /// Loader message.
        message: String,
    },
    /// The LQR design failed.
    #[error("controller: design failed")]
    Design(#[from] DesignError),
}

fn invalid(field: &'static str, message: String) -> LawConfigError {
    LawConfigError::InvalidField { field, message }
}

/// Builds law `law` with parameters `params` for the context `ctx`.
pub fn build_law(
    law: &str,
    params: &toml::Table,
    ctx: &LawContext,
) -> Result<Box<dyn ControlLaw>, LawConfigError> {
    check_context(ctx)?;
    match law {
        "gslqr" => {
            let p: GslqrParams = parse(params)?;
            let design = gantry_design(ctx, "gslqr", p.l1_m)?;
            let options = p.common().validate(ctx)?;
            let q = q_array(&p.q)?;
            let r = check_r(p.r)?;
            let k = design_gslqr(&design.params, design.l1_m, q, r)?;
            Ok(Box::new(Gslqr::new(k, options)))
        }
        "gslqr-ff" => {
            let p: GslqrFfParams = parse(params)?;
            let design = gantry_design(ctx, "gslqr-ff", p.l1_m)?;
            let options = p.common().validate(ctx)?;
            let q = q_array(&p.q)?;
            let r = check_r(p.r)?;
            if !p.ff_gain.is_finite() {
                return Err(invalid(
                    "ff_gain",
                    format!("must be finite (got {})", p.ff_gain),
                ));
            }
            let ff_observer_bandwidth_hz = check_bandwidth(
                "ff_observer_bandwidth_hz",
                p.ff_observer_bandwidth_hz,
                DEFAULT_FF_OBSERVER_BANDWIDTH_HZ,
                ctx,
            )?;
            let k = design_gslqr(&design.params, design.l1_m, q, r)?;
            let coupling = CouplingModel::new(&design.params, design.l1_m);
            Ok(Box::new(GslqrFf::new(
                k,
                options,
                coupling,
                p.ff_gain,
                ff_observer_bandwidth_hz,
            )))
        }
        "pid" => {
            let p: PidParams = parse(params)?;
            let gains = p.gains.validate(ctx)?;
            if ctx.drives.is_empty() {
                return Err(LawConfigError::Unsupported {
                    law: "pid",
                    reason: "the controller owns no drive".to_string(),
                });
            }
            Ok(Box::new(Pid::new(gains)))
        }
        "thrust-allocation" => {
            let p: ThrustAllocationParams = parse(params)?;
            let design = gantry_design(ctx, "thrust-allocation", p.l1_m)?;
            let gains = p.gains().validate(ctx)?;
            let geometry = AllocationGeometry {
                l1_m: design.l1_m,
                l2_m: design.params.beam_length_m - design.l1_m,
                kt1_n_per_a: design.params.force_constant1_n_per_a,
                kt2_n_per_a: design.params.force_constant2_n_per_a,
            };
            Ok(Box::new(ThrustAllocation::new(gains, geometry)))
        }
        "decoupled-k0" => crate::decoupling::build("decoupled-k0", params, ctx),
        "decoupled-k1" => crate::decoupling::build("decoupled-k1", params, ctx),
        "decoupled-k2" => crate::decoupling::build("decoupled-k2", params, ctx),
        "flatness" => crate::flatness::build(params, ctx),
        other => Err(LawConfigError::UnknownLaw {
            name: other.to_string(),
        }),
    }
}

fn check_context(ctx: &LawContext) -> Result<(), LawConfigError> {
    if !(ctx.period_s.is_finite() && ctx.period_s > 0.0) {
        return Err(LawConfigError::Unsupported {
            law: "any",
            reason: format!("controller period must be > 0 (got {} s)", ctx.period_s),
        });
    }
    Ok(())
}

fn parse<T: DeserializeOwned>(params: &toml::Table) -> Result<T, LawConfigError> {
    T::deserialize(toml::Value::Table(params.clone())).map_err(|e| LawConfigError::Parse {
        message: e.message().to_string(),
    })
}

struct GantryDesign {
    params: Gantry6Params,
    l1_m: f64,
}

fn gantry_design(
    ctx: &LawContext,
    law: &'static str,
    l1_override_m: Option<f64>,
) -> Result<GantryDesign, LawConfigError> {
    if !GANTRY_MODELS.contains(&ctx.model.as_str()) {
        return Err(LawConfigError::Unsupported {
            law,
            reason: format!(
                "it controls a dual-drive gantry ({}), not model `{}`",
                GANTRY_MODELS.join(", "),
                ctx.model
            ),
        });
    }
    if !(ctx.drives.contains(&0) && ctx.drives.contains(&1)) {
        return Err(LawConfigError::Unsupported {
            law,
            reason: format!(
                "it commands both gantry drives; the controller must own drives [0, 1] (owns {:?})",
                ctx.drives
            ),
        });
    }
    let params = match (&ctx.params_file, ctx.model.as_str()) {
        (Some(path), "gantry6") => {
            Gantry6Params::from_toml_file(path).map_err(|e| LawConfigError::ParamsFile {
                path: path.display().to_string(),
                message: e.to_string(),
            })?
        }
        _ => Gantry6Params::table1(),
    };
    let l1_m = l1_override_m
        .or(ctx.load_position_m)
        .unwrap_or(Gantry6Options::default().l1_m);
    if !(l1_m.is_finite() && l1_m > 0.0 && l1_m < params.beam_length_m) {
        return Err(invalid(
            "l1_m",
            format!(
                "design load position must lie in (0, {}) m (got {l1_m})",
                params.beam_length_m
            ),
        ));
    }
    Ok(GantryDesign { params, l1_m })
}

fn q_array(q: &[f64]) -> Result<[f64; 6], LawConfigError> {
    if q.len() != 6 {
        return Err(invalid("q", format!("expected 6 weights, got {}", q.len())));
    }
    let mut out = [0.0; 6];
    for (idx, (o, v)) in out.iter_mut().zip(q).enumerate() {
        if !(v.is_finite() && *v >= 0.0) {
            return Err(invalid(
                "q",
                format!("weight {idx} must be finite and >= 0 (got {v})"),
            ));
        }
        *o = *v;
    }
    Ok(out)
}

fn check_r(r: f64) -> Result<f64, LawConfigError> {
    if r.is_finite() && r > 0.0 {
        Ok(r)
    } else {
        Err(invalid("r", format!("must be finite and > 0 (got {r})")))
    }
}

/// Resolves an observer bandwidth: a value the user set must lie in (0, 0.25/T]; when unset
/// the default is used, lowered to 0.2/T at slow rates (300 Hz is out of reach at 1 kHz).
fn check_bandwidth(
    field: &'static str,
    hz: Option<f64>,
    default_hz: f64,
    ctx: &LawContext,
) -> Result<f64, LawConfigError> {
    // The observer poles exp(-2 pi f T) stay well-behaved far below the Nyquist rate;
    // above f T = 0.25 the estimate is mostly quantisation noise.
    let max_hz = 0.25 / ctx.period_s;
    let Some(hz) = hz else {
        return Ok(default_hz.min(0.2 / ctx.period_s));
    };
    if hz.is_finite() && hz > 0.0 && hz <= max_hz {
        Ok(hz)
    } else {
        Err(invalid(
            field,
            format!(
                "must be in (0, {max_hz}] Hz for the {} s period (got {hz})",
                ctx.period_s
            ),
        ))
    }
}

fn check_limit(field: &'static str, v: f64) -> Result<f64, LawConfigError> {
    if v > 0.0 && !v.is_nan() {
        Ok(v)
    } else {
        Err(invalid(field, format!("must be > 0 (got {v})")))
    }
}

fn default_q() -> Vec<f64> {
    SEED_Q_DIAG.to_vec()
}
fn default_r() -> f64 {
    SEED_R
}
fn default_ff_gain() -> f64 {
    SEED_FF_GAIN
}

/// Runtime options shared by `gslqr` and `gslqr-ff`.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
struct LqrRuntime {
    observer_bandwidth_hz: Option<f64>,
    voltage_limit_v: Option<f64>,
}

impl LqrRuntime {
    fn validate(&self, ctx: &LawContext) -> Result<GslqrOptions, LawConfigError> {
        let observer_bandwidth_hz = check_bandwidth(
            "observer_bandwidth_hz",
            self.observer_bandwidth_hz,
            DEFAULT_OBSERVER_BANDWIDTH_HZ,
            ctx,
        )?;
        let voltage_limit_v = match self.voltage_limit_v {
            Some(v) => check_limit("voltage_limit_v", v)?,
            None => f64::INFINITY,
        };
        Ok(GslqrOptions {
            observer_bandwidth_hz,
            voltage_limit_v,
        })
    }
}

/// `law = "gslqr"` parameters.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GslqrParams {
    /// Diagonal of `Q` for `(eps1, eps2, y1', y2', i1, i2)`; seed 000's by default.
    #[serde(default = "default_q")]
    pub q: Vec<f64>,
    /// `R = r I2`; seed 000's 0.02 by default.
    #[serde(default = "default_r")]
    pub r: f64,
    /// Design load position `l1` [m]; the plant's `load_position_m` by default.
    #[serde(default)]
    pub l1_m: Option<f64>,
    /// Velocity observer bandwidth [Hz]; 300 Hz (at most 0.2/T) by default.
    #[serde(default)]
    pub observer_bandwidth_hz: Option<f64>,
    /// Output clamp [V]; none by default (the plant clips to its bus voltage).
    #[serde(default)]
    pub voltage_limit_v: Option<f64>,
}

impl GslqrParams {
    fn common(&self) -> LqrRuntime {
        LqrRuntime {
            observer_bandwidth_hz: self.observer_bandwidth_hz,
            voltage_limit_v: self.voltage_limit_v,
        }
    }
}

/// `law = "gslqr-ff"` parameters: those of `gslqr` plus the feed-forward.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GslqrFfParams {
    /// Diagonal of `Q`.
    #[serde(default = "default_q")]
    pub q: Vec<f64>,
    /// `R = r I2`.
    #[serde(default = "default_r")]
    pub r: f64,
    /// Design load position `l1` [m]; the plant's `load_position_m` by default.
    #[serde(default)]
    pub l1_m: Option<f64>,
    /// Velocity observer bandwidth [Hz]; 300 Hz (at most 0.2/T) by default.
    #[serde(default)]
    pub observer_bandwidth_hz: Option<f64>,
    /// Output clamp [V]; none by default.
    #[serde(default)]
    pub voltage_limit_v: Option<f64>,
    /// Gain on the decoupling forces `f_bc1`, `f_bc2`; seed 000's 0.13 by default.
    #[serde(default = "default_ff_gain")]
    pub ff_gain: f64,
    /// Bandwidth of the acceleration observers [Hz]; 100 Hz (at most 0.2/T) by default.
    #[serde(default)]
    pub ff_observer_bandwidth_hz: Option<f64>,
}

impl GslqrFfParams {
    fn common(&self) -> LqrRuntime {
        LqrRuntime {
            observer_bandwidth_hz: self.observer_bandwidth_hz,
            voltage_limit_v: self.voltage_limit_v,
        }
    }
}

/// PID gains as written in a scenario; defaults are [`PidGains::default`].
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PidGainParams {
    /// Proportional gain [V/m].
    pub kp_v_per_m: f64,
    /// Integral gain [V/(m s)].
    pub ki_v_per_m_s: f64,
    /// Derivative gain on the measured velocity [V s/m].
    pub kd_v_s_per_m: f64,
    /// Output clamp [V].
    pub output_limit_v: f64,
    /// Velocity observer bandwidth [Hz]; the law's default (at most 0.2/T) if unset.
    pub observer_bandwidth_hz: Option<f64>,
}

impl Default for PidGainParams {
    fn default() -> Self {
        let g = PidGains::default();
        Self {
            kp_v_per_m: g.kp_v_per_m,
            ki_v_per_m_s: g.ki_v_per_m_s,
            kd_v_s_per_m: g.kd_v_s_per_m,
            output_limit_v: g.output_limit_v,
            observer_bandwidth_hz: None,
        }
    }
}

impl PidGainParams {
    fn validate(&self, ctx: &LawContext) -> Result<PidGains, LawConfigError> {
        for (field, v) in [
            ("kp_v_per_m", self.kp_v_per_m),
            ("ki_v_per_m_s", self.ki_v_per_m_s),
            ("kd_v_s_per_m", self.kd_v_s_per_m),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(invalid(field, format!("must be finite and >= 0 (got {v})")));
            }
        }
        check_limit("output_limit_v", self.output_limit_v)?;
        let observer_bandwidth_hz = check_bandwidth(
            "observer_bandwidth_hz",
            self.observer_bandwidth_hz,
            PidGains::default().observer_bandwidth_hz,
            ctx,
        )?;
        Ok(PidGains {
            kp_v_per_m: self.kp_v_per_m,
            ki_v_per_m_s: self.ki_v_per_m_s,
            kd_v_s_per_m: self.kd_v_s_per_m,
            output_limit_v: self.output_limit_v,
            observer_bandwidth_hz,
        })
    }
}

/// `law = "pid"` parameters (the same gains on every owned drive).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(transparent)]
pub struct PidParams {
    /// Gains.
    pub gains: PidGainParams,
}

/// `law = "thrust-allocation"` parameters: the centroid loop's PID gains (on the common
/// voltage) and the design load position.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ThrustAllocationParams {
    /// Design load position `l1` [m]; the plant's `load_position_m` by default.
    pub l1_m: Option<f64>,
    /// Proportional gain [V/m].
    pub kp_v_per_m: f64,
    /// Integral gain [V/(m s)].
    pub ki_v_per_m_s: f64,
    /// Derivative gain [V s/m].
    pub kd_v_s_per_m: f64,
    /// Output clamp per drive [V].
    pub output_limit_v: f64,
    /// Velocity observer bandwidth [Hz]; the law's default (at most 0.2/T) if unset.
    pub observer_bandwidth_hz: Option<f64>,
}

impl Default for ThrustAllocationParams {
    fn default() -> Self {
        let g = PidGainParams::default();
        Self {
            l1_m: None,
            kp_v_per_m: g.kp_v_per_m,
            ki_v_per_m_s: g.ki_v_per_m_s,
            kd_v_s_per_m: g.kd_v_s_per_m,
            output_limit_v: g.output_limit_v,
            observer_bandwidth_hz: g.observer_bandwidth_hz,
        }
    }
}

impl ThrustAllocationParams {
    fn gains(&self) -> PidGainParams {
        PidGainParams {
            kp_v_per_m: self.kp_v_per_m,
            ki_v_per_m_s: self.ki_v_per_m_s,
            kd_v_s_per_m: self.kd_v_s_per_m,
            output_limit_v: self.output_limit_v,
            observer_bandwidth_hz: self.observer_bandwidth_hz,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn table(text: &str) -> toml::Table {
        toml::from_str(text).unwrap()
    }

    fn ctx() -> LawContext {
        LawContext::gantry6(1e-4, 1e-7, 0.2)
    }

    fn err(law: &str, params: &str, ctx: &LawContext) -> String {
        match build_law(law, &table(params), ctx) {
            Ok(_) => panic!("{law} with {params:?} was accepted"),
            Err(e) => e.to_string(),
        }
    }

    #[test]
    fn every_listed_law_builds_with_defaults_and_reports_its_name() {
        for &name in LAW_NAMES {
            let mut c = ctx();
            let mut params = toml::Table::new();
            if name.starts_with("decoupled-") {
                c.model = "stage3".to_string();
                c.drives = vec![0, 1, 2];
                if name == "decoupled-k2" {
                    // K_2 has no defaults: its parameters come from the estimation experiment.
                    params = table(
                        "tau2 = [4e-7, 2e-7, 6e-7]\ntau1 = [2e-3, 2e-3, 2e-3]\n\
                         theta0 = [[0.05, -0.4, 0.0], [0.02, 0.2, -0.4], [0.02, 0.2, 0.4]]",
                    );
                }
            } else if name == "flatness" {
                c.model = "hgantry12".to_string();
                c.drives = vec![0, 1, 2];
            }
            let law = build_law(name, &params, &c).unwrap();
            assert_eq!(law.name(), name);
        }
    }

    #[test]
    fn errors_name_the_field() {
        let c = ctx();
        assert_eq!(
            err("gslqr", "q = [500, 500, 1, 1, 0.1]", &c),
            "controller.q: expected 6 weights, got 5"
        );
        assert!(err("gslqr", "r = 0.0", &c).starts_with("controller.r:"));
        assert!(err("gslqr", "qq = 1", &c).contains("qq"));
        assert!(err("gslqr", "r = \"big\"", &c).contains("r"));
        assert!(err("gslqr-ff", "ff_gain = nan", &c).starts_with("controller.ff_gain:"));
        assert!(err("gslqr", "observer_bandwidth_hz = 5000.0", &c)
            .starts_with("controller.observer_bandwidth_hz:"));
        assert!(err("pid", "kp_v_per_m = -1.0", &c).starts_with("controller.kp_v_per_m:"));
        assert!(err("pid", "kq = 1.0", &c).contains("kq"));
        assert!(err("thrust-allocation", "l1_m = 0.9", &c).starts_with("controller.l1_m:"));
        assert!(err("lqr", "", &c).contains("gslqr, gslqr-ff, pid, thrust-allocation"));
    }

    #[test]
    fn gantry_laws_refuse_other_plants_and_partial_drive_sets() {
        let mut stage = ctx();
        stage.model = "stage3".to_string();
        assert!(err("gslqr", "", &stage).contains("stage3"));
        let mut one_drive = ctx();
        one_drive.drives = vec![1];
        assert!(err("gslqr-ff", "", &one_drive).contains("drives [0, 1]"));
        // PID runs per drive, so one drive is fine, and so is any model.
        assert!(build_law("pid", &toml::Table::new(), &one_drive).is_ok());
        assert!(build_law("pid", &toml::Table::new(), &stage).is_ok());
    }

    #[test]
    fn design_position_defaults_to_the_plant_then_the_model_default() {
        // Same parameters except l1: the gains must differ when the plant's l1 differs.
        let mut a = ctx();
        a.load_position_m = Some(0.2);
        let mut b = ctx();
        b.load_position_m = None; // Gantry6Options::default().l1_m = 0.4
        let mut c = ctx();
        c.load_position_m = Some(0.4);
        let out = |ctx: &LawContext| {
            let mut law = build_law("gslqr", &toml::Table::new(), ctx).unwrap();
            let reference = crate::law::ReferencePoint::default();
            let input = crate::law::ControlInput {
                time_s: 0.0,
                period_s: 1e-4,
                encoder_counts: &[1000, 0],
                encoder_resolution_m: 1e-7,
                current_d_a: &[0.0; 2],
                current_q_a: &[0.0; 2],
                reference: &reference,
            };
            let mut o = crate::law::ControlOutput::default();
            law.step(&input, &mut o);
            o.uq_v
        };
        assert_ne!(out(&a), out(&b));
        assert_eq!(out(&b), out(&c));
    }
}
