//! A scenario's expectations as a `#[test]` in your own crate: add `hiltest` as a
//! dev-dependency, build `hil` (`cargo build -p hil`), and `cargo test` runs the scenario
//! as real processes and fails with every broken expectation, measured vs limit.

use std::path::Path;

#[test]
fn the_k1_decoupling_steps_z_without_cross_talk() {
    let scenario =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/tests/seed003/decoupled-k1.toml");
    let result = hiltest::run_file(&scenario, &hiltest::TestOptions::default()).unwrap();
    result.assert_passed();
    // Every expectation's measured value is there to look at, too.
    let rise = result.check("rise_time_s").unwrap();
    assert!(rise.measured.unwrap() > 0.0);
}

#[test]
fn a_limit_the_run_does_not_meet_fails_the_test_with_measured_and_limit() {
    let dir = tempfile::tempdir().unwrap();
    let scenario = dir.path().join("too-strict.toml");
    let text = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/tests/seed003/decoupled-k1.toml"),
    )
    .unwrap();
    // The z step overshoots by about 43 %: a 10 % limit must fail.
    std::fs::write(&scenario, text.replace("limit = 54\n", "limit = 10\n")).unwrap();
    let result = hiltest::run_file(&scenario, &hiltest::TestOptions::default()).unwrap();
    assert!(!result.passed);
    let panic = std::panic::catch_unwind(|| result.assert_passed()).unwrap_err();
    let message = panic.downcast_ref::<String>().unwrap();
    assert!(
        message.contains("overshoot_percent[z] <= 10: measured 42.")
            && message.contains("limit <= 10 %"),
        "{message}"
    );
}
