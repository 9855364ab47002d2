//! The plant side (`hil-zenoh plant`): joins the plant's instance on the plant's host as the
//! remote controllers' ports and carries their Samples and Commands over Zenoh.
//!
//! For each remote controller id it holds one sample-board reader and the writer of that
//! id's command board, as that controller would if it ran here (the SDK's `Controller`):
//! the plant's port limits count them, its start handshake takes the board writers (the
//! launcher names this process's pid), and each board has one writer. So a Command that
//! arrives for id 1 is posted on id 1's board only; a Command whose key and id disagree, or
//! for an id this bridge does not stand for, is dropped and counted. The board keeps the
//! latest value: a Sample the bridge was too late to take is counted (`n_skipped`), as the
//! plant counts a Command that was replaced before it read it.
//!
//! The command boards are taken only once every remote controller is connected on the far
//! side (its liveliness token): until then the plant waits at its handshake, so no Sample
//! goes out to nobody. A remote controller whose token disappears before the end of the run
//! (its process or the controller side died, or Zenoh's lease expired on a broken link) ends
//! the bridge with an error; the plant then finds its board writers gone, as when a local
//! controller dies. A link that stalls without closing is a controller that does not answer:
//! the plant's deadline (realtime) or lockstep timeout applies.

use std::collections::BTreeSet;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc};
use std::time::Duration;

use runtime::clock::monotonic_ns;
use runtime::scenario::Scenario;
use runtime::wait::WaitStrategy;
use runtime::wire::{self, Command};
use serde::{Deserialize, Serialize};
use zenoh::sample::SampleKind;
use zenoh::Wait;

use crate::keys::{trailing_id, Keys};
use crate::shm::{PlantCommands, PlantSamples};
use crate::{zenoh_error, BridgeError};

/// What the plant side answers on the `scenario` key: what the controller side runs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ScenarioOffer {
    /// The plant's instance.
    pub instance: String,
    /// The remote controller ids.
    pub controllers: Vec<u32>,
    /// The resolved scenario (TOML).
    pub scenario_toml: String,
}

/// How the plant side runs.
#[derive(Debug, Clone)]
pub struct PlantSideOptions {
    /// The plant's instance.
    pub instance: String,
    /// The run's resolved scenario (its `[remote]` names the remote controllers).
    pub scenario: Scenario,
    /// How the bridge waits for Samples.
    pub wait: WaitStrategy,
}

/// What the plant side carried.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PlantSideSummary {
    /// Samples put on Zenoh (with the end-of-run sample).
    pub n_samples: u64,
    /// Commands posted to the plant.
    pub n_commands: u64,
    /// Samples the plant posted that were replaced before the bridge took them.
    pub n_skipped: u64,
    /// Commands dropped (key and id disagree, an id this bridge does not stand for, a wrong
    /// size).
    pub n_dropped: u64,
}

