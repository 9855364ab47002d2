//! Reference trajectories: position, velocity and acceleration per encoder channel over time.
//!
//! A [`Reference`] is built once from a [`ReferenceConfig`] (a TOML table such as
//! `{ kind = "step34" }`) and evaluated every cycle with [`Reference::evaluate`], which does
//! not allocate. Kinds:
//!
//! * `ramp33`: seed 000, eq. (33), on channels 0 and 1 (both drives get the same `yd`);
//! * `step34`: seed 000, eq. (34), on channels 0 and 1;
//! * `step`: a step of a given amplitude per channel between `start_s` and `end_s` (seed
//!   003's 100 um / 100 urad steps);
//! * `jerk-limited`: a third-order (7-segment) point-to-point move per channel with limits
//!   on velocity, acceleration and jerk; all channels move in proportion and arrive together.
//!
//! ```
//! use controllers::reference::{Reference, ReferenceConfig, ReferencePoint};
//! let table: toml::Table = toml::from_str(r#"kind = "step34""#).unwrap();
//! let reference = ReferenceConfig::from_table(&table).unwrap().build().unwrap();
//! let mut point = ReferencePoint::default();
//! reference.evaluate(1.5, &mut point);
//! assert_eq!(point.position_m[..2], [0.1, 0.1]);
//! ```

use serde::Deserialize;

use crate::law::MAX_ENCODERS;
// Defined in `law`, with the law input that carries it.
pub use crate::law::ReferencePoint;

/// Why a reference configuration was rejected. Field names are those of the TOML table.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ReferenceError {
    /// The table does not deserialise (unknown `kind`, unknown field, wrong type).
    #[error("reference: {message}")]
    Parse {
        /// The TOML deserialiser's message, naming the field.
        message: String,
    },
    /// A field has a value outside its allowed range.
    #[error("reference.{field}: {message}")]
    InvalidField {
        /// Field name as written in the table.
        field: &'static str,
        /// What is wrong, with the value.
        message: String,
    },
}

fn invalid(field: &'static str, message: String) -> ReferenceError {
    ReferenceError::InvalidField { field, message }
}

fn check_finite(field: &'static str, value: f64) -> Result<f64, ReferenceError> {
    if value.is_finite() {
        Ok(value)
    } else {
        Err(invalid(field, format!("must be finite (got {value})")))
    }
}

/// Default hold position of [`ReferenceConfig::Ramp33`] \[m\]; see there.
pub const RAMP33_DEFAULT_HOLD_M: f64 = 1.9;

/// A reference trajectory as written in a scenario TOML table.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(tag = "kind", deny_unknown_fields)]
pub enum ReferenceConfig {
    /// Seed 000, eq. (33): `2.5 t^2` for `t < 0.2`, `t - 0.1` for `0.2 <= t < 2`, then hold.
    ///
    /// Departure: the seed prints the hold value as 2.4 m, but `t - 0.1` reaches 1.9 m at
    /// `t = 2`, so 2.4 would be a 0.5 m position jump that the smooth speed curves of the
    /// seed's Figure 10 do not show. We hold at 1.9 m by default; set `hold_m = 2.4` to
    /// reproduce the printed equation.
    #[serde(rename = "ramp33")]
    Ramp33 {
        /// Position held for `t >= 2 s` \[m\].
        #[serde(default = "ramp33_default_hold")]
        hold_m: f64,
    },
    /// Seed 000, eq. (34): 0 for `t < 1`, 0.1 m for `1 <= t < 2`, 0 for `t >= 2`.
    #[serde(rename = "step34")]
    Step34 {},
    /// A step per channel: `amplitude[c]` for `start_s <= t < end_s`, 0 otherwise.
    #[serde(rename = "step")]
    Step {
        /// Step height per channel \[m or rad\]; at most `MAX_ENCODERS` entries.
        amplitude: Vec<f64>,
        /// Time of the rising edge \[s\].
        #[serde(default)]
        start_s: f64,
        /// Time of the falling edge \[s\]; absent: hold forever.
        #[serde(default)]
        end_s: Option<f64>,
    },
    /// A jerk-limited point-to-point move from 0 to `distance[c]` on each channel.
    #[serde(rename = "jerk-limited")]
    JerkLimited {
        /// Travel per channel \[m or rad\]; at most `MAX_ENCODERS` entries.
        distance: Vec<f64>,
        /// Start of the move \[s\].
        #[serde(default)]
        start_s: f64,
        /// Velocity limit of the longest channel \[m/s\].
        max_velocity_m_s: f64,
        /// Acceleration limit of the longest channel \[m/s^2\].
        max_acceleration_m_s2: f64,
        /// Jerk limit of the longest channel \[m/s^3\].
        max_jerk_m_s3: f64,
    },
}

