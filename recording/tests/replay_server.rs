//! `hil replay` against the plant-server itself: a lockstep run of the real server loop and
//! the real controller (in-process, iceoryx2's local service variant), recorded by a
//! subscriber thread, must replay bit for bit; the same recording with a different stored
//! scenario must not. Replay and server share `plant_server::cycle`, so this is the test
//! that the shared cycle is what both run.

use std::sync::atomic::AtomicBool;
use std::thread;

use plant_server::server::{self, ServerOptions};
use recording::format::{CommandRecord, SampleRecord, TelemetryRecord};
use recording::reader::Recording;
use recording::replay::replay_recording;
use runtime::iceoryx2::prelude::local;
use runtime::ipc::HilServices;
use runtime::scenario::{Mode, Scenario};
use runtime::wire;

/// Runs `scenario` in lockstep with its controllers in threads and records every Sample,
/// Command and Telemetry as the recorder process would.
fn record_in_process(scenario: &Scenario, instance: &str) -> Recording {
    let options = ServerOptions {
        instance: instance.to_string(),
        expect_recorders: 1,
        expect_monitors: 0,
        expect_pids: Vec::new(),
    };
    let stop = AtomicBool::new(false);
    thread::scope(|scope| {
        let recorder = scope.spawn(|| {
            let node = runtime::ipc::create_node::<local::Service>(instance, "rec").unwrap();
            let startup = std::time::Duration::from_secs(5);
            let services = HilServices::<local::Service>::open(&node, instance, startup).unwrap();
            let (samples, commands, telemetry) = services.recorder_subscribers().unwrap();
            let mut progress_tx = services.progress_publisher().unwrap();
            let mut progress = wire::RecorderProgress::default();
            let mut rec = Recording {
                scenario: Some(scenario.to_toml()),
                ..Recording::default()
            };
            let mut end = false;
            loop {
                let mut got = false;
                while let Some(s) = samples.try_receive().unwrap() {
                    got = true;
                    if s.status & wire::SAMPLE_END_OF_RUN != 0 {
                        end = true;
                    } else {
                        rec.samples.push(SampleRecord::new(&s));
                    }
                }
                while let Some(c) = commands.try_receive().unwrap() {
                    got = true;
                    rec.commands.push(CommandRecord::new(&c));
                }
                while let Some(t) = telemetry.try_receive().unwrap() {
                    got = true;
                    progress.telemetry_taken = t.seq + 1;
                    rec.telemetry.push(TelemetryRecord::new(&t));
                }
                progress_tx.send(&progress, 1).unwrap();
                if end && !got {
                    return rec;
                }
                std::thread::yield_now();
            }
        });
        let controllers: Vec<_> = (0..scenario.controllers.len())
            .map(|idx| {
                let stop = &stop;
                scope.spawn(move || {
                    controllers::process::run::<local::Service>(scenario, instance, idx, stop)
                        .unwrap()
                })
            })
            .collect();
        let report = server::run::<local::Service>(scenario, &options, &stop).unwrap();
        assert_eq!(report.fault, None);
        assert_eq!(report.undelivered_messages, 0);
        for c in controllers {
            c.join().unwrap();
        }
        recorder.join().unwrap()
    })
}

#[test]
fn a_lockstep_run_of_the_server_replays_bit_for_bit_and_a_changed_cycle_does_not() {
    let mut scenario = Scenario::default_scenario();
    scenario.run.mode = Mode::Lockstep;
    scenario.run.duration_s = 0.05; // 500 cycles of the step (34)
    scenario.plant.current_noise_a = 0.01;
    let rec = record_in_process(&scenario, "replay-server");
    assert_eq!(rec.samples.len(), 500);
    assert_eq!(rec.commands.len(), 500);
    let path = std::path::Path::new("in-process");
    let outcome = replay_recording(path, &rec).unwrap();
    assert!(outcome.identical, "{:?}", outcome.first_mismatch);
    assert_eq!(outcome.cycles, 500);

    // The same commands applied 1 us later: the shared integration makes the replay differ
    // right after the first cycle whose command changed the voltage (cycle 0: the step).
    let mut later = scenario.clone();
    later.run.virtual_latency_us += 1.0;
    let changed = Recording {
        scenario: Some(later.to_toml()),
        ..rec
    };
    let outcome = replay_recording(path, &changed).unwrap();
    assert!(!outcome.identical);
    assert_eq!(outcome.cycles, 1);
    let mismatch = outcome.first_mismatch.unwrap();
    assert!(mismatch.starts_with("cycle 1: "), "{mismatch}");
}
