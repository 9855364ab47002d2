//! Sensor and actuator models between the plant and the wire: encoder quantization,
//! current-measurement noise, measurement delay, and the inverter's voltage limit.
//!
//! The voltage limit is that of a three-phase inverter with space-vector modulation on a DC
//! bus `V_dc` (`plant.bus_voltage_v`): the phase voltage's peak, which is the magnitude of
//! the amplitude-invariant dq vector, cannot exceed `V_dc / sqrt(3)`. A command outside the
//! circle `|u_dq| <= V_dc / sqrt(3)` is scaled back onto it, keeping its direction (the
//! d/q ratio), as a drive's current controller does; clipping each axis on its own would
//! let `|u_dq|` reach `sqrt(2)` times the limit and turn the vector.

use models::{DriveVoltages, Plant, MAX_DRIVES, MAX_ENCODERS};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use runtime::scenario::PlantConfig;

/// One measurement as the sensors deliver it.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Measurement {
    /// Encoder counts.
    pub encoder_counts: [i64; MAX_ENCODERS],
    /// Measured d-axis currents \[A\].
    pub current_d_a: [f64; MAX_DRIVES],
    /// Measured q-axis currents \[A\].
    pub current_q_a: [f64; MAX_DRIVES],
}

/// Why a measurement cannot be taken.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SensorError {
    /// The plant state diverged: a position is not finite or beyond the encoder's range.
    #[error("encoder {channel} ({name}) reads {position_m} m, which is not a finite position within the encoder range: the plant diverged")]
    PositionOutOfRange {
        /// Channel index.
        channel: usize,
        /// Channel name.
        name: &'static str,
        /// The true position.
        position_m: f64,
    },
}

/// Sensors of the plant: deterministic for a given seed.
pub struct Sensors {
    resolution_m: f64,
    noise_std_a: f64,
    rng: ChaCha8Rng,
    /// Ring of past measurements for the measurement delay (allocated once).
    delay_line: Vec<Measurement>,
    delay_head: usize,
    n_taken: usize,
}

impl Sensors {
    /// Sensors as configured in `[plant]`, noise seeded with `seed`.
    pub fn new(config: &PlantConfig, seed: u64) -> Self {
        let delay = config.measurement_delay_cycles as usize;
        Self {
            resolution_m: config.encoder_resolution_m,
            noise_std_a: config.current_noise_a,
            rng: ChaCha8Rng::seed_from_u64(seed),
            delay_line: vec![Measurement::default(); delay + 1],
            delay_head: 0,
            n_taken: 0,
        }
    }

    /// Takes a measurement of `plant` now and returns the one the delay line releases.
    pub fn measure(&mut self, plant: &dyn Plant) -> Result<Measurement, SensorError> {
        let info = plant.info();
        let mut positions = [0.0; MAX_ENCODERS];
        plant.encoder_positions_m(&mut positions[..info.n_encoders]);
        let mut m = Measurement::default();
        for (channel, &p) in positions[..info.n_encoders].iter().enumerate() {
            let counts = (p / self.resolution_m).round();
            // Encoders of real drives are 32..48-bit; anything near i64's range is divergence.
            if !counts.is_finite() || counts.abs() > 4.0e18 {
                return Err(SensorError::PositionOutOfRange {
                    channel,
                    name: info.encoder_names.get(channel).copied().unwrap_or("?"),
                    position_m: p,
                });
            }
            m.encoder_counts[channel] = counts as i64;
        }
        let n = info.n_drives;
        plant.motor_currents_a(&mut m.current_d_a[..n], &mut m.current_q_a[..n]);
        if self.noise_std_a > 0.0 {
            for d in 0..n {
                m.current_d_a[d] += self.noise_std_a * self.gaussian();
                m.current_q_a[d] += self.noise_std_a * self.gaussian();
            }
        }
        let len = self.delay_line.len();
        self.delay_line[self.delay_head] = m;
        self.n_taken += 1;
        // The oldest entry is `len - 1` measurements back; before the line has filled, the
        // sensors report the first measurement (the state at rest).
        let oldest = if self.n_taken >= len {
            (self.delay_head + 1) % len
        } else {
            0
        };
        self.delay_head = (self.delay_head + 1) % len;
        Ok(self.delay_line[oldest])
    }

    /// Standard normal deviate (Box-Muller), from the seeded generator.
    fn gaussian(&mut self) -> f64 {
        use rand::Rng;
        let u1: f64 = self.rng.gen_range(f64::MIN_POSITIVE..1.0);
        let u2: f64 = self.rng.gen::<f64>();
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }
}

/// Largest dq voltage magnitude an inverter on the DC bus `bus_voltage_v` can apply,
/// `V_dc / sqrt(3)` \[V\].
pub fn dq_voltage_limit_v(bus_voltage_v: f64) -> f64 {
    bus_voltage_v / 3.0_f64.sqrt()
}

