//! The plant-server loop in-process over iceoryx2's process-local service variant, with a
//! scripted controller thread: command semantics that a user relies on.

use std::sync::atomic::AtomicBool;
use std::thread;

use models::DriveVoltages;
use plant_server::server::{self, ServerOptions};
use runtime::iceoryx2::prelude::local;
use runtime::ipc::HilServices;
use runtime::scenario::Scenario;
use runtime::wait::{receive_next, WaitStrategy};
use runtime::wire::{self, Command};

/// How long a test's peers wait for the plant's services.
const STARTUP: std::time::Duration = std::time::Duration::from_secs(5);

fn scenario(n_cycles: u32, virtual_latency_us: f64) -> Scenario {
    let mut s = Scenario::default_scenario();
    s.run.duration_s = n_cycles as f64 / s.run.rate_hz;
    s.run.virtual_latency_us = virtual_latency_us;
    s.run.startup_timeout_s = 5.0;
    s
}

/// Runs the plant with a scripted controller: `script(seq)` returns the commands to send for
/// each sample (in order).
fn run_with(
    scenario: &Scenario,
    instance: &str,
    script: impl Fn(u64) -> Vec<Command> + Send + 'static,
) -> runtime::report::RunReport {
    let options = ServerOptions {
        instance: instance.to_string(),
        expect_recorders: 0,
        expect_monitors: 0,
        expect_pids: Vec::new(),
    };
    run_with_options(scenario, &options, script)
}

/// A controller (id 1) that answers every sample with `script(seq)` until the end of the
/// run. Its command board holds the latest command only, so when a script posts several
/// for one sample, it waits for each to appear on the plant's stream of received commands
/// before it posts the next (none is overwritten unread).
fn fake_controller(instance: &str, script: impl Fn(u64) -> Vec<Command>) {
    let node = runtime::ipc::create_node::<local::Service>(instance, "fake").unwrap();
    let services = HilServices::<local::Service>::open(&node, instance, STARTUP).unwrap();
    let mut rx = services.sample_reader().unwrap();
    let mut tx = services.command_poster(&node, 1).unwrap();
    let mut received = None;
    loop {
        let Some(sample) = receive_next(&mut rx, WaitStrategy::Spin, None, u64::MAX).unwrap()
        else {
            continue;
        };
        if sample.status & wire::SAMPLE_END_OF_RUN != 0 {
            return;
        }
        let commands = script(sample.seq);
        if commands.len() > 1 && received.is_none() {
            received = Some(services.recorder_subscribers().unwrap().1);
        }
        for mut cmd in commands {
            cmd.sample_seq = sample.seq;
            tx.post(&cmd).unwrap();
            if let Some(stream) = &received {
                let give_up = std::time::Instant::now() + STARTUP;
                while stream.try_receive().unwrap().is_none() {
                    assert!(
                        std::time::Instant::now() < give_up,
                        "the plant never read it"
                    );
                    std::hint::spin_loop();
                }
            }
        }
    }
}

/// [`run_with`] with the plant-server's `options`.
fn run_with_options(
    scenario: &Scenario,
    options: &ServerOptions,
    script: impl Fn(u64) -> Vec<Command> + Send + 'static,
) -> runtime::report::RunReport {
    let stop = AtomicBool::new(false);
    thread::scope(|scope| {
        let inst = options.instance.clone();
        let controller = scope.spawn(move || fake_controller(&inst, script));
        let report = server::run::<local::Service>(scenario, options, &stop).unwrap();
        controller.join().unwrap();
        report
    })
}

fn constant(uq: f64) -> Command {
    let mut cmd = Command {
        controller_id: 1,
        drive_mask: 0b11,
        ..Command::default()
    };
    cmd.uq_v[0] = uq;
    cmd.uq_v[1] = uq;
    cmd.reference_m = [0.0; wire::MAX_ENCODERS];
    cmd
}

