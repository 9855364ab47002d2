//! Sensor and actuator models between the plant and the wire: encoder quantization,
//! current-measurement noise, measurement delay, and voltage saturation at the bus voltage.

use models::{DriveVoltages, Plant, MAX_DRIVES, MAX_ENCODERS};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use runtime::scenario::PlantConfig;

/// One measurement as the sensors deliver it.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Measurement {
    /// Encoder counts.
    pub encoder_counts: [i64; MAX_ENCODERS],
    /// Measured d-axis currents [A].
    pub current_d_a: [f64; MAX_DRIVES],
    /// Measured q-axis currents [A].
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

/// Clips every voltage of the first `n_drives` drives to +-`bus_voltage_v`; returns whether
/// anything was clipped.
pub fn saturate(voltages: &mut DriveVoltages, n_drives: usize, bus_voltage_v: f64) -> bool {
    let mut clipped = false;
    for v in voltages.ud_v[..n_drives]
        .iter_mut()
        .chain(voltages.uq_v[..n_drives].iter_mut())
    {
        if v.abs() > bus_voltage_v {
            *v = v.clamp(-bus_voltage_v, bus_voltage_v);
            clipped = true;
        }
    }
    clipped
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
    fn saturation_clips_and_reports() {
        let mut v = DriveVoltages::default();
        v.uq_v[0] = 400.0;
        v.ud_v[1] = -10.0;
        assert!(saturate(&mut v, 2, 300.0));
        assert_eq!(v.uq_v[0], 300.0);
        assert_eq!(v.ud_v[1], -10.0);
        assert!(!saturate(&mut v, 2, 300.0));
    }
}
