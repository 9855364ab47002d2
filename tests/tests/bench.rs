//! `hil bench scaling` end to end: the controller fan-out and the payload ping-pong run as
//! real processes and report every round trip; bad flags are errors naming the flag. No
//! timing is asserted (figures are printed, not tested).

use tests::{hil_fails, hil_ok, json};

#[test]
fn scaling_bench_measures_every_round_trip_of_each_row_and_all_processes_cpu() {
    let out = hil_ok(&[
        "bench",
        "scaling",
        "--json",
        "--iterations",
        "200",
        "--warmup",
        "20",
        "--controllers",
        "1,4",
        "--bytes",
        "128,524288",
    ]);
    let table = json(&out);
    let controllers = table["controllers"].as_array().expect("controllers rows");
    let asked: Vec<u64> = controllers
        .iter()
        .filter(|r| r["reference"] == false)
        .map(|r| r["n_controllers"].as_u64().unwrap())
        .collect();
    assert_eq!(asked, [1, 4]);
    // Each row's growth is against one controller with the same wait strategy (a reference
    // row is added when the default picks another strategy for 4 than for 1).
    for row in controllers {
        let one = controllers
            .iter()
            .find(|r| r["n_controllers"] == 1 && r["wait"] == row["wait"])
            .unwrap_or_else(|| panic!("no one-controller row for {row}"));
        let ratio = row["p50_ns"].as_f64().unwrap() / one["p50_ns"].as_f64().unwrap();
        let reported = row["p50_over_one"].as_f64().unwrap();
        assert!((ratio - reported).abs() < 1e-9, "{row}");
        assert_eq!(
            row["at_most_linear"],
            reported <= row["n_controllers"].as_f64().unwrap(),
            "{row}"
        );
    }
    assert!(controllers
        .iter()
        .filter(|r| r["reference"] == true)
        .all(|r| r["n_controllers"] == 1));
    let payload = table["payload"].as_array().expect("payload rows");
    let sizes: Vec<(u64, &str)> = payload
        .iter()
        .map(|r| {
            (
                r["bytes"].as_u64().unwrap(),
                r["transport"].as_str().unwrap(),
            )
        })
        .collect();
    assert_eq!(
        sizes,
        [
            (128, "iceoryx2"),
            (128, "uds"),
            (524288, "iceoryx2"),
            (524288, "uds")
        ]
    );
    for row in controllers.iter().chain(payload) {
        assert_eq!(row["samples"], 200, "every round trip recorded: {row}");
        assert!(row["cpu_s"].as_f64().unwrap() > 0.0, "CPU counted: {row}");
        assert!(row["min_ns"].as_u64().unwrap() <= row["p50_ns"].as_u64().unwrap());
        assert!(row["p50_ns"].as_u64().unwrap() <= row["max_ns"].as_u64().unwrap());
    }
}

#[test]
fn scaling_bench_rejects_bad_flags_naming_them() {
    for (args, needle) in [
        (&["--controllers", "0"][..], "--controllers"),
        (&["--controllers", "9"][..], "--controllers"),
        (&["--bytes", "100"][..], "--bytes"),
        (&["--wait", "uds"][..], "--wait"),
        (&["--iterations", "0"][..], "--iterations"),
    ] {
        let mut full = vec!["bench", "scaling"];
        full.extend_from_slice(args);
        let stderr = hil_fails(&full);
        assert!(
            stderr.contains(needle),
            "{args:?}: {needle} not in {stderr}"
        );
    }
}