fn ramp33_default_hold() -> f64 {
    RAMP33_DEFAULT_HOLD_M
}

impl ReferenceConfig {
    /// Deserialises a TOML table such as `{ kind = "step", amplitude = [1e-4, 0, 0] }`.
    pub fn from_table(table: &toml::Table) -> Result<Self, ReferenceError> {
        ReferenceConfig::deserialize(toml::Value::Table(table.clone())).map_err(|err| {
            ReferenceError::Parse {
                message: err.message().to_string(),
            }
        })
    }

    /// Validates the configuration and precomputes the trajectory.
    pub fn build(&self) -> Result<Reference, ReferenceError> {
        match self {
            ReferenceConfig::Ramp33 { hold_m } => Ok(Reference::Ramp33 {
                hold_m: check_finite("hold_m", *hold_m)?,
            }),
            ReferenceConfig::Step34 {} => Ok(Reference::Step34),
            ReferenceConfig::Step {
                amplitude,
                start_s,
                end_s,
            } => {
                let amplitude = channel_array("amplitude", amplitude)?;
                check_finite("start_s", *start_s)?;
                let end_s = match end_s {
                    None => f64::INFINITY,
                    Some(end) if end.is_finite() && *end > *start_s => *end,
                    Some(end) => {
                        return Err(invalid(
                            "end_s",
                            format!("must be finite and > start_s = {start_s} (got {end})"),
                        ))
                    }
                };
                Ok(Reference::Step {
                    amplitude,
                    start_s: *start_s,
                    end_s,
                })
            }
            ReferenceConfig::JerkLimited {
                distance,
                start_s,
                max_velocity_m_s,
                max_acceleration_m_s2,
                max_jerk_m_s3,
            } => {
                let distance = channel_array("distance", distance)?;
                check_finite("start_s", *start_s)?;
                for (field, value) in [
                    ("max_velocity_m_s", *max_velocity_m_s),
                    ("max_acceleration_m_s2", *max_acceleration_m_s2),
                    ("max_jerk_m_s3", *max_jerk_m_s3),
                ] {
                    if !(value.is_finite() && value > 0.0) {
                        return Err(invalid(
                            field,
                            format!("must be finite and > 0 (got {value})"),
                        ));
                    }
                }
                let longest = distance.iter().fold(0.0f64, |m, d| m.max(d.abs()));
                let profile = JerkLimitedProfile::new(
                    longest,
                    *max_velocity_m_s,
                    *max_acceleration_m_s2,
                    *max_jerk_m_s3,
                );
                let mut scale = [0.0; MAX_ENCODERS];
                if longest > 0.0 {
                    for (s, d) in scale.iter_mut().zip(distance.iter()) {
                        *s = d / longest;
                    }
                }
                Ok(Reference::JerkLimited {
                    profile,
                    start_s: *start_s,
                    scale,
                })
            }
        }
    }
}

fn channel_array(
    field: &'static str,
    values: &[f64],
) -> Result<[f64; MAX_ENCODERS], ReferenceError> {
    if values.is_empty() || values.len() > MAX_ENCODERS {
        return Err(invalid(
            field,
            format!(
                "expected 1 to {MAX_ENCODERS} channels, got {}",
                values.len()
            ),
        ));
    }
    let mut out = [0.0; MAX_ENCODERS];
    for (idx, (o, v)) in out.iter_mut().zip(values).enumerate() {
        if !v.is_finite() {
            return Err(invalid(
                field,
                format!("channel {idx} must be finite (got {v})"),
            ));
        }
        *o = *v;
    }
    Ok(out)
}

