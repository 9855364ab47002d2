//! Plant effects the seeds' control laws do not model: Coulomb friction, cogging force and
//! thrust ripple, per drive, as the `[effects]` table of a model's parameter file.
//!
//! A HIL user tests a law against a plant that is not its nominal model; these are the
//! usual differences of a linear-motor axis (docs/models.md, "Plant effects"). All are off
//! by default, so the seeds' models are unchanged unless a parameter file asks for them.
//!
//! Per drive `k` with mover position `x` and speed `v`:
//!
//! * Coulomb friction `-F_c,k tanh(v / v_s)`: the sign function smoothed over `v_s`
//!   (`coulomb_smoothing_m_per_s`, default 0.1 mm/s) so that the fixed-step integrator sees
//!   a continuous force; with 25 kg and `F_c = 5 N` the smoothing's time constant
//!   `m v_s / F_c` is 0.5 ms, twenty RK4 substeps at 10 kHz. Below `v_s` the model creeps
//!   instead of sticking (no stiction).
//! * Cogging (detent) force `-A_k sin(2 pi x / p_c)`, the force of the potential
//!   `A_k p_c / (2 pi) (1 - cos(2 pi x / p_c))`, so it stores energy and does no net work
//!   over a period.
//! * Thrust ripple: the force constant and the back-EMF constant both scale with
//!   `1 + r_k sin(2 pi x / p_r)`, so the motor stays power-consistent.
//!
//! ```
//! let effects: models::effects::PlantEffects =
//!     toml::from_str("coulomb_friction_n = [5.0, 5.0]").unwrap();
//! assert!(effects.friction_n(0, 1.0) < -4.99);
//! assert_eq!(effects.friction_n(2, 1.0), 0.0); // no third entry: no friction
//! ```

use std::f64::consts::PI;

use serde::{Deserialize, Serialize};

use crate::params::{Checker, ParamsError};

/// Default smoothing speed of the Coulomb friction \[m/s\].
pub const DEFAULT_COULOMB_SMOOTHING_M_PER_S: f64 = 1e-4;
/// Default cogging and ripple period \[m\]: the 25 mm pole pitch of the hgantry12 motors.
pub const DEFAULT_EFFECT_PERIOD_M: f64 = 0.025;

/// The `[effects]` table of a parameter file. Per-drive lists may be shorter than the
/// number of drives (missing entries are 0) but not longer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlantEffects {
    /// Coulomb friction force per drive, `F_c` \[N\].
    pub coulomb_friction_n: Vec<f64>,
    /// Speed over which the friction's sign is smoothed, `v_s` \[m/s\].
    pub coulomb_smoothing_m_per_s: f64,
    /// Cogging force amplitude per drive, `A` \[N\].
    pub cogging_force_n: Vec<f64>,
    /// Cogging period along the travel, `p_c` \[m\].
    pub cogging_period_m: f64,
    /// Relative thrust ripple amplitude per drive, `r` (dimensionless, `< 1`).
    pub thrust_ripple: Vec<f64>,
    /// Thrust ripple period along the travel, `p_r` \[m\].
    pub thrust_ripple_period_m: f64,
}

impl Default for PlantEffects {
    fn default() -> Self {
        Self {
            coulomb_friction_n: Vec::new(),
            coulomb_smoothing_m_per_s: DEFAULT_COULOMB_SMOOTHING_M_PER_S,
            cogging_force_n: Vec::new(),
            cogging_period_m: DEFAULT_EFFECT_PERIOD_M,
            thrust_ripple: Vec::new(),
            thrust_ripple_period_m: DEFAULT_EFFECT_PERIOD_M,
        }
    }
}

fn entry(values: &[f64], drive_idx: usize) -> f64 {
    values.get(drive_idx).copied().unwrap_or(0.0)
}

impl PlantEffects {
    /// Whether every effect is off (the model then runs its seed equations unchanged).
    pub fn is_none(&self) -> bool {
        [
            &self.coulomb_friction_n,
            &self.cogging_force_n,
            &self.thrust_ripple,
        ]
        .iter()
        .all(|values| values.iter().all(|v| *v == 0.0))
    }

    /// Checks the table for a model with `n_drives` drives; field names as in the file.
    pub fn validate(&self, file: &str, n_drives: usize) -> Result<(), ParamsError> {
        let check = Checker::new(file);
        for (field, values) in [
            ("effects.coulomb_friction_n", &self.coulomb_friction_n),
            ("effects.cogging_force_n", &self.cogging_force_n),
            ("effects.thrust_ripple", &self.thrust_ripple),
        ] {
            check.require(
                field,
                values.len() as f64,
                values.len() <= n_drives,
                &format!("a list of at most {n_drives} entries (one per drive)"),
            )?;
            for (drive_idx, value) in values.iter().enumerate() {
                check.non_negative(&format!("{field}[{drive_idx}]"), *value)?;
            }
        }
        for (drive_idx, ripple) in self.thrust_ripple.iter().enumerate() {
            check.require(
                &format!("effects.thrust_ripple[{drive_idx}]"),
                *ripple,
                *ripple < 1.0,
                "< 1 (the force constant must keep its sign)",
            )?;
        }
        check.positive(
            "effects.coulomb_smoothing_m_per_s",
            self.coulomb_smoothing_m_per_s,
        )?;
        check.positive("effects.cogging_period_m", self.cogging_period_m)?;
        check.positive(
            "effects.thrust_ripple_period_m",
            self.thrust_ripple_period_m,
        )
    }

