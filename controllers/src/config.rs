//! What a law is configured from ([`LawContext`]), why its configuration is refused
//! ([`LawConfigError`]), and the checks several laws share.
//!
//! Every law module parses its own `[[controller]]` parameters with these helpers, so the
//! same rule gives the same message everywhere (`controller.<field>: ...`). This module
//! depends on no law module and not on [`crate::factory`]; the factory and the laws depend
//! on it. (It depends on [`crate::gslqr_design`], design code, for
//! [`LawConfigError::Design`].)

use std::path::PathBuf;

use models::gantry6::{Gantry6Options, Gantry6Params};
use models::params::ParamSet;
use serde::de::DeserializeOwned;
use serde::Serialize;

use crate::gslqr_design::DesignError;

/// Plant models whose drives 0, 1 are Y1, Y2 and whose encoders 0, 1 are y1, y2: the
/// gantry laws accept these (they design from the seed-000 `gantry6` model).
pub const GANTRY_MODELS: &[&str] = &["gantry6", "hgantry12"];

/// What the controller process knows when it builds its law.
#[derive(Debug, Clone, PartialEq)]
pub struct LawContext {
    /// Controller period \[s\].
    pub period_s: f64,
    /// Length of one encoder count \[m\].
    pub encoder_resolution_m: f64,
    /// Plant model name (`gantry6`, `hgantry12`, `stage3`).
    pub model: String,
    /// The plant's load position `l1` \[m\], if the scenario sets one; the default design
    /// position of the gantry laws.
    pub load_position_m: Option<f64>,
    /// The nominal model's parameter file: the scenario's `[nominal] params_file`, or the
    /// plant's own file when the scenario has no `[nominal]` section (then the nominal model
    /// equals the simulated one); the seed's parameters when `None`. The gantry laws read it
    /// only when the model is `gantry6`, else they design from Table 1.
    pub params_file: Option<PathBuf>,
    /// Factors on fields of the nominal parameters (`[nominal] scale`), applied after
    /// loading `params_file`.
    pub param_scale: toml::Table,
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
            param_scale: toml::Table::new(),
            drives: vec![0, 1],
        }
    }
}

/// Why a law could not be built from its configuration.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LawConfigError {
    /// No law has this name.
    #[error("unknown law `{name}`; known laws: {}", known.join(", "))]
    UnknownLaw {
        /// Name given.
        name: String,
        /// The laws there are ([`crate::factory::LAW_NAMES`]).
        known: &'static [&'static str],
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
    /// The nominal parameter file could not be read, or its `[nominal] scale` not applied.
    #[error("{path}: {message}")]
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

/// [`LawConfigError::InvalidField`] for `field`.
pub(crate) fn invalid(field: &'static str, message: String) -> LawConfigError {
    LawConfigError::InvalidField { field, message }
}

/// Deserialises a law's parameter table into its typed parameters.
pub(crate) fn parse<T: DeserializeOwned>(params: &toml::Table) -> Result<T, LawConfigError> {
    T::deserialize(toml::Value::Table(params.clone())).map_err(|e| LawConfigError::Parse {
        message: e.message().to_string(),
    })
}

/// Refuses a plant model the law was not designed for; `plant` says what it controls
/// (`the 3-DoF stage `stage3``).
pub(crate) fn require_model(
    ctx: &LawContext,
    law: &'static str,
    models: &[&str],
    plant: &str,
) -> Result<(), LawConfigError> {
    if models.contains(&ctx.model.as_str()) {
        Ok(())
    } else {
        Err(LawConfigError::Unsupported {
            law,
            reason: format!("it controls {plant}, not model `{}`", ctx.model),
        })
    }
}

/// Refuses a controller that does not own every drive in `required`; `commands` says which
/// drives the law commands (`all three motors`).
pub(crate) fn require_drives(
    ctx: &LawContext,
    law: &'static str,
    required: &[usize],
    commands: &str,
) -> Result<(), LawConfigError> {
    if required.iter().all(|drive| ctx.drives.contains(drive)) {
        Ok(())
    } else {
        Err(LawConfigError::Unsupported {
            law,
            reason: format!(
                "it commands {commands}; the controller must own drives {required:?} (owns {:?})",
                ctx.drives
            ),
        })
    }
}