/// A built reference trajectory; [`evaluate`](Reference::evaluate) never allocates.
///
/// The jerk-limited variant is large (its segment table); it is built once and evaluated
/// in place, and boxing it would put a pointer chase in every cycle.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Reference {
    /// Seed 000, eq. (33) on channels 0 and 1, holding at `hold_m`.
    Ramp33 {
        /// Position held for `t >= 2 s` \[m\].
        hold_m: f64,
    },
    /// Seed 000, eq. (34) on channels 0 and 1.
    Step34,
    /// Step per channel between `start_s` and `end_s`.
    Step {
        /// Height per channel.
        amplitude: [f64; MAX_ENCODERS],
        /// Rising edge \[s\].
        start_s: f64,
        /// Falling edge \[s\] (infinite: none).
        end_s: f64,
    },
    /// Jerk-limited move; channel `c` follows `scale[c]` times the profile.
    JerkLimited {
        /// Profile of the longest channel.
        profile: JerkLimitedProfile,
        /// Start of the move \[s\].
        start_s: f64,
        /// Distance of each channel divided by the longest distance.
        scale: [f64; MAX_ENCODERS],
    },
}

impl Reference {
    /// How many channels, from 0, the reference defines: 2 for the seed-000 references (the
    /// two drives of the dual-drive axis), all for per-channel steps and moves. Channels
    /// beyond are not tracked (the tracking error of those axes is not reported).
    pub fn tracked_channels(&self) -> usize {
        match self {
            Reference::Ramp33 { .. } | Reference::Step34 => 2,
            Reference::Step { .. } | Reference::JerkLimited { .. } => MAX_ENCODERS,
        }
    }

    /// Writes the reference at time `time_s` into `out` (all channels; unused ones are 0).
    pub fn evaluate(&self, time_s: f64, out: &mut ReferencePoint) {
        *out = ReferencePoint::default();
        match *self {
            Reference::Ramp33 { hold_m } => {
                // seed 000, eq. (33); t <= 0 is treated as the first branch's start (0).
                let (p, v, a) = if time_s <= 0.0 {
                    (0.0, 0.0, 0.0)
                } else if time_s < 0.2 {
                    (2.5 * time_s * time_s, 5.0 * time_s, 5.0)
                } else if time_s < 2.0 {
                    (time_s - 0.1, 1.0, 0.0)
                } else {
                    (hold_m, 0.0, 0.0)
                };
                set_pair(out, p, v, a);
            }
            Reference::Step34 => {
                // seed 000, eq. (34).
                let p = if (1.0..2.0).contains(&time_s) {
                    0.1
                } else {
                    0.0
                };
                set_pair(out, p, 0.0, 0.0);
            }
            Reference::Step {
                amplitude,
                start_s,
                end_s,
            } => {
                if time_s >= start_s && time_s < end_s {
                    out.position_m = amplitude;
                }
            }
            Reference::JerkLimited {
                profile,
                start_s,
                scale,
            } => {
                let (p, v, a) = profile.evaluate(time_s - start_s);
                for (c, s) in scale.iter().enumerate() {
                    out.position_m[c] = s * p;
                    out.velocity_m_s[c] = s * v;
                    out.acceleration_m_s2[c] = s * a;
                }
            }
        }
    }

    /// Time after which the reference no longer changes \[s\] (infinite if it never settles).
    pub fn settle_time_s(&self) -> f64 {
        match *self {
            Reference::Ramp33 { .. } => 2.0,
            Reference::Step34 => 2.0,
            Reference::Step { start_s, end_s, .. } => {
                if end_s.is_finite() {
                    end_s
                } else {
                    start_s
                }
            }
            Reference::JerkLimited {
                profile, start_s, ..
            } => start_s + profile.duration_s(),
        }
    }
}

fn set_pair(out: &mut ReferencePoint, p: f64, v: f64, a: f64) {
    for c in 0..2 {
        out.position_m[c] = p;
        out.velocity_m_s[c] = v;
        out.acceleration_m_s2[c] = a;
    }
}