/// Runs the plant side until the end of the run, `stop`, or an error.
pub fn run(
    options: &PlantSideOptions,
    session: &zenoh::Session,
    stop: &AtomicBool,
) -> Result<PlantSideSummary, BridgeError> {
    let scenario = &options.scenario;
    let remote = scenario.remote.as_ref().ok_or_else(|| {
        BridgeError::Scenario(
            "the scenario has no [remote] section: no controller runs on another host".into(),
        )
    })?;
    let ids = remote.controllers.clone();
    let keys = Keys::new(&options.instance);
    let startup = Duration::from_secs_f64(scenario.run.startup_timeout_s);

    let offer = serde_json::to_vec(&ScenarioOffer {
        instance: options.instance.clone(),
        controllers: ids.clone(),
        scenario_toml: scenario.to_toml(),
    })
    .expect("the offer serializes");
    let scenario_key = keys.scenario();
    let reply_key = scenario_key.clone();
    let _queryable = session
        .declare_queryable(&scenario_key)
        .callback(move |query| {
            if let Err(e) = query.reply(&reply_key, offer.clone()).wait() {
                eprintln!("hil-zenoh plant: cannot answer a scenario query: {e}");
            }
        })
        .wait()
        .map_err(zenoh_error("declare the scenario queryable"))?;
    let alive = session
        .liveliness()
        .declare_subscriber(keys.controllers_alive())
        .history(true)
        .wait()
        .map_err(zenoh_error("subscribe to the controllers' liveliness"))?;
    let _token = session
        .liveliness()
        .declare_token(keys.plant_alive())
        .wait()
        .map_err(zenoh_error("declare the plant side's liveliness token"))?;
    let commands = session
        .declare_subscriber(keys.commands())
        .wait()
        .map_err(zenoh_error("subscribe to the commands"))?;
    let sample_tx = session
        .declare_publisher(keys.sample())
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .express(true)
        .wait()
        .map_err(zenoh_error("declare the sample publisher"))?;

    // Samples out, in a thread of their own: it blocks on shared memory while this thread
    // blocks on Zenoh. iceoryx2 ports stay in the thread that made them.
    let end_of_run = Arc::new(AtomicBool::new(false));
    let quit = Arc::new(AtomicBool::new(false));
    let (ready_tx, ready_rx) = mpsc::channel::<()>();
    let uplink = {
        let (instance, n_ids, wait) = (options.instance.clone(), ids.len(), options.wait);
        let (end_of_run, quit) = (Arc::clone(&end_of_run), Arc::clone(&quit));
        std::thread::Builder::new()
            .name("samples".into())
            .spawn(move || -> Result<(u64, u64), BridgeError> {
                let mut samples = PlantSamples::open(&instance, n_ids, startup)?;
                let _ = ready_tx.send(());
                forward_samples(&mut samples, &sample_tx, wait, startup, &quit).inspect(|_| {
                    end_of_run.store(true, Ordering::Relaxed);
                })
            })
            .map_err(|e| BridgeError::Child(format!("cannot start the sample thread: {e}")))?
    };
    let joined = |uplink: std::thread::JoinHandle<Result<(u64, u64), BridgeError>>| {
        uplink
            .join()
            .unwrap_or_else(|_| Err(BridgeError::Child("the sample thread panicked".into())))
    };
    if ready_rx.recv().is_err() {
        return Err(joined(uplink).err().unwrap_or_else(|| {
            BridgeError::Child("the sample thread ended before subscribing".into())
        }));
    }

    let result = (|| -> Result<PlantSideSummary, BridgeError> {
        let mut connected = BTreeSet::new();
        wait_for_remote(&ids, &alive, &mut connected, startup, stop)?;
        if stop.load(Ordering::Relaxed) {
            return Ok(PlantSideSummary::default());
        }
        eprintln!(
            "hil-zenoh plant: remote controller(s) {ids:?} connected; instance {:?}",
            options.instance
        );
        // Now stand in for them: the plant's start handshake takes these board writers.
        let mut publishers = PlantCommands::open(&options.instance, &ids, startup)?;
        let mut summary = PlantSideSummary::default();
        let mut ended_at: Option<u64> = None;
        loop {
            if stop.load(Ordering::Relaxed) {
                return Ok(summary);
            }
            if uplink.is_finished() {
                if !end_of_run.load(Ordering::Relaxed) {
                    return Ok(summary); // the thread's error is returned below
                }
                // The run is over: stay until the controllers have left (so the end-of-run
                // sample is delivered), at most 2 s.
                let at = *ended_at.get_or_insert_with(monotonic_ns);
                if connected.is_empty() || monotonic_ns() - at > 2_000_000_000 {
                    return Ok(summary);
                }
            }
            if let Some(command) = commands
                .recv_timeout(Duration::from_millis(20))
                .map_err(zenoh_error("receive a command"))?
            {
                forward_command(&command, &mut publishers, &mut summary)?;
            }
            while let Some(change) = alive
                .try_recv()
                .map_err(zenoh_error("receive a liveliness change"))?
            {
                let Some(id) = trailing_id(change.key_expr().as_str()) else {
                    continue;
                };
                match change.kind() {
                    SampleKind::Put => {
                        connected.insert(id);
                    }
                    SampleKind::Delete => {
                        connected.remove(&id);
                        if ids.contains(&id) && !end_of_run.load(Ordering::Relaxed) {
                            return Err(BridgeError::Peer(format!(
                                "remote controller {id} disappeared before the end of the run \
                                 (its controller side left, or the Zenoh link was lost)"
                            )));
                        }
                    }
                }
            }
        }
    })();
    quit.store(true, Ordering::Relaxed);
    let samples = joined(uplink);
    let mut summary = result?;
    (summary.n_samples, summary.n_skipped) = samples?;
    Ok(summary)
}