/// The design model's parameters: the nominal parameter file when the context names one,
/// else the seed's (`P::default()`), with the `[nominal] scale` factors applied.
pub(crate) fn design_params<P: ParamSet + Serialize + Default>(
    ctx: &LawContext,
) -> Result<P, LawConfigError> {
    let loaded = match &ctx.params_file {
        Some(path) => {
            models::params::load_toml_file(path).map_err(|e| LawConfigError::ParamsFile {
                path: format!("nominal parameters {}", path.display()),
                message: e.to_string(),
            })?
        }
        None => P::default(),
    };
    if ctx.param_scale.is_empty() {
        return Ok(loaded);
    }
    models::params::scaled(&loaded, &ctx.param_scale, "nominal.scale").map_err(|e| {
        LawConfigError::ParamsFile {
            path: "nominal.scale".to_string(),
            message: e.to_string(),
        }
    })
}

/// Nominal model and design load position of the gantry laws.
pub(crate) struct GantryDesign {
    /// Seed 000's model parameters (the plant's file for `gantry6`, else Table 1).
    pub(crate) params: Gantry6Params,
    /// Design load position `l1` \[m\].
    pub(crate) l1_m: f64,
}

/// Checks that `law` (a gantry law) can run on this plant and resolves its design model:
/// `l1` is the law's `l1_m` if set, else the plant's load position, else the model default.
pub(crate) fn gantry_design(
    ctx: &LawContext,
    law: &'static str,
    l1_override_m: Option<f64>,
) -> Result<GantryDesign, LawConfigError> {
    require_model(
        ctx,
        law,
        GANTRY_MODELS,
        &format!("a dual-drive gantry ({})", GANTRY_MODELS.join(", ")),
    )?;
    require_drives(ctx, law, &[0, 1], "both gantry drives")?;
    // Only the seed-000 model's file has the seed-000 parameters; the H-gantry's differ.
    let params = if ctx.model == "gantry6" {
        design_params::<Gantry6Params>(ctx)?
    } else {
        Gantry6Params::table1()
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

/// Accepts a finite value > 0.
pub(crate) fn check_positive(field: &'static str, v: f64) -> Result<f64, LawConfigError> {
    if v.is_finite() && v > 0.0 {
        Ok(v)
    } else {
        Err(invalid(field, format!("must be finite and > 0 (got {v})")))
    }
}

/// Accepts a limit > 0 (infinity included: no limit).
pub(crate) fn check_limit(field: &'static str, v: f64) -> Result<f64, LawConfigError> {
    if v > 0.0 && !v.is_nan() {
        Ok(v)
    } else {
        Err(invalid(field, format!("must be > 0 (got {v})")))
    }
}

/// An observer bandwidth the user set outside the range the controller rate allows.
pub(crate) struct BandwidthOutOfRange {
    /// The value set \[Hz\].
    pub(crate) hz: f64,
    /// The largest value allowed, 0.25/T \[Hz\].
    pub(crate) max_hz: f64,
}

/// Resolves an observer bandwidth \[Hz\]: a value the user set must lie in (0, 0.25/T]; when
/// unset the default is used, lowered to 0.2/T at slow rates (300 Hz is out of reach at
/// 1 kHz).
pub(crate) fn resolve_bandwidth(
    hz: Option<f64>,
    default_hz: f64,
    period_s: f64,
) -> Result<f64, BandwidthOutOfRange> {
    // The observer poles exp(-2 pi f T) stay well-behaved far below the Nyquist rate;
    // above f T = 0.25 the estimate is mostly quantisation noise.
    let max_hz = 0.25 / period_s;
    let Some(hz) = hz else {
        return Ok(default_hz.min(0.2 / period_s));
    };
    if hz.is_finite() && hz > 0.0 && hz <= max_hz {
        Ok(hz)
    } else {
        Err(BandwidthOutOfRange { hz, max_hz })
    }
}

/// [`resolve_bandwidth`] for the parameter `field`, with the controller period in the
/// message.
pub(crate) fn check_bandwidth(
    field: &'static str,
    hz: Option<f64>,
    default_hz: f64,
    ctx: &LawContext,
) -> Result<f64, LawConfigError> {
    resolve_bandwidth(hz, default_hz, ctx.period_s).map_err(|BandwidthOutOfRange { hz, max_hz }| {
        invalid(
            field,
            format!(
                "must be in (0, {max_hz}] Hz for the {} s period (got {hz})",
                ctx.period_s
            ),
        )
    })
}