/// A symmetric third-order (7-segment) rest-to-rest profile from 0 to `distance` (>= 0).
///
/// Segments: jerk `+j, 0, -j` (accelerate), cruise, `-j, 0, +j` (decelerate). When the
/// distance is too short to reach the velocity or acceleration limit, the corresponding
/// constant segments vanish and the peak is lowered, so the limits are never exceeded.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JerkLimitedProfile {
    /// Jerk of each segment.
    jerk: [f64; 7],
    /// Start time of each segment and the end time.
    t: [f64; 8],
    /// (position, velocity, acceleration) at each segment start and at the end.
    state: [(f64, f64, f64); 8],
}

impl JerkLimitedProfile {
    /// Time-optimal profile for the limits. Arguments must be finite, `distance >= 0` and
    /// limits `> 0` (checked by [`ReferenceConfig::build`]); a zero distance stays at 0.
    pub fn new(distance: f64, v_max: f64, a_max: f64, j_max: f64) -> Self {
        let d = distance.max(0.0);
        // Acceleration phase reaching peak velocity v: its duration is v/a + a/j when the
        // acceleration limit is reached (v j >= a^2), else 2 sqrt(v/j); it covers v T / 2.
        let accel_time = |v: f64| {
            if v * j_max >= a_max * a_max {
                v / a_max + a_max / j_max
            } else {
                2.0 * (v / j_max).sqrt()
            }
        };
        let mut v_peak = v_max;
        let mut t_cruise = 0.0;
        let t_acc_full = accel_time(v_max);
        if d >= v_max * t_acc_full {
            t_cruise = (d - v_max * t_acc_full) / v_max;
        } else {
            // Velocity limit not reached: v T(v) = d.
            let v_with_a = 0.5
                * a_max
                * (-a_max / j_max + (a_max * a_max / (j_max * j_max) + 4.0 * d / a_max).sqrt());
            v_peak = if v_with_a * j_max >= a_max * a_max {
                v_with_a
            } else {
                (0.5 * d * j_max.sqrt()).powf(2.0 / 3.0)
            };
        }
        let (t_jerk, t_const_acc) = if v_peak * j_max >= a_max * a_max {
            (a_max / j_max, v_peak / a_max - a_max / j_max)
        } else {
            ((v_peak / j_max).sqrt(), 0.0)
        };
        let durations = [
            t_jerk,
            t_const_acc,
            t_jerk,
            t_cruise,
            t_jerk,
            t_const_acc,
            t_jerk,
        ];
        let jerk = [j_max, 0.0, -j_max, 0.0, -j_max, 0.0, j_max];
        let mut t = [0.0; 8];
        let mut state = [(0.0, 0.0, 0.0); 8];
        for seg in 0..7 {
            t[seg + 1] = t[seg] + durations[seg];
            state[seg + 1] = integrate(state[seg], jerk[seg], durations[seg]);
        }
        if d == 0.0 {
            state = [(0.0, 0.0, 0.0); 8];
        } else {
            // Remove the round-off of the segment sums so the move ends exactly at d.
            state[7] = (d, 0.0, 0.0);
        }
        Self { jerk, t, state }
    }

    /// Total duration \[s\].
    pub fn duration_s(&self) -> f64 {
        self.t[7]
    }

    /// `(position, velocity, acceleration)` at `time_s` after the start; 0 before, the
    /// distance after the end.
    pub fn evaluate(&self, time_s: f64) -> (f64, f64, f64) {
        if time_s.is_nan() || time_s <= 0.0 {
            return (0.0, 0.0, 0.0);
        }
        if time_s >= self.t[7] {
            return (self.state[7].0, 0.0, 0.0);
        }
        let mut seg = 0;
        while seg < 6 && time_s >= self.t[seg + 1] {
            seg += 1;
        }
        integrate(self.state[seg], self.jerk[seg], time_s - self.t[seg])
    }
}