/// Limits the dq voltage vector of each of the first `n_drives` drives to
/// `|u_dq| <= V_dc / sqrt(3)` (`bus_voltage_v` is `V_dc`), scaling a vector outside the
/// circle back onto it with its direction kept; returns whether anything was limited.
///
/// For the DC-model motors of gantry6 (only `u_q`) and the force commands of stage3 the
/// same bound applies to `|u_q|`.
pub fn saturate(voltages: &mut DriveVoltages, n_drives: usize, bus_voltage_v: f64) -> bool {
    let limit_v = dq_voltage_limit_v(bus_voltage_v);
    let mut limited = false;
    for drive_idx in 0..n_drives.min(MAX_DRIVES) {
        let (ud_v, uq_v) = (voltages.ud_v[drive_idx], voltages.uq_v[drive_idx]);
        let magnitude_v = ud_v.hypot(uq_v);
        if magnitude_v > limit_v {
            let scale = limit_v / magnitude_v;
            voltages.ud_v[drive_idx] = ud_v * scale;
            voltages.uq_v[drive_idx] = uq_v * scale;
            limited = true;
        }
    }
    limited
}

#[cfg(test)]
mod tests {
    use super::*;
    use runtime::scenario::Scenario;

    fn plant_config() -> PlantConfig {
        Scenario::default_scenario().plant
    }

    #[test]
    fn encoder_quantizes_to_the_configured_resolution() {
        let mut config = plant_config();
        config.current_noise_a = 0.0;
        let mut plant = models::build("gantry6", &models::BuildOptions::default()).unwrap();
        let mut state = plant.state().to_vec();
        state[0] = 1.23456789e-3;
        state[1] = -0.5e-7 * 3.0;
        plant.set_state(&state);
        let mut sensors = Sensors::new(&config, 1);
        let m = sensors.measure(plant.as_ref()).unwrap();
        assert_eq!(m.encoder_counts[0], 12346); // 1.23456789 mm / 0.1 um, rounded
        assert_eq!(m.encoder_counts[1], -2); // -0.15 um rounds to -2 counts (half away from zero)
    }

    #[test]
    fn diverged_plant_is_an_error_naming_the_encoder() {
        let mut plant = models::build("gantry6", &models::BuildOptions::default()).unwrap();
        let mut state = plant.state().to_vec();
        state[1] = f64::NAN;
        plant.set_state(&state);
        let err = Sensors::new(&plant_config(), 1)
            .measure(plant.as_ref())
            .unwrap_err();
        assert!(matches!(
            err,
            SensorError::PositionOutOfRange { channel: 1, .. }
        ));
    }

    #[test]
    fn measurement_delay_releases_the_measurement_taken_n_cycles_earlier() {
        let mut config = plant_config();
        config.measurement_delay_cycles = 2;
        config.current_noise_a = 0.0;
        let mut plant = models::build("gantry6", &models::BuildOptions::default()).unwrap();
        let mut sensors = Sensors::new(&config, 1);
        let mut seen = Vec::new();
        for k in 0..5 {
            let mut state = plant.state().to_vec();
            state[0] = k as f64 * 1e-6;
            plant.set_state(&state);
            seen.push(sensors.measure(plant.as_ref()).unwrap().encoder_counts[0]);
        }
        assert_eq!(seen, vec![0, 0, 0, 10, 20]);
    }

    #[test]
    fn noise_is_deterministic_for_a_seed_and_has_the_configured_spread() {
        let plant = models::build("gantry6", &models::BuildOptions::default()).unwrap();
        let config = plant_config();
        let draw = |seed| {
            let mut s = Sensors::new(&config, seed);
            (0..2000)
                .map(|_| s.measure(plant.as_ref()).unwrap().current_q_a[0])
                .collect::<Vec<_>>()
        };
        let a = draw(7);
        assert_eq!(a, draw(7));
        assert_ne!(a, draw(8));
        let std = (a.iter().map(|x| x * x).sum::<f64>() / a.len() as f64).sqrt();
        assert!(
            (std / config.current_noise_a - 1.0).abs() < 0.1,
            "std {std}"
        );
    }

    #[test]
    fn a_dq_vector_outside_the_voltage_circle_is_scaled_onto_it_keeping_its_direction() {
        // V_dc = 300 V: |u_dq| <= 173.2 V.
        let limit_v = 300.0 / 3.0_f64.sqrt();
        let mut v = DriveVoltages::default();
        v.ud_v[0] = 120.0;
        v.uq_v[0] = 160.0; // |u| = 200 V: outside
        v.ud_v[1] = -100.0;
        v.uq_v[1] = 100.0; // |u| = 141 V: each axis far below the limit, inside
        v.uq_v[2] = 1000.0; // drive 2 does not exist on a 2-drive plant
        assert!(saturate(&mut v, 2, 300.0));
        assert!((v.ud_v[0].hypot(v.uq_v[0]) - limit_v).abs() < 1e-9);
        assert!((v.uq_v[0] / v.ud_v[0] - 160.0 / 120.0).abs() < 1e-12);
        assert_eq!((v.ud_v[1], v.uq_v[1]), (-100.0, 100.0));
        assert_eq!(v.uq_v[2], 1000.0);
        // Each axis below the limit but the vector outside: clipping per axis would miss it.
        let mut both = DriveVoltages::default();
        both.ud_v[0] = 150.0;
        both.uq_v[0] = 150.0;
        assert!(saturate(&mut both, 1, 300.0));
        assert!((both.ud_v[0] - limit_v / 2.0_f64.sqrt()).abs() < 1e-9);
        assert!(!saturate(&mut both, 1, 300.0));
    }
}
