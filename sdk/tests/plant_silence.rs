//! When a controller gives up on a silent plant: not while the plant may legitimately be
//! waiting (for the commands, then for its recorders: twice the startup timeout), and then
//! with an error naming the instance and the limit. In-process, over iceoryx2's local
//! service variant, with the test as the plant.

use std::sync::mpsc;
use std::time::{Duration, Instant};

use hil_sdk::{Config, Controller, Next, SdkError};
use runtime::iceoryx2::prelude::local;
use runtime::ipc::HilServices;
use runtime::wire::Sample;

const STARTUP: Duration = Duration::from_millis(200);

fn sample(seq: u64) -> Sample {
    Sample {
        seq,
        n_encoders: 1,
        n_drives: 2,
        publish_ns: runtime::clock::monotonic_ns(),
        ..Sample::default()
    }
}

/// The plant's side: posts sample 0 when the controller says it connected, and sample 1
/// `pause` after it says it took sample 0; then posts nothing until the test is done. Its own thread, as iceoryx2's
/// local ports stay in the thread that made them.
fn silent_plant(
    instance: &str,
    pause: Duration,
    ready: mpsc::Sender<()>,
    steps: mpsc::Receiver<()>,
    done: mpsc::Receiver<()>,
) {
    let node = runtime::ipc::create_node::<local::Service>(instance, "plant").unwrap();
    let services = HilServices::<local::Service>::create(&node, instance, &[1]).unwrap();
    let mut poster = services.sample_poster().unwrap();
    ready.send(()).unwrap();
    // (Bounded waits: a failing test must not hang on its plant.)
    let next_step = || steps.recv_timeout(Duration::from_secs(10)).is_ok();
    // A board reader takes what is posted after it connected.
    if !next_step() {
        return;
    }
    poster.post(&sample(0), 0).unwrap();
    if !next_step() {
        return;
    }
    std::thread::sleep(pause);
    poster.post(&sample(1), 0).unwrap();
    let _ = done.recv_timeout(Duration::from_secs(10));
}

#[test]
fn a_controller_outwaits_the_plants_two_waits_and_then_names_the_silence() {
    let instance = "sdk-plant-silence";
    let mut config = Config::new(instance, 1, &[0, 1]);
    config.startup_timeout = STARTUP;
    let limit = config.plant_silence_limit();
    assert!(limit > 2 * STARTUP, "{limit:?}");
    // The plant waits a startup timeout for another controller's command, then nearly one
    // for its recorders: silent longer than the startup timeout, and legitimately so.
    let pause = 2 * STARTUP - Duration::from_millis(20);

    let (ready_tx, ready) = mpsc::channel();
    let (step, steps) = mpsc::channel();
    let (done, done_rx) = mpsc::channel();
    std::thread::scope(|scope| {
        scope.spawn(|| silent_plant(instance, pause, ready_tx, steps, done_rx));
        ready.recv().unwrap();
        let mut controller = Controller::<local::Service>::connect_with(config).unwrap();
        step.send(()).unwrap();
        match controller.next_sample().unwrap() {
            Next::Sample(s) => assert_eq!(s.seq, 0),
            other => panic!("{other:?}"),
        }
        step.send(()).unwrap();
        match controller.next_sample().unwrap() {
            Next::Sample(s) => assert_eq!(s.seq, 1),
            other => panic!("{other:?}"),
        }
        assert!(controller.check_plant_alive().is_ok());

        // Now the plant posts nothing at all: given up on after the limit, not before.
        let since = Instant::now();
        let err = controller.next_sample().unwrap_err();
        let waited = since.elapsed();
        done.send(()).unwrap();
        assert!(waited >= limit, "gave up after {waited:?}, limit {limit:?}");
        assert!(waited < limit + Duration::from_secs(5), "{waited:?}");
        match &err {
            SdkError::PlantSilent {
                instance: i,
                timeout_s,
            } => {
                assert_eq!(i, instance);
                assert_eq!(*timeout_s, limit.as_secs_f64());
            }
            other => panic!("{other}"),
        }
        let text = err.to_string();
        assert!(
            text.contains(instance) && text.contains(&format!("{} s", limit.as_secs_f64())),
            "{text}"
        );
        assert!(controller.check_plant_alive().is_err());
    });
}