    /// Coulomb friction force on drive `drive_idx`'s mover at speed `speed_m_per_s` \[N\].
    pub fn friction_n(&self, drive_idx: usize, speed_m_per_s: f64) -> f64 {
        let force_n = entry(&self.coulomb_friction_n, drive_idx);
        if force_n == 0.0 {
            return 0.0;
        }
        -force_n * (speed_m_per_s / self.coulomb_smoothing_m_per_s).tanh()
    }

    /// `d friction / d speed` \[N s/m\].
    pub fn friction_slope_n_s_per_m(&self, drive_idx: usize, speed_m_per_s: f64) -> f64 {
        let force_n = entry(&self.coulomb_friction_n, drive_idx);
        if force_n == 0.0 {
            return 0.0;
        }
        let smoothing = self.coulomb_smoothing_m_per_s;
        let sech = 1.0 / (speed_m_per_s / smoothing).cosh();
        -force_n / smoothing * sech * sech
    }

    /// Cogging force on drive `drive_idx`'s mover at `position_m` \[N\].
    pub fn cogging_n(&self, drive_idx: usize, position_m: f64) -> f64 {
        let amplitude_n = entry(&self.cogging_force_n, drive_idx);
        if amplitude_n == 0.0 {
            return 0.0;
        }
        -amplitude_n * (2.0 * PI * position_m / self.cogging_period_m).sin()
    }

    /// `d cogging / d position` \[N/m\].
    pub fn cogging_slope_n_per_m(&self, drive_idx: usize, position_m: f64) -> f64 {
        let amplitude_n = entry(&self.cogging_force_n, drive_idx);
        if amplitude_n == 0.0 {
            return 0.0;
        }
        let wavenumber = 2.0 * PI / self.cogging_period_m;
        -amplitude_n * wavenumber * (wavenumber * position_m).cos()
    }

    /// Energy stored in the cogging potential of drive `drive_idx` at `position_m` \[J\].
    pub fn cogging_energy_j(&self, drive_idx: usize, position_m: f64) -> f64 {
        let amplitude_n = entry(&self.cogging_force_n, drive_idx);
        if amplitude_n == 0.0 {
            return 0.0;
        }
        let period_m = self.cogging_period_m;
        amplitude_n * period_m / (2.0 * PI) * (1.0 - (2.0 * PI * position_m / period_m).cos())
    }

    /// Factor on the force and back-EMF constants of drive `drive_idx` at `position_m`,
    /// `1 + r sin(2 pi x / p_r)`, and its derivative along `x` \[1/m\].
    pub fn ripple_factor(&self, drive_idx: usize, position_m: f64) -> (f64, f64) {
        let ripple = entry(&self.thrust_ripple, drive_idx);
        if ripple == 0.0 {
            return (1.0, 0.0);
        }
        let wavenumber = 2.0 * PI / self.thrust_ripple_period_m;
        let phase = wavenumber * position_m;
        (
            1.0 + ripple * phase.sin(),
            ripple * wavenumber * phase.cos(),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn friction_opposes_motion_and_saturates_at_the_coulomb_force() {
        let effects = PlantEffects {
            coulomb_friction_n: vec![5.0, 2.0],
            ..PlantEffects::default()
        };
        assert!((effects.friction_n(0, 0.1) + 5.0).abs() < 1e-9);
        assert!((effects.friction_n(1, -0.1) - 2.0).abs() < 1e-9);
        assert_eq!(effects.friction_n(0, 0.0), 0.0);
        let step = 1e-7;
        let numeric = (effects.friction_n(0, 5e-5 + step) - effects.friction_n(0, 5e-5 - step))
            / (2.0 * step);
        assert!((numeric - effects.friction_slope_n_s_per_m(0, 5e-5)).abs() < 1e-3 * numeric.abs());
    }

    #[test]
    fn cogging_force_is_minus_the_gradient_of_its_potential() {
        let effects = PlantEffects {
            cogging_force_n: vec![0.0, 3.0],
            ..PlantEffects::default()
        };
        for x in [0.001, 0.007, 0.019, -0.3] {
            let step = 1e-7;
            let gradient = (effects.cogging_energy_j(1, x + step)
                - effects.cogging_energy_j(1, x - step))
                / (2.0 * step);
            assert!((effects.cogging_n(1, x) + gradient).abs() < 1e-6, "x = {x}");
        }
        assert_eq!(effects.cogging_n(0, 0.01), 0.0);
    }

    #[test]
    fn a_list_longer_than_the_drives_or_a_ripple_of_one_is_rejected() {
        let too_long = PlantEffects {
            coulomb_friction_n: vec![1.0, 1.0, 1.0],
            ..PlantEffects::default()
        };
        let err = too_long.validate("g.toml", 2).unwrap_err().to_string();
        assert!(err.contains("effects.coulomb_friction_n"), "{err}");
        let ripple = PlantEffects {
            thrust_ripple: vec![1.0],
            ..PlantEffects::default()
        };
        let err = ripple.validate("g.toml", 2).unwrap_err().to_string();
        assert!(err.contains("effects.thrust_ripple[0]"), "{err}");
        assert!(PlantEffects::default().is_none());
        assert!(PlantEffects::default().validate("g.toml", 2).is_ok());
    }
}