/// Waits until every id in `ids` has a liveliness token, at most `startup`.
fn wait_for_remote(
    ids: &[u32],
    alive: &zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    connected: &mut BTreeSet<u32>,
    startup: Duration,
    stop: &AtomicBool,
) -> Result<(), BridgeError> {
    let give_up = monotonic_ns() + startup.as_nanos() as u64;
    while !ids.iter().all(|id| connected.contains(id)) {
        if stop.load(Ordering::Relaxed) {
            return Ok(());
        }
        if monotonic_ns() > give_up {
            let missing: Vec<u32> = ids
                .iter()
                .filter(|id| !connected.contains(id))
                .copied()
                .collect();
            return Err(BridgeError::Peer(format!(
                "remote controller(s) {missing:?} did not connect within {} s: run \
                 `hil bridge zenoh controller --connect tcp/PLANT_HOST:PORT` on the controller's host",
                startup.as_secs_f64()
            )));
        }
        if let Some(change) = alive
            .recv_timeout(Duration::from_millis(50))
            .map_err(zenoh_error("receive a liveliness change"))?
        {
            if let Some(id) = trailing_id(change.key_expr().as_str()) {
                match change.kind() {
                    SampleKind::Put => connected.insert(id),
                    SampleKind::Delete => connected.remove(&id),
                };
            }
        }
    }
    Ok(())
}

/// Puts every Sample of the plant on Zenoh until the end-of-run sample (returns how many,
/// and how many the bridge was too late to take).
fn forward_samples(
    samples: &mut PlantSamples,
    sample_tx: &zenoh::pubsub::Publisher<'_>,
    wait: WaitStrategy,
    startup: Duration,
    quit: &AtomicBool,
) -> Result<(u64, u64), BridgeError> {
    let mut n_samples = 0u64;
    let mut last_ns = monotonic_ns();
    // The plant may legitimately post nothing for longer than its startup timeout (it waits
    // for every controller's command, then for the recorders): the bridge stands for remote
    // controllers, so it outwaits the plant by the same rule as a local one.
    let limit = runtime::scenario::plant_silence_limit(startup).as_nanos() as u64;
    loop {
        if quit.load(Ordering::Relaxed) {
            return Err(BridgeError::Peer(
                "stopped before the end of the run".into(),
            ));
        }
        let now = monotonic_ns();
        let Some(sample) = samples.next(wait, now + 100_000_000)? else {
            if monotonic_ns() - last_ns > limit {
                return Err(BridgeError::Peer(format!(
                    "no sample from the plant-server for {:.1} s",
                    limit as f64 * 1e-9
                )));
            }
            continue;
        };
        last_ns = monotonic_ns();
        sample_tx
            .put(wire::as_bytes(&sample))
            .wait()
            .map_err(zenoh_error("put a sample"))?;
        n_samples += 1;
        if sample.status & wire::SAMPLE_END_OF_RUN != 0 {
            return Ok((n_samples, samples.n_skipped()));
        }
    }
}

/// Posts a Command from Zenoh on its controller id's board.
fn forward_command(
    command: &zenoh::sample::Sample,
    publishers: &mut PlantCommands,
    summary: &mut PlantSideSummary,
) -> Result<(), BridgeError> {
    let key = command.key_expr().as_str();
    let bytes = command.payload().to_bytes();
    let problem = match (trailing_id(key), wire::from_bytes::<Command>(&bytes)) {
        (Some(id), Ok(cmd)) if cmd.controller_id == id => {
            if publishers.post(id, &cmd)? {
                summary.n_commands += 1;
                return Ok(());
            }
            format!("for controller {id}, which is not remote in this run")
        }
        (Some(id), Ok(cmd)) => format!(
            "on key {key} claims controller {} (not {id})",
            cmd.controller_id
        ),
        (None, _) => format!("on key {key}, which names no controller id"),
        (_, Err(e)) => format!("on key {key}: {e}"),
    };
    summary.n_dropped += 1;
    if summary.n_dropped <= 10 {
        eprintln!("hil-zenoh plant: dropped a command {problem}");
    }
    Ok(())
}
