//! A PD position controller of your own, in the loop through the Rust SDK: both gantry
//! drives follow a 1 mm step. The same law, operation for operation, is in
//! `examples/c/pd_controller.c` and `examples/python/pd_controller.py`; in lockstep the three
//! give bit-identical runs (tests/tests/sdk.rs).
//!
//! Run it: `cargo build --release -p pd-controller` then
//! `cargo run --release --bin hil -- run --scenario examples/pd-rust.toml`.

use hil_sdk::{Config, Controller};

/// Setpoint of both drives [m].
const SETPOINT_M: f64 = 1e-3;
/// Proportional gain [V/m].
const KP_V_PER_M: f64 = 1500.0;
/// Derivative gain on the finite-difference velocity [V s/m].
const KD_V_S_PER_M: f64 = 5.0;
/// Output clamp [V].
const LIMIT_V: f64 = 300.0;

fn main() {
    if let Err(e) = run() {
        eprintln!("pd-controller: error: {e}");
        std::process::exit(1);
    }
}

fn run() -> Result<(), hil_sdk::SdkError> {
    let controller = Controller::connect(Config::from_env()?)?;
    let resolution_m = controller.config().encoder_resolution_m;
    let period_s = controller.config().period_ns() as f64 * 1e-9;
    let mut previous_m: Option<[f64; 2]> = None;
    let summary = controller.run(|sample, command| {
        let y_m = [
            sample.encoder_counts[0] as f64 * resolution_m,
            sample.encoder_counts[1] as f64 * resolution_m,
        ];
        let last_m = previous_m.unwrap_or(y_m);
        for drive in 0..2 {
            let velocity_m_s = (y_m[drive] - last_m[drive]) / period_s;
            let u_v = KP_V_PER_M * (SETPOINT_M - y_m[drive]) - KD_V_S_PER_M * velocity_m_s;
            command.uq_v[drive] = u_v.clamp(-LIMIT_V, LIMIT_V);
            command.ud_v[drive] = 0.0;
            command.reference_m[drive] = SETPOINT_M;
        }
        previous_m = Some(y_m);
    })?;
    eprintln!(
        "pd-controller: answered {} samples, skipped {}",
        summary.n_answered, summary.n_skipped
    );
    Ok(())
}