fn integrate((p, v, a): (f64, f64, f64), jerk: f64, dt: f64) -> (f64, f64, f64) {
    (
        p + v * dt + a * dt * dt / 2.0 + jerk * dt * dt * dt / 6.0,
        v + a * dt + jerk * dt * dt / 2.0,
        a + jerk * dt,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<Reference, ReferenceError> {
        let table: toml::Table = toml::from_str(text).unwrap();
        ReferenceConfig::from_table(&table)?.build()
    }

    fn at(reference: &Reference, time_s: f64) -> ReferencePoint {
        let mut p = ReferencePoint::default();
        reference.evaluate(time_s, &mut p);
        p
    }

    #[test]
    fn step34_matches_seed_equation_on_both_drives() {
        let r = parse(r#"kind = "step34""#).unwrap();
        for (t, expected) in [
            (0.5, 0.0),
            (0.999, 0.0),
            (1.0, 0.1),
            (1.99, 0.1),
            (2.0, 0.0),
            (5.0, 0.0),
        ] {
            let p = at(&r, t);
            assert_eq!(p.position_m[0], expected, "t={t}");
            assert_eq!(p.position_m[1], expected, "t={t}");
            assert_eq!(p.position_m[2], 0.0);
        }
    }

    #[test]
    fn ramp33_is_continuous_and_holds_at_default() {
        let r = parse(r#"kind = "ramp33""#).unwrap();
        let p = at(&r, 0.1);
        assert!((p.position_m[0] - 0.025).abs() < 1e-15 && (p.velocity_m_s[1] - 0.5).abs() < 1e-15);
        // Continuity at the 0.2 s switch, in position and velocity.
        let (before, after) = (at(&r, 0.2 - 1e-9), at(&r, 0.2));
        assert!((before.position_m[0] - after.position_m[0]).abs() < 1e-8);
        assert!((before.velocity_m_s[0] - after.velocity_m_s[0]).abs() < 1e-7);
        assert!((at(&r, 2.0 - 1e-9).position_m[0] - at(&r, 2.0).position_m[0]).abs() < 1e-8);
        assert_eq!(at(&r, 3.0).position_m[0], 1.9);
        let printed = parse("kind = \"ramp33\"\nhold_m = 2.4").unwrap();
        assert_eq!(at(&printed, 3.0).position_m[1], 2.4);
    }

    #[test]
    fn step_per_channel_rises_and_falls() {
        let r =
            parse("kind = \"step\"\namplitude = [0, 1e-4, 0]\nstart_s = 0.1\nend_s = 0.5").unwrap();
        assert_eq!(at(&r, 0.05).position_m, [0.0; MAX_ENCODERS]);
        assert_eq!(at(&r, 0.2).position_m[..3], [0.0, 1e-4, 0.0]);
        assert_eq!(at(&r, 0.5).position_m[1], 0.0);
        let hold = parse("kind = \"step\"\namplitude = [1e-4]").unwrap();
        assert_eq!(at(&hold, 100.0).position_m[0], 1e-4);
    }

    #[test]
    fn config_errors_name_the_field() {
        let e =
            parse("kind = \"step\"\namplitude = [1e-4]\nstart_s = 1.0\nend_s = 0.5").unwrap_err();
        assert!(e.to_string().starts_with("reference.end_s:"), "{e}");
        let e = parse("kind = \"step\"\namplitude = []").unwrap_err();
        assert!(e.to_string().starts_with("reference.amplitude:"), "{e}");
        let e = parse("kind = \"step\"\namplitude = [1, 2, 3, 4, 5]").unwrap_err();
        assert!(e.to_string().contains("got 5"), "{e}");
        let e = parse("kind = \"step34\"\namplitud = 3").unwrap_err();
        assert!(e.to_string().contains("amplitud"), "{e}");
        let e = parse("kind = \"ramp\"").unwrap_err();
        assert!(e.to_string().contains("ramp"), "{e}");
        let e = parse(
            "kind = \"jerk-limited\"\ndistance = [0.1]\nmax_velocity_m_s = 1\nmax_acceleration_m_s2 = 10\nmax_jerk_m_s3 = -1",
        )
        .unwrap_err();
        assert!(e.to_string().starts_with("reference.max_jerk_m_s3:"), "{e}");
        let e = parse("kind = \"jerk-limited\"\ndistance = [0.1]\nmax_velocity_m_s = 1\nmax_acceleration_m_s2 = 10").unwrap_err();
        assert!(e.to_string().contains("max_jerk_m_s3"), "{e}");
    }

    fn check_profile(distance: f64, v: f64, a: f64, j: f64) {
        let prof = JerkLimitedProfile::new(distance, v, a, j);
        let total = prof.duration_s();
        assert!(total.is_finite() && total > 0.0);
        let n = 20_000;
        let dt = total / n as f64;
        let tol = 1e-9;
        let mut prev = prof.evaluate(0.0);
        let (mut vmax, mut amax) = (0.0f64, 0.0f64);
        for k in 1..=n + 10 {
            let t = k as f64 * dt;
            let cur = prof.evaluate(t);
            vmax = vmax.max(cur.1.abs());
            amax = amax.max(cur.2.abs());
            // Position and velocity are continuous and consistent with the derivatives
            // (trapezoid rule; its error is bounded by the jerk, which switches mid-step).
            assert!(
                (cur.0 - prev.0 - 0.5 * (cur.1 + prev.1) * dt).abs() <= j * dt * dt * dt + 1e-15,
                "t={t}"
            );
            assert!(
                (cur.1 - prev.1 - 0.5 * (cur.2 + prev.2) * dt).abs() <= 0.5 * j * dt * dt + 1e-15,
                "t={t}"
            );
            // Jerk bounded: acceleration changes at most j dt per step.
            assert!(
                (cur.2 - prev.2).abs() <= j * dt * (1.0 + 1e-9) + 1e-12,
                "t={t}"
            );
            prev = cur;
        }
        assert!(vmax <= v * (1.0 + tol), "vmax {vmax} > {v}");
        assert!(amax <= a * (1.0 + tol), "amax {amax} > {a}");
        assert_eq!(prof.evaluate(total + 1.0), (distance, 0.0, 0.0));
        // The end state from the segment sums agrees with the distance.
        let near_end = prof.evaluate(total * (1.0 - 1e-9));
        assert!((near_end.0 - distance).abs() < 1e-6 * distance.max(1e-6));
    }

    #[test]
    fn jerk_limited_profile_respects_limits_in_all_regimes() {
        check_profile(0.5, 0.5, 5.0, 100.0); // all limits reached, cruise
        check_profile(0.02, 0.5, 5.0, 100.0); // velocity not reached, acceleration reached
        check_profile(0.001, 0.5, 5.0, 100.0); // neither reached: pure jerk segments
        check_profile(1.0, 0.1, 5.0, 100.0); // velocity reached before acceleration
        check_profile(1e-4, 0.01, 1.0, 1e3); // seed 003 sized move
    }

    #[test]
    fn jerk_limited_move_is_time_optimal_for_a_known_case() {
        // v=1, a=1, j=1, d=10: T_acc = v/a + a/j = 2, cruise (10 - 2)/1 = 8, total 12.
        let prof = JerkLimitedProfile::new(10.0, 1.0, 1.0, 1.0);
        assert!((prof.duration_s() - 12.0).abs() < 1e-12);
        // Pure jerk: d = 2 v sqrt(v/j) with v = 1/4, j = 1 -> d = 0.25, T = 4 sqrt(v/j) = 2.
        let prof = JerkLimitedProfile::new(0.25, 10.0, 10.0, 1.0);
        assert!((prof.duration_s() - 2.0).abs() < 1e-12);
    }

    #[test]
    fn jerk_limited_channels_move_in_proportion_and_arrive_together() {
        let r = parse(
            "kind = \"jerk-limited\"\ndistance = [0.2, -0.1]\nstart_s = 0.5\nmax_velocity_m_s = 0.5\nmax_acceleration_m_s2 = 5\nmax_jerk_m_s3 = 200",
        )
        .unwrap();
        assert_eq!(at(&r, 0.4).position_m, [0.0; MAX_ENCODERS]);
        let mid = at(&r, 0.7);
        assert!((mid.position_m[1] + 0.5 * mid.position_m[0]).abs() < 1e-15);
        let end = at(&r, r.settle_time_s() + 1e-6);
        assert_eq!(end.position_m[..2], [0.2, -0.1]);
    }

    #[test]
    fn zero_distance_stays_at_rest() {
        let prof = JerkLimitedProfile::new(0.0, 1.0, 1.0, 1.0);
        assert_eq!(prof.evaluate(0.5), (0.0, 0.0, 0.0));
    }
}