#[test]
fn command_takes_effect_after_the_virtual_latency() {
    let n_cycles = 50;
    let s = scenario(n_cycles, 20.0);
    let report = run_with(&s, "local-latency", |_| vec![constant(10.0)]);
    assert_eq!(report.cycles, n_cycles as u64);
    assert_eq!(report.deadline_misses, 0);

    // The same physics by hand: each 100 us cycle holds the previous voltage for 20 us.
    let mut plant = server::build_plant(&s).unwrap();
    let mut on = DriveVoltages::default();
    on.uq_v[0] = 10.0;
    on.uq_v[1] = 10.0;
    let mut previous = DriveVoltages::default();
    for _ in 0..n_cycles {
        plant.advance(&previous, 20_000.0 * 1e-9);
        plant.advance(&on, 80_000.0 * 1e-9);
        previous = on;
    }
    let mut expected = [0.0; 4];
    plant.encoder_positions_m(&mut expected[..2]);
    assert_eq!(report.final_position_m, expected[..2].to_vec());

    // And it differs from applying the command at once (the delay is really there).
    let at_once = run_with(&scenario(n_cycles, 0.0), "local-latency-0", |_| {
        vec![constant(10.0)]
    });
    assert_ne!(at_once.final_position_m, report.final_position_m);
}

#[test]
fn command_for_a_drive_the_sender_does_not_own_is_rejected_and_counted() {
    let mut s = scenario(20, 20.0);
    // Controller 1 owns drives 0 and 1 only; drive 2 does not even exist on gantry6.
    s.controllers[0].drives = vec![0, 1];
    let report = run_with(&s, "local-reject", |seq| {
        let mut bad = constant(5.0);
        bad.drive_mask = 0b101;
        let mut nan = constant(5.0);
        nan.uq_v[1] = f64::NAN;
        if seq == 3 {
            vec![bad, nan, constant(0.0)]
        } else {
            vec![constant(0.0)]
        }
    });
    // A drive not owned and a NaN are rejected (a command claiming another controller id
    // than its board's is foreign: `authority`'s tests).
    assert_eq!(report.rejected_commands, 2);
    assert_eq!(report.foreign_commands, 0);
    assert_eq!(report.overwritten_commands, 0);
    assert_eq!(report.cycles, 20);
    assert_eq!(report.deadline_misses, 0);
    // Rejected voltages were never applied: with 0 V throughout the gantry stays at rest.
    assert_eq!(report.final_position_m, vec![0.0, 0.0]);
}

#[test]
fn lockstep_runs_are_bit_identical() {
    let s = scenario(300, 20.0);
    let script = |seq: u64| vec![constant(((seq % 17) as f64 - 8.0) * 0.7)];
    let a = run_with(&s, "local-det-a", script);
    let b = run_with(&s, "local-det-b", script);
    assert_eq!(a.final_position_m, b.final_position_m);
    assert_ne!(a.final_position_m, vec![0.0, 0.0]);
}

#[test]
fn lockstep_run_ends_with_a_fault_when_every_command_publisher_has_gone() {
    let instance = format!("t-gone-{}", std::process::id());
    let scenario = scenario(100, 20.0);
    let stop = AtomicBool::new(false);
    let options = ServerOptions {
        instance: instance.clone(),
        expect_recorders: 0,
        expect_monitors: 0,
        expect_pids: Vec::new(),
    };
    let report = thread::scope(|scope| {
        let inst = instance.clone();
        // Answers samples 0..=9, then leaves (its publisher goes with it).
        let controller = scope.spawn(move || {
            let node = runtime::ipc::create_node::<local::Service>(&inst, "fake").unwrap();
            let services = HilServices::<local::Service>::open(&node, &inst, STARTUP).unwrap();
            let mut rx = services.sample_reader().unwrap();
            let mut tx = services.command_poster(&node, 1).unwrap();
            loop {
                let Some(sample) =
                    receive_next(&mut rx, WaitStrategy::Spin, None, u64::MAX).unwrap()
                else {
                    continue;
                };
                let mut cmd = constant(0.0);
                cmd.sample_seq = sample.seq;
                tx.post(&cmd).unwrap();
                if sample.seq == 9 {
                    return;
                }
            }
        });
        let report = server::run::<local::Service>(&scenario, &options, &stop).unwrap();
        controller.join().unwrap();
        report
    });
    // Sample 10 is published and never answered: the run ends there, not after the
    // startup timeout's "no command ... within 5 s".
    assert_eq!(report.cycles, 11);
    let fault = report.fault.unwrap_or_default();
    assert!(
        fault.contains("sample 10") && fault.contains("every command publisher"),
        "{fault}"
    );
}

