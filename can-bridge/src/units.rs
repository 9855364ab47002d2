//! Scaling between SI values and the integer units on the bus (counts, mV, per-mille).
//!
//! All conversions saturate at the integer range and map NaN to zero (Rust's float to
//! integer `as` semantics), so no input can panic or wrap.
//!
//! ```
//! use can_bridge::units::Scaling;
//! let scaling = Scaling { rated_current_ma: 10_000, ..Scaling::default() };
//! assert_eq!(scaling.current_a_to_permille(2.5), 250);
//! assert_eq!(Scaling::volts_to_mv(f64::NAN), 0);
//! assert_eq!(Scaling::volts_to_mv(1e12), i32::MAX);
//! ```

/// Scaling of the drive's process data; the values are also in the object dictionary
/// (0x2010 counts per metre, 0x6075 rated current, 0x6076 rated force).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Scaling {
    /// Encoder resolution [counts per metre]; 1e7 = 0.1 µm, the default scenario's encoder.
    pub counts_per_m: u32,
    /// Rated current, the 1000 ‰ of current values \[mA\].
    pub rated_current_ma: u32,
    /// Rated force of the linear motor, the 1000 ‰ of torque values \[mN\].
    pub rated_force_mn: u32,
}

impl Default for Scaling {
    fn default() -> Self {
        Self {
            counts_per_m: 10_000_000,
            rated_current_ma: 10_000,
            rated_force_mn: 100_000,
        }
    }
}

impl Scaling {
    /// Volts to millivolts, rounded, saturating.
    pub fn volts_to_mv(volts: f64) -> i32 {
        (volts * 1000.0).round() as i32
    }

    /// Millivolts to volts.
    pub fn mv_to_volts(mv: i32) -> f64 {
        f64::from(mv) / 1000.0
    }

    /// Amperes to per-mille of rated current, rounded, saturating.
    pub fn current_a_to_permille(&self, current_a: f64) -> i16 {
        if self.rated_current_ma == 0 {
            return 0;
        }
        (current_a * 1_000_000.0 / f64::from(self.rated_current_ma)).round() as i16
    }

    /// Per-mille of rated current to amperes.
    pub fn permille_to_current_a(&self, permille: i16) -> f64 {
        f64::from(permille) * f64::from(self.rated_current_ma) / 1_000_000.0
    }

    /// Metres to counts, rounded, saturating.
    pub fn metres_to_counts(&self, position_m: f64) -> i64 {
        (position_m * f64::from(self.counts_per_m)).round() as i64
    }

    /// A position in metres to its 32-bit bus value (0x607A, 0x6064), rounded,
    /// saturating; `None` for NaN (no position to carry).
    pub fn metres_to_bus(&self, position_m: f64) -> Option<i32> {
        if position_m.is_nan() {
            return None;
        }
        Some((position_m * f64::from(self.counts_per_m)).round() as i32)
    }

    /// Counts to metres.
    pub fn counts_to_metres(&self, counts: i64) -> f64 {
        if self.counts_per_m == 0 {
            return 0.0;
        }
        counts as f64 / f64::from(self.counts_per_m)
    }

    /// A velocity in counts per second to its 32-bit bus value, rounded, saturating.
    pub fn velocity_to_bus(counts_per_s: f64) -> i32 {
        counts_per_s.round() as i32
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn currents_round_trip_within_half_a_permille() {
        let scaling = Scaling::default();
        for current_a in [-12.3, -0.004, 0.0, 0.006, 3.3333, 9.99] {
            let back = scaling.permille_to_current_a(scaling.current_a_to_permille(current_a));
            assert!(
                (back - current_a).abs() <= 0.005 + 1e-12,
                "{current_a} -> {back}"
            );
        }
        assert_eq!(scaling.current_a_to_permille(1e9), i16::MAX);
    }
}
