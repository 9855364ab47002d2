//! Building a law by name from a scenario's `[[controller]]` parameters.
//!
//! The parameters are the keys of the `[[controller]]` entry other than the process keys
//! (`id`, `law`, `drives`, `wait`), which `runtime::scenario` strips. Each law module owns a
//! typed parameter struct with `deny_unknown_fields` and a `build` function; this module is
//! only the table from law names to those functions. Every error names the field, e.g.
//! `controller.q: expected 6 weights, got 5`.
//!
//! ```
//! use controllers::factory::{build_law, LawContext};
//! let params: toml::Table = toml::from_str("q = [500, 500, 1, 1, 0.1, 0.1]\nr = 0.02").unwrap();
//! let law = build_law("gslqr", &params, &LawContext::gantry6(1e-4, 1e-7, 0.2)).unwrap();
//! assert_eq!(law.name(), "gslqr");
//! ```

use crate::law::ControlLaw;
use crate::{decoupling, flatness, gslqr, gslqr_ff, pid, thrust_allocation};

// Kept here for the paths `controllers::factory::{LawContext, LawConfigError, ...}`.
pub use crate::config::{LawConfigError, LawContext, GANTRY_MODELS};

/// How a law is built: its parameter table and the context to the law, or why not.
type BuildFn = fn(&toml::Table, &LawContext) -> Result<Box<dyn ControlLaw>, LawConfigError>;

/// Every law [`build_law`] knows, with its constructor, in the order of [`LAW_NAMES`].
const LAWS: &[(&str, BuildFn)] = &[
    ("gslqr", gslqr::build),
    ("gslqr-ff", gslqr_ff::build),
    ("gslqr-ff-physical", gslqr_ff::build_physical),
    ("pid", pid::build),
    ("thrust-allocation", thrust_allocation::build),
    ("thrust-allocation-pid", thrust_allocation::build_pid),
    ("decoupled-k0", decoupling::build_k0),
    ("decoupled-k1", decoupling::build_k1),
    ("decoupled-k2", decoupling::build_k2),
    ("flatness", flatness::build),
];

/// Every law [`build_law`] knows, as written in scenarios and on the command line.
pub const LAW_NAMES: &[&str] = &law_names();

/// The names of [`LAWS`], collected at compile time (a `const` cannot `map` a slice) so
/// that [`LAW_NAMES`] stays a plain `&[&str]` constant.
const fn law_names() -> [&'static str; LAWS.len()] {
    let mut names = [""; LAWS.len()];
    let mut idx = 0;
    while idx < LAWS.len() {
        names[idx] = LAWS[idx].0;
        idx += 1;
    }
    names
}

/// Builds law `law` with parameters `params` for the context `ctx`.
pub fn build_law(
    law: &str,
    params: &toml::Table,
    ctx: &LawContext,
) -> Result<Box<dyn ControlLaw>, LawConfigError> {
    check_context(ctx)?;
    let (_, build) =
        LAWS.iter()
            .find(|(name, _)| *name == law)
            .ok_or_else(|| LawConfigError::UnknownLaw {
                name: law.to_string(),
                known: LAW_NAMES,
            })?;
    build(params, ctx)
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
        assert!(err("lqr", "", &c)
            .contains("gslqr, gslqr-ff, gslqr-ff-physical, pid, thrust-allocation"));
    }

    #[test]
    fn shared_checks_keep_each_laws_message() {
        let mut stage = ctx();
        stage.model = "stage3".to_string();
        stage.drives = vec![0, 1, 2];
        let mut hgantry = stage.clone();
        hgantry.model = "hgantry12".to_string();
        let mut two_drives = stage.clone();
        two_drives.drives = vec![0, 1];
        assert_eq!(
            err("thrust-allocation", "", &stage),
            "law `thrust-allocation` cannot run here: it controls a dual-drive gantry \
             (gantry6, hgantry12), not model `stage3`"
        );
        assert_eq!(
            err("decoupled-k0", "", &hgantry),
            "law `decoupled-k0` cannot run here: it controls the 3-DoF stage `stage3`, not \
             model `hgantry12`"
        );
        assert_eq!(
            err("decoupled-k2", "", &two_drives),
            "law `decoupled-k2` cannot run here: it commands all three motors; the controller \
             must own drives [0, 1, 2] (owns [0, 1])"
        );
        two_drives.model = "hgantry12".to_string();
        assert_eq!(
            err("flatness", "", &two_drives),
            "law `flatness` cannot run here: it commands all three motors; the controller \
             must own drives [0, 1, 2] (owns [0, 1])"
        );
        // The same bandwidth rule everywhere; only flatness leaves the period out.
        assert_eq!(
            err("pid", "observer_bandwidth_hz = 3000.0", &ctx()),
            "controller.observer_bandwidth_hz: must be in (0, 2500] Hz for the 0.0001 s period \
             (got 3000)"
        );
        assert_eq!(
            err("flatness", "observer_bandwidth_hz = 3000.0", &hgantry),
            "controller.observer_bandwidth_hz: must be in (0, 2500] Hz (got 3000)"
        );
        assert_eq!(
            err("flatness", "current_limit_a = 0.0", &hgantry),
            "controller.current_limit_a: must be > 0 (got 0)"
        );
        assert_eq!(
            err("decoupled-k1", "lead_ratio = 0.0", &stage),
            "controller.lead_ratio: must be finite and > 0 (got 0)"
        );
        let mut missing_file = hgantry.clone();
        missing_file.params_file = Some("/nonexistent/hgantry12.toml".into());
        assert!(err("flatness", "", &missing_file)
            .starts_with("nominal parameters /nonexistent/hgantry12.toml: "));
        let mut bad_scale = hgantry.clone();
        bad_scale.param_scale = toml::from_str("mass_beem_kg = 1.2").unwrap();
        let message = err("flatness", "", &bad_scale);
        assert!(message.starts_with("nominal.scale: "), "{message}");
        assert!(message.contains("mass_beem_kg"), "{message}");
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