/// Runs `scenario` with a constant command while `recorders` recorders and `monitors`
/// telemetry monitors are connected and never drained (their buffers fill up); each
/// recorder reports its progress once (nothing taken) and then stalls.
fn run_with_idle_observers(
    scenario: &Scenario,
    instance: &str,
    recorders: usize,
    monitors: usize,
) -> runtime::report::RunReport {
    let options = ServerOptions {
        instance: instance.to_string(),
        expect_recorders: recorders,
        expect_monitors: monitors,
        expect_pids: Vec::new(),
    };
    let done = AtomicBool::new(false);
    thread::scope(|scope| {
        scope.spawn(|| {
            let node = runtime::ipc::create_node::<local::Service>(instance, "observers").unwrap();
            let services = HilServices::<local::Service>::open(&node, instance, STARTUP).unwrap();
            let _recorders: Vec<_> = (0..recorders)
                .map(|_| {
                    let mut progress = services.progress_publisher().unwrap();
                    let ports = services.recorder_subscribers().unwrap();
                    // Until the plant's handshake has seen it, then never again.
                    for _ in 0..50 {
                        progress
                            .send(&wire::RecorderProgress::default(), 1)
                            .unwrap();
                        thread::sleep(std::time::Duration::from_millis(2));
                    }
                    (progress, ports)
                })
                .collect();
            let _monitors: Vec<_> = (0..monitors)
                .map(|_| services.telemetry_monitor().unwrap())
                .collect();
            while !done.load(std::sync::atomic::Ordering::Relaxed) {
                thread::sleep(std::time::Duration::from_millis(5));
            }
        });
        let report = run_with_options(scenario, &options, |_| vec![constant(0.0)]);
        done.store(true, std::sync::atomic::Ordering::Relaxed);
        report
    })
}

/// More cycles than a subscriber buffer holds (`MAX_SUBSCRIBER_BUFFER` = 8192).
const OVERFLOW_CYCLES: u32 = 9_000;

#[test]
fn a_stalled_recorder_in_realtime_shows_as_undelivered_messages() {
    let mut s = scenario(OVERFLOW_CYCLES, 20.0);
    s.run.mode = runtime::scenario::Mode::Realtime;
    s.run.fault_after_misses = 0;
    let report = run_with_idle_observers(&s, "local-stalled-rec", 1, 0);
    assert_eq!(report.cycles, OVERFLOW_CYCLES as u64);
    // Samples and telemetry beyond the buffer did not reach the recorder: counted.
    assert!(
        report.undelivered_messages >= 2 * (OVERFLOW_CYCLES as u64 - 8192),
        "undelivered {}",
        report.undelivered_messages
    );
}

#[test]
fn a_stalled_recorder_in_lockstep_holds_the_plant_then_ends_the_run_with_a_fault() {
    let mut s = scenario(OVERFLOW_CYCLES, 20.0);
    s.run.startup_timeout_s = 1.0;
    let report = run_with_idle_observers(&s, "local-stalled-rec-ls", 1, 0);
    // The plant ran cycles 0..=2048, a window (8192 / 4 cycles) ahead of the recorder's
    // progress (nothing taken): it never overflowed the recorder's buffers, and it did not
    // wait forever.
    assert_eq!(report.undelivered_messages, 0);
    assert_eq!(report.cycles, 2049);
    let fault = report.fault.unwrap_or_default();
    assert!(fault.contains("recorder made no progress"), "{fault}");
}