#[test]
fn transport_bench_measures_every_round_trip_in_rounds_and_its_ratios_are_those_rounds() {
    let out = hil_ok(&[
        "bench",
        "transport",
        "--json",
        "--only",
        "seqlock,iceoryx2-blackboard,iceoryx2-chunk-seqlock,hil-spin",
        "--iterations",
        "301",
        "--warmup",
        "20",
        "--rounds",
        "3",
    ]);
    let table = json(&out);
    assert_eq!(table["rounds"], 3);
    let rows = table["rows"].as_array().expect("rows");
    let names: Vec<&str> = rows
        .iter()
        .map(|r| r["transport"].as_str().unwrap())
        .collect();
    assert_eq!(
        names,
        [
            "seqlock",
            "iceoryx2-blackboard",
            "iceoryx2-chunk-seqlock",
            "hil-spin"
        ]
    );
    let round_p50 = |row: &serde_json::Value| -> Vec<f64> {
        row["round_p50_ns"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect()
    };
    let seqlock = round_p50(&rows[0]);
    for row in rows {
        assert_eq!(row["samples"], 301, "every round trip recorded: {row}");
        let p50s = round_p50(row);
        assert_eq!(p50s.len(), 3, "one median per round: {row}");
        let ratios: Vec<f64> = row["p50_over_seqlock_rounds"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        for ((ratio, p50), seqlock_p50) in ratios.iter().zip(&p50s).zip(&seqlock) {
            assert!((ratio - p50 / seqlock_p50).abs() < 1e-9, "{row}");
        }
        let mut sorted = ratios.clone();
        sorted.sort_by(f64::total_cmp);
        assert_eq!(
            row["p50_over_seqlock"].as_f64().unwrap(),
            sorted[1],
            "the median round's ratio: {row}"
        );
        assert!(row["cpu_s"].as_f64().unwrap() > 0.0, "CPU counted: {row}");
    }
}

#[test]
fn loop_bench_splits_its_misses_into_late_ticks_and_late_answers_and_pools_its_rounds() {
    let out = hil_ok(&[
        "bench",
        "loop",
        "--json",
        "--rates-hz",
        "1000",
        "--duration-s",
        "0.3",
        "--rounds",
        "2",
        "--display-pairs",
        "0",
    ]);
    let table = json(&out);
    let row = &table["rows"][0];
    assert_eq!(row["cycles"], 2 * 299, "cycle 0 starts the clock: {row}");
    let misses = row["deadline_misses"].as_u64().unwrap();
    let late_ticks = row["late_tick_misses"].as_u64().unwrap();
    assert!(late_ticks <= misses, "{row}");
    let rate = |key: &str| row[key].as_f64().unwrap();
    assert!(
        (rate("late_tick_miss_rate") + rate("answer_miss_rate") - rate("miss_rate")).abs() < 1e-12,
        "{row}"
    );
    assert!(
        (rate("late_tick_miss_rate") - late_ticks as f64 / 598.0).abs() < 1e-12,
        "{row}"
    );
    for baseline in ["baseline", "baseline_loop_cpus"] {
        assert_eq!(row[baseline]["cycles"], 2 * 300, "{row}");
    }
    // The pooled rates are the rounds' counts summed: their mean, as the rounds are alike.
    let rounds = row["rounds"].as_array().expect("rounds");
    assert_eq!(rounds.len(), 2, "{row}");
    let mean = |key: &str| rounds.iter().map(|r| r[key].as_f64().unwrap()).sum::<f64>() / 2.0;
    assert!(
        (mean("miss_rate") - rate("miss_rate")).abs() < 1e-12,
        "{row}"
    );
    assert!(
        (mean("baseline_loop_cpus_miss_rate")
            - row["baseline_loop_cpus"]["miss_rate"].as_f64().unwrap())
        .abs()
            < 1e-12,
        "{row}"
    );
}

#[test]
fn breakdown_times_every_step_of_each_path_ours_and_the_seqlock_included() {
    let out = hil_ok(&["bench", "breakdown", "--json", "--iterations", "300"]);
    let table = json(&out);
    let rows = table["rows"].as_array().expect("rows");
    let steps_of = |transport: &str| -> Vec<String> {
        rows.iter()
            .filter(|r| r["transport"] == transport)
            .flat_map(|r| r["steps"].as_array().unwrap().iter())
            .map(|s| s[0].as_str().unwrap().to_string())
            .collect()
    };
    // Each path: the ping side's steps, then the pong side's.
    for (transport, n_steps) in [
        ("iceoryx2 publish-subscribe", 9),
        ("iceoryx2 blackboard", 5),
        ("our boards (lanes)", 3),
        ("seqlock (the physical limit)", 3),
    ] {
        let steps = steps_of(transport);
        assert_eq!(steps.len(), n_steps, "{transport}: {steps:?}");
        assert!(steps[0].starts_with("ping:") && steps.last().unwrap().starts_with("pong:"));
    }
    assert!(
        steps_of("our boards (lanes)")
            .iter()
            .any(|s| s.contains("notify")),
        "the post of our path names what it includes"
    );
    fails_naming_flag(&["bench", "breakdown", "--iterations", "0"], "--iterations");
}

fn fails_naming_flag(args: &[&str], flag: &str) {
    let stderr = hil_fails(args);
    assert!(stderr.contains(flag), "{args:?}: {stderr}");
}
