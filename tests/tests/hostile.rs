//! Every subcommand of `hil` given hostile values (NaN, infinities, huge and negative
//! numbers, endless or wrong files, bad names) fails with exit code 1 and one clear error,
//! never a panic, never exit code 2 or 101, never a run of zero cycles.

use tests::hil;

/// `(arguments, a word the error must contain)`.
const CASES: &[(&str, &str)] = &[
    ("run --timeout-s nan", "--timeout-s"),
    ("run --timeout-s inf", "--timeout-s"),
    ("run --timeout-s 1e300", "--timeout-s"),
    ("run --timeout-s=-1", "--timeout-s"),
    ("run --rate-hz 0.1 --duration-s 3", "run.duration_s"),
    ("run --rate-hz nan", "run.rate_hz"),
    ("run --rate-hz 1e300", "run.rate_hz"),
    ("run --duration-s=-5", "run.duration_s"),
    ("run --duration-s inf", "run.duration_s"),
    ("run --load-position-m nan", "load_position_m"),
    ("run --load-position-m 1e300", "l1"),
    ("run --scenario /dev/zero", "/dev/zero"),
    ("run --scenario /nonexistent.toml", "/nonexistent.toml"),
    ("run --scenario /etc/passwd", "/etc/passwd"),
    ("run --instance ../../etc", "instance"),
    ("run --instance ", "instance"),
    ("run --plant nosuch", "nosuch"),
    ("run --controller nosuch", "nosuch"),
    ("run --mode fast", "fast"),
    ("run --plot /dev/null", "--plot"),
    ("run --record /nonexistent-dir/x.mcap", "nonexistent-dir"),
    ("design gslqr --l1 nan", "l1"),
    ("design gslqr --l1 1e300", "l1"),
    ("design gslqr --l1=-1", "l1"),
    ("design gslqr --r 0", "r"),
    ("design gslqr --r nan", "r"),
    ("design gslqr --q 1,2,3", "6"),
    ("design gslqr --q a,b,c,d,e,f", "a"),
    ("design gslqr --l1 0.2 --l2 inf", "l2"),
    ("reproduce seed000 --rate-hz nan", "--rate-hz"),
    ("reproduce seed000 --rate-hz 0", "--rate-hz"),
    ("reproduce seed002 --rate-hz=-1", "--rate-hz"),
    ("reproduce seed003 --rate-hz 1e300", "--rate-hz"),
    (
        "record --instance bad/name --out /tmp/hostile-x.mcap",
        "instance",
    ),
    (
        "record --instance ok --out /nonexistent-dir/x.mcap",
        "nonexistent-dir",
    ),
    (
        "record --instance ok --out /tmp/hostile-y.mcap --scenario /dev/zero",
        "/dev/zero",
    ),
    ("inspect /dev/zero", "/dev/zero"),
    ("inspect /nonexistent.mcap", "/nonexistent.mcap"),
    ("inspect /etc/passwd", "/etc/passwd"),
    ("inspect /tmp", "/tmp"),
    ("replay /dev/zero", "/dev/zero"),
    ("replay /etc/passwd", "/etc/passwd"),
    ("plot /etc/passwd -o /tmp/hostile-plot", "/etc/passwd"),
    ("plot /dev/zero -o /tmp/hostile-plot", "/dev/zero"),
    ("bench model --steps 0", "steps"),
    ("bench transport --iterations 0", "--iterations"),
    ("bench transport --pin 99,99", "99"),
    ("bench transport --rounds 0", "--rounds"),
    ("bench transport --iterations 3 --rounds 4", "--rounds"),
    ("bench loop --rates-hz nan", "rate"),
    ("bench loop --rates-hz 0", "rate"),
    ("bench loop --duration-s inf", "duration"),
    ("bench scaling --controllers 0", "--controllers"),
    ("bench scaling --bytes 0", "--bytes"),
    ("bench scaling --bytes 99999999999", "--bytes"),
    ("bench can --nodes 0", "--nodes"),
    ("bench can --cycles 0", "--cycles"),
    ("bench can --bitrate 0", "--bitrate"),
    (
        "can-bridge --role nosuch --instance x --iface vcan0",
        "nosuch",
    ),
    (
        "can-bridge --role drive-sim --instance hostile --iface nosuchcan",
        "nosuchcan",
    ),
    ("plant-server --scenario /dev/zero", "/dev/zero"),
    ("plant-server --instance ../x", "instance"),
    ("controller --index 99", "99"),
    ("controller --scenario /dev/zero", "/dev/zero"),
    ("nosuchcommand", "nosuchcommand"),
    ("run --nosuchflag", "nosuchflag"),
];

#[test]
fn every_subcommand_rejects_hostile_values_with_exit_code_1_and_no_panic() {
    let mut failures = Vec::new();
    for (args, word) in CASES {
        let argv: Vec<&str> = args.split(' ').collect();
        let out = hil(&argv);
        let stderr = String::from_utf8_lossy(&out.stderr);
        let code = out.status.code();
        if code != Some(1) || stderr.contains("panicked") || !stderr.contains(word) {
            failures.push(format!(
                "hil {args}: exit {code:?}, stderr: {}",
                stderr.trim()
            ));
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}