#[test]
fn a_stalled_progress_monitor_does_not_count_as_undelivered() {
    let report =
        run_with_idle_observers(&scenario(OVERFLOW_CYCLES, 20.0), "local-stalled-mon", 0, 1);
    assert_eq!(report.cycles, OVERFLOW_CYCLES as u64);
    assert_eq!(report.undelivered_messages, 0);
}

#[test]
fn the_progress_board_ends_with_every_cycle_and_every_round_trip() {
    let n_cycles = 400;
    let s = scenario(n_cycles, 0.0);
    let options = ServerOptions {
        instance: "local-progress".to_string(),
        expect_recorders: 0,
        expect_monitors: 0,
        expect_pids: Vec::new(),
    };
    let stop = AtomicBool::new(false);
    let (report, seen) = thread::scope(|scope| {
        let controller = scope.spawn(|| {
            let inst = &options.instance;
            let node = runtime::ipc::create_node::<local::Service>(inst, "fake").unwrap();
            let services = HilServices::<local::Service>::open(&node, inst, STARTUP).unwrap();
            let mut rx = services.sample_reader().unwrap();
            let mut tx = services.command_poster(&node, 1).unwrap();
            let mut progress = services.run_progress_reader().unwrap();
            let mut seen = Vec::new();
            loop {
                let sample = receive_next(&mut rx, WaitStrategy::Spin, None, u64::MAX)
                    .unwrap()
                    .unwrap();
                if let Some(p) = progress.try_receive() {
                    seen.push(p);
                }
                if sample.status & wire::SAMPLE_END_OF_RUN != 0 {
                    // The plant posts its final figures before the end-of-run sample.
                    seen.extend(progress.try_receive());
                    return seen;
                }
                let mut cmd = constant(1.0);
                cmd.sample_seq = sample.seq;
                tx.post(&cmd).unwrap();
            }
        });
        let report = server::run::<local::Service>(&s, &options, &stop).unwrap();
        (report, controller.join().unwrap())
    });
    let last = seen.last().expect("no progress was posted");
    assert_eq!(last.cycles_done, n_cycles as u64);
    assert_eq!(last.n_cycles, n_cycles as u64);
    assert_eq!(last.round_trip.count, report.round_trip_ns.count);
    // The report's maximum comes from an HDR histogram (3 significant digits).
    let (max, hdr_max) = (
        last.round_trip.max_ns as f64,
        report.round_trip_ns.max as f64,
    );
    assert!(
        (max - hdr_max).abs() <= 1e-3 * hdr_max,
        "{max} vs {hdr_max}"
    );
    assert_eq!(last.tick_lateness.count, 0, "lockstep has no tick lateness");
    assert!(last.started_ns > 0 && last.posted_ns > last.started_ns);
    assert!(
        seen.windows(2)
            .all(|w| w[0].cycles_done <= w[1].cycles_done),
        "progress went back: {seen:?}"
    );
}

/// A realtime scenario at 100 Hz (a period long enough that a loaded machine misses almost
/// nothing) with `n_cycles` cycles and no fault stop on misses.
fn realtime_100hz(n_cycles: u32, start: runtime::scenario::RunStart) -> Scenario {
    let mut s = scenario(n_cycles, 20.0);
    s.run.mode = runtime::scenario::Mode::Realtime;
    s.run.rate_hz = 100.0;
    s.run.duration_s = f64::from(n_cycles) / 100.0;
    s.run.fault_after_misses = 0;
    s.run.start = start;
    s
}

/// A controller script whose first answer (to whichever Sample it sees first) takes
/// 500 ms: it connected, then initializes.
fn slow_first_answer() -> impl Fn(u64) -> Vec<Command> + Send + 'static {
    let initialized = std::sync::atomic::AtomicBool::new(false);
    move |_| {
        if !initialized.swap(true, std::sync::atomic::Ordering::Relaxed) {
            thread::sleep(std::time::Duration::from_millis(500));
        }
        vec![constant(0.0)]
    }
}

