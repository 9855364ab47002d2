//! Plants that differ from the controllers' nominal model: a [`Perturbation`] of the seed's
//! parameters (mass, force constant, resistance) plus Coulomb friction, written as a
//! parameter file for `plant.params_file`, while the scenario's `[nominal]` section keeps
//! the laws on the seed's parameters.
//!
//! What each factor scales, per model (documented in docs/models.md, "Plant effects"):
//!
//! | factor | gantry6 | hgantry12 | stage3 |
//! | --- | --- | --- | --- |
//! | mass | `M` and `M_l` (so `J`) | every mass | `m`, `J_x`, `J_y` |
//! | force constant | `k_t` and `k_e` of both motors (one magnet) | `lambda` of every motor | the Table 3 polynomial |
//! | resistance | `R_a` of both motors | `R_s` of every motor | none (no electrical model) |
//! | friction \[N\] | Coulomb on Y1, Y2 | on X1, X2 and the head | none (voice coils without guides) |

use std::path::{Path, PathBuf};

use anyhow::Context;
use models::gantry6::Gantry6Params;
use models::hgantry12::Hgantry12Params;
use models::params::{scaled, ParamSet};
use models::stage3::Stage3Params;
use runtime::scenario::{NominalConfig, Scenario};
use serde::Serialize;

/// How the simulated plant differs from the seed's parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Perturbation {
    /// Factor on the moving masses (and inertias).
    pub mass: f64,
    /// Factor on the motor force constant (and back-EMF: the same magnet).
    pub force_constant: f64,
    /// Factor on the coil resistance.
    pub resistance: f64,
    /// Coulomb friction on each mover \[N\].
    pub friction_n: f64,
}

impl Perturbation {
    /// No difference: the plant is the seed's model.
    pub const NONE: Self = Self {
        mass: 1.0,
        force_constant: 1.0,
        resistance: 1.0,
        friction_n: 0.0,
    };

    /// The mismatch case: mass +20 %, k_t -5 %, R +20 %, 5 N of Coulomb friction
    /// on every mover (the 5 N is the friction that moved seed 002's tracking error from
    /// 1.8 um to 24 um in the first review).
    pub const MISMATCH: Self = Self {
        mass: 1.2,
        force_constant: 0.95,
        resistance: 1.2,
        friction_n: 5.0,
    };

    /// One line, e.g. `mass x1.20, k_t x0.95, R x1.20, friction 5.0 N`.
    pub fn describe(&self) -> String {
        format!(
            "mass x{:.2}, k_t x{:.2}, R x{:.2}, friction {:.1} N",
            self.mass, self.force_constant, self.resistance, self.friction_n
        )
    }

    fn factors(&self, model: &str) -> anyhow::Result<toml::Table> {
        let fields: &[(&str, f64)] = match model {
            "gantry6" => &[
                ("mass_crossbeam_kg", self.mass),
                ("mass_load_kg", self.mass),
                ("force_constant1_n_per_a", self.force_constant),
                ("force_constant2_n_per_a", self.force_constant),
                ("back_emf1_v_s_per_m", self.force_constant),
                ("back_emf2_v_s_per_m", self.force_constant),
                ("resistance1_ohm", self.resistance),
                ("resistance2_ohm", self.resistance),
            ],
            "hgantry12" => &[
                ("mass_beam_kg", self.mass),
                ("mass_mover1_kg", self.mass),
                ("mass_mover2_kg", self.mass),
                ("mass_head_kg", self.mass),
                ("flux_linkage_wb", self.force_constant),
                ("resistance_ohm", self.resistance),
            ],
            "stage3" => &[
                ("mass_kg", self.mass),
                ("inertia_x_kg_m2", self.mass),
                ("inertia_y_kg_m2", self.mass),
                ("force_constant_poly_n_per_m_pow", self.force_constant),
            ],
            other => anyhow::bail!("no perturbation is defined for model {other}"),
        };
        Ok(fields
            .iter()
            .map(|(field, factor)| (field.to_string(), toml::Value::Float(*factor)))
            .collect())
    }