#[test]
fn realtime_clock_starts_at_the_controllers_first_answer() {
    use runtime::scenario::RunStart;
    let n = 150;
    let first = run_with(
        &realtime_100hz(n, RunStart::FirstAnswer),
        "local-first-answer",
        slow_first_answer(),
    );
    assert_eq!(first.cycles, u64::from(n));
    assert_eq!(first.fault, None);
    // Cycle 0 is the start handshake: in no timing figure; every other cycle is answered
    // or a miss, and the 500 ms wait is neither a round trip nor wall time.
    assert_eq!(
        first.round_trip_ns.count + first.deadline_misses,
        u64::from(n) - 1
    );
    assert_eq!(first.tick_lateness_ns.count, u64::from(n) - 1);
    // The report counts what was missed against the cycles on the clock: no cycle "lost"
    // for the start handshake.
    assert_eq!(first.timed_cycles(), u64::from(n) - 1);
    let text = first.render_text();
    let line = format!(
        "samples {}/{}, lost {} (cycle 0 started the clock",
        first.round_trip_ns.count,
        n - 1,
        first.deadline_misses
    );
    assert!(text.contains(&line), "want {line:?} in\n{text}");
    assert!(
        first.round_trip_ns.max < 100_000_000,
        "round trip max {} ns",
        first.round_trip_ns.max
    );
    assert!(
        first.wall_s < 1.75,
        "wall {} s (1.5 s of cycles)",
        first.wall_s
    );

    // The same controller with the clock started at once: the 500 ms (50 cycles) are
    // missed deadlines. The other tests of this binary load the machine, and a loaded
    // machine may miss a few deadlines in both runs: compared, not counted.
    let at_once = run_with(
        &realtime_100hz(n, RunStart::Immediately),
        "local-start-at-once",
        slow_first_answer(),
    );
    assert_eq!(
        at_once.round_trip_ns.count + at_once.deadline_misses,
        u64::from(n)
    );
    assert_eq!(at_once.timed_cycles(), u64::from(n));
    assert!(
        at_once.deadline_misses >= 40 && 4 * first.deadline_misses < at_once.deadline_misses,
        "deadline misses: {} when the clock starts at the first answer, {} when at once",
        first.deadline_misses,
        at_once.deadline_misses
    );
    // The plant itself woke in time for those cycles (the controller was slow): they are
    // not misses of the timer's.
    assert!(
        at_once.deadline_misses - at_once.late_tick_misses >= 40,
        "{} deadline misses, {} of them woken past the deadline",
        at_once.deadline_misses,
        at_once.late_tick_misses
    );
    assert!(first.late_tick_misses <= first.deadline_misses);
    // The 500 ms the first answer took are one run of misses in a row.
    assert!(
        at_once.longest_miss_run >= 40
            && (1..=at_once.deadline_misses).contains(&at_once.miss_runs),
        "{} misses in {} runs, longest {}",
        at_once.deadline_misses,
        at_once.miss_runs,
        at_once.longest_miss_run
    );
    assert!(first.longest_miss_run <= first.deadline_misses);
}

#[test]
fn realtime_run_whose_first_sample_is_never_answered_ends_with_a_fault() {
    let mut s = realtime_100hz(20, runtime::scenario::RunStart::FirstAnswer);
    s.run.startup_timeout_s = 0.5;
    let report = run_with(&s, "local-first-never", |seq| {
        if seq == 0 {
            Vec::new()
        } else {
            vec![constant(0.0)]
        }
    });
    assert_eq!(report.cycles, 1);
    let fault = report.fault.unwrap_or_default();
    assert!(
        fault.contains("run.start = \"first-answer\"")
            && fault.contains("sample 0")
            && fault.contains("run.startup_timeout_s = 0.5 s"),
        "{fault}"
    );
}