    /// The perturbed parameter file of `model` as TOML text.
    pub fn plant_params_toml(&self, model: &str) -> anyhow::Result<String> {
        let factors = self.factors(model)?;
        let origin = format!("perturbation of {model}");
        Ok(match model {
            "gantry6" => {
                let mut p = scaled(&Gantry6Params::table1(), &factors, &origin)?;
                if self.friction_n > 0.0 {
                    p.effects.coulomb_friction_n = vec![self.friction_n; 2];
                }
                to_toml(&p, &origin)?
            }
            "hgantry12" => {
                let mut p = scaled(&Hgantry12Params::table1(), &factors, &origin)?;
                if self.friction_n > 0.0 {
                    p.effects.coulomb_friction_n = vec![self.friction_n; 3];
                }
                to_toml(&p, &origin)?
            }
            _ => to_toml(
                &scaled(&Stage3Params::table1(), &factors, &origin)?,
                &origin,
            )?,
        })
    }

    /// The stage3 parameters of this perturbation (for the in-process estimation).
    pub fn stage3_params(&self) -> anyhow::Result<Stage3Params> {
        Ok(scaled(
            &Stage3Params::table1(),
            &self.factors("stage3")?,
            "perturbation of stage3",
        )?)
    }

    /// Makes `scenario` simulate this perturbation of its model (a parameter file written
    /// into `dir`, named after `tag`) while its laws design from the seed's parameters
    /// (`[nominal]` without a file). [`Perturbation::NONE`] leaves the scenario as it is.
    pub fn apply(&self, scenario: &mut Scenario, dir: &Path, tag: &str) -> anyhow::Result<()> {
        if *self == Self::NONE {
            return Ok(());
        }
        let path: PathBuf = dir.join(format!("{tag}-{}.toml", scenario.plant.model));
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        std::fs::write(&path, self.plant_params_toml(&scenario.plant.model)?)
            .with_context(|| format!("cannot write {}", path.display()))?;
        scenario.plant.params_file = Some(path);
        scenario.nominal = Some(NominalConfig::default());
        Ok(())
    }
}

fn to_toml<P: ParamSet + Serialize>(params: &P, origin: &str) -> anyhow::Result<String> {
    params.validate(origin)?;
    toml::to_string(params).with_context(|| format!("{origin}: cannot write TOML"))
}

/// A scratch directory for the perturbed parameter files of one experiment.
pub fn scratch_dir(what: &str) -> PathBuf {
    std::env::temp_dir().join(format!(
        "gantry-hil-{what}-{}",
        runtime::names::unique_instance("params")
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_mismatch_file_loads_back_with_the_scaled_values_and_the_friction() {
        for model in models::MODEL_NAMES {
            let text = Perturbation::MISMATCH.plant_params_toml(model).unwrap();
            match *model {
                "gantry6" => {
                    let p: Gantry6Params = models::params::parse_toml_str(&text, "m").unwrap();
                    assert!((p.mass_crossbeam_kg - 30.0).abs() < 1e-9);
                    assert!((p.force_constant1_n_per_a - 57.95).abs() < 1e-9);
                    assert!((p.resistance2_ohm - 10.08).abs() < 1e-9);
                    assert_eq!(p.effects.coulomb_friction_n, vec![5.0, 5.0]);
                }
                "hgantry12" => {
                    let p: Hgantry12Params = models::params::parse_toml_str(&text, "m").unwrap();
                    assert!((p.mass_head_kg - 12.0).abs() < 1e-9);
                    assert_eq!(p.effects.coulomb_friction_n, vec![5.0; 3]);
                }
                _ => {
                    let p: Stage3Params = models::params::parse_toml_str(&text, "m").unwrap();
                    assert!((p.mass_kg - 24.0).abs() < 1e-9);
                    let g0 = p.force_constant_poly_n_per_m_pow[0][0];
                    assert!((g0 - 11.05 * 0.95).abs() < 1e-9);
                }
            }
        }
    }
}
