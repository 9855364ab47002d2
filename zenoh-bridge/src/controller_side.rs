//! The controller side (`hil-zenoh controller`): on the controller's host, fetches the run's
//! scenario from the plant side, serves an iceoryx2 instance of its own for the remote
//! controllers (as the CAN master role serves one for its controller), starts them on it
//! (our `hil controller`, or the user's SDK program of a `law = "external"` controller, with
//! the same `GANTRY_HIL_*` variables `hil run` gives it), and carries Samples and Commands
//! between that instance and Zenoh.
//!
//! It declares a controller's liveliness token once every remote controller is connected to
//! the local instance; the plant side lets the plant start then. A controller that exits
//! before the end of the run ends this side with an error, which withdraws the tokens: the
//! plant side sees the controller disappear.

use std::path::PathBuf;
use std::process::{Child, Stdio};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;

use runtime::clock::monotonic_ns;
use runtime::private::{InstanceLock, WorkDir};
use runtime::scenario::Scenario;
use runtime::wire::{self, Sample};
use zenoh::sample::SampleKind;
use zenoh::Wait;

use crate::keys::Keys;
use crate::plant_side::ScenarioOffer;
use crate::shm::{self, LocalCommands, LocalSamples};
use crate::{zenoh_error, BridgeError};

/// How the controller side runs.
#[derive(Debug, Clone)]
pub struct ControllerSideOptions {
    /// The plant's instance; without it, the one plant side that answers.
    pub instance: Option<String>,
    /// The local instance the controllers join; `<instance>-zenoh` by default.
    pub local_instance: Option<String>,
    /// How long to look for the plant side [s].
    pub startup_timeout: Duration,
    /// Start no controller: print what to run for each and wait for them.
    pub attach: bool,
}

/// What the controller side carried.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ControllerSideSummary {
    /// Samples published to the local controllers.
    pub n_samples: u64,
    /// Commands put on Zenoh.
    pub n_commands: u64,
    /// Commands a local controller posted that were replaced before the bridge took them.
    pub n_overwritten: u64,
}

/// Asks the plant side for the run's scenario until one answers or `timeout` passes.
pub fn fetch_offer(
    session: &zenoh::Session,
    instance: Option<&str>,
    timeout: Duration,
    stop: &AtomicBool,
) -> Result<ScenarioOffer, BridgeError> {
    let key = instance.map_or_else(Keys::any_scenario, |i| Keys::new(i).scenario());
    let give_up = monotonic_ns() + timeout.as_nanos() as u64;
    loop {
        let replies = session
            .get(&key)
            .timeout(Duration::from_millis(500))
            .wait()
            .map_err(zenoh_error(format!("query {key}")))?;
        let mut offers: Vec<ScenarioOffer> = Vec::new();
        while let Ok(reply) = replies.recv() {
            let Ok(sample) = reply.result() else { continue };
            match serde_json::from_slice::<ScenarioOffer>(&sample.payload().to_bytes()) {
                Ok(offer) if !offers.iter().any(|o| o.instance == offer.instance) => {
                    offers.push(offer)
                }
                Ok(_) => {}
                Err(e) => {
                    eprintln!("hil-zenoh controller: ignored a malformed scenario offer: {e}")
                }
            }
        }
        match offers.len() {
            1 => return Ok(offers.remove(0)),
            0 => {}
            _ => {
                let names: Vec<&str> = offers.iter().map(|o| o.instance.as_str()).collect();
                return Err(BridgeError::Peer(format!(
                    "several plants answer ({}): choose one with --instance",
                    names.join(", ")
                )));
            }
        }
        if stop.load(Ordering::Relaxed) || monotonic_ns() > give_up {
            return Err(BridgeError::Peer(format!(
                "no plant side answered on {key} within {} s (is `hil run` with remote \
                 controllers running on the plant's host, and can this host reach it?)",
                timeout.as_secs_f64()
            )));
        }
        std::thread::sleep(Duration::from_millis(200));
    }
}

/// Runs the controller side until the end of the run, `stop`, or an error.
pub fn run(
    options: &ControllerSideOptions,
    session: &zenoh::Session,
    stop: &AtomicBool,
) -> Result<ControllerSideSummary, BridgeError> {
    let offer = fetch_offer(
        session,
        options.instance.as_deref(),
        options.startup_timeout,
        stop,
    )?;
    let origin = format!(
        "the scenario of the plant side of instance {:?}",
        offer.instance
    );
    let scenario = Scenario::parse(&offer.scenario_toml, &origin)
        .map_err(|e| BridgeError::Scenario(runtime::describe_error(&e)))?;
    let keys = Keys::new(&offer.instance);
    let local = options
        .local_instance
        .clone()
        .unwrap_or_else(|| format!("{}-zenoh", offer.instance));
    runtime::names::validate_instance(&local).map_err(|m| {
        BridgeError::Scenario(format!(
            "local instance: {m} (choose one with --local-instance)"
        ))
    })?;
    let startup = Duration::from_secs_f64(scenario.run.startup_timeout_s);
    let ids = offer.controllers.clone();
    let indices = ids
        .iter()
        .map(|id| {
            scenario
                .controllers
                .iter()
                .position(|c| c.id == *id)
                .ok_or_else(|| BridgeError::Scenario(format!("{origin} has no controller {id}")))
        })
        .collect::<Result<Vec<usize>, BridgeError>>()?;

    let _lock = InstanceLock::acquire(&local, "hil-zenoh controller")
        .map_err(|e| BridgeError::Scenario(runtime::describe_error(&e)))?;
    let workdir =
        WorkDir::create(&local).map_err(|e| BridgeError::Scenario(runtime::describe_error(&e)))?;
    let scenario_path = workdir
        .write_new("scenario.toml", offer.scenario_toml.as_bytes())
        .map_err(|e| BridgeError::Scenario(runtime::describe_error(&e)))?;

    let samples = session
        .declare_subscriber(keys.sample())
        .wait()
        .map_err(zenoh_error("subscribe to the samples"))?;
    let command_txs = ids
        .iter()
        .map(|&id| {
            session
                .declare_publisher(keys.command(id))
                .congestion_control(zenoh::qos::CongestionControl::Block)
                .express(true)
                .wait()
                .map(|p| (id, p))
                .map_err(zenoh_error(format!(
                    "declare the publisher of controller {id}"
                )))
        })
        .collect::<Result<Vec<_>, BridgeError>>()?;
    let plant_alive = session
        .liveliness()
        .declare_subscriber(keys.plant_alive())
        .history(true)
        .wait()
        .map_err(zenoh_error("subscribe to the plant side's liveliness"))?;

    let end_of_run = Arc::new(AtomicBool::new(false));
    let quit = Arc::new(AtomicBool::new(false));
    // Local controllers connected, as the command thread (the owner of the local instance)
    // last counted them.
    let connected = Arc::new(AtomicUsize::new(0));
    // This side stands in for the plant on the local instance: the command thread owns its
    // services, with exactly the command boards of the remote controllers, and reads them;
    // the sample thread writes the sample board. The owner comes first.
    let (owner_tx, owner_rx) = std::sync::mpsc::channel::<()>();
    let uplink = {
        let (local, end_of_run, quit) = (local.clone(), Arc::clone(&end_of_run), Arc::clone(&quit));
        let (ids, connected) = (ids.clone(), Arc::clone(&connected));
        std::thread::Builder::new()
            .name("commands".into())
            .spawn(move || -> Result<(u64, u64), BridgeError> {
                let mut rx = LocalCommands::create(&local, &ids)?;
                let _ = owner_tx.send(());
                let mut n = 0u64;
                let mut n_dropped = 0u64;
                loop {
                    connected.store(rx.n_connected(), Ordering::Relaxed);
                    let until = monotonic_ns() + 50_000_000;
                    let Some(command) = rx.next(until)? else {
                        if quit.load(Ordering::Relaxed) || end_of_run.load(Ordering::Relaxed) {
                            return Ok((n, rx.n_overwritten()));
                        }
                        continue;
                    };
                    match command_txs
                        .iter()
                        .find(|(id, _)| *id == command.controller_id)
                    {
                        Some((_, publisher)) => {
                            publisher
                                .put(wire::as_bytes(&command))
                                .wait()
                                .map_err(zenoh_error("put a command"))?;
                            n += 1;
                        }
                        None => {
                            n_dropped += 1;
                            if n_dropped <= 10 {
                                eprintln!(
                                    "hil-zenoh controller: dropped a command that claims controller {}, \
                                     which is not remote in this run",
                                    command.controller_id
                                );
                            }
                        }
                    }
                }
            })
            .map_err(|e| BridgeError::Child(format!("cannot start the command thread: {e}")))?
    };
    if owner_rx.recv().is_err() {
        // The thread ended before it owned the instance: its error.
        return Err(match uplink.join() {
            Ok(Err(e)) => e,
            _ => BridgeError::Child(
                "the command thread ended before it owned the local instance".into(),
            ),
        });
    }
    let downlink = {
        let (local, end_of_run, quit) = (local.clone(), Arc::clone(&end_of_run), Arc::clone(&quit));
        std::thread::Builder::new()
            .name("samples".into())
            .spawn(move || -> Result<u64, BridgeError> {
                let mut tx = LocalSamples::open(&local, startup)?;
                let mut n = 0u64;
                while !quit.load(Ordering::Relaxed) {
                    let Some(message) = samples
                        .recv_timeout(Duration::from_millis(100))
                        .map_err(zenoh_error("receive a sample"))?
                    else {
                        continue;
                    };
                    let sample = wire::from_bytes::<Sample>(&message.payload().to_bytes())
                        .map_err(|e| BridgeError::Peer(format!("a sample from Zenoh: {e}")))?;
                    tx.post(&sample)?;
                    n += 1;
                    if sample.status & wire::SAMPLE_END_OF_RUN != 0 {
                        end_of_run.store(true, Ordering::Relaxed);
                        break;
                    }
                }
                Ok(n)
            })
            .map_err(|e| BridgeError::Child(format!("cannot start the sample thread: {e}")))?
    };
    let result = supervise(
        Supervision {
            options,
            scenario: &scenario,
            indices: &indices,
            ids: &ids,
            local: &local,
            scenario_path,
            keys: &keys,
            startup,
        },
        session,
        &connected,
        &plant_alive,
        (&end_of_run, stop),
        (&downlink, &uplink),
    );
    quit.store(true, Ordering::Relaxed);
    let panicked = |_| BridgeError::Child("a bridge thread panicked".into());
    let n_samples = downlink.join().map_err(panicked).and_then(|r| r);
    let commands = uplink.join().map_err(panicked).and_then(|r| r);
    shm::leave(&local);
    result?;
    let (n_commands, n_overwritten) = commands?;
    Ok(ControllerSideSummary {
        n_samples: n_samples?,
        n_commands,
        n_overwritten,
    })
}

struct Supervision<'a> {
    options: &'a ControllerSideOptions,
    scenario: &'a Scenario,
    indices: &'a [usize],
    ids: &'a [u32],
    local: &'a str,
    scenario_path: PathBuf,
    keys: &'a Keys,
    startup: Duration,
}

type Threads<'a> = (
    &'a std::thread::JoinHandle<Result<u64, BridgeError>>,
    &'a std::thread::JoinHandle<Result<(u64, u64), BridgeError>>,
);

/// Starts the controllers, declares their tokens once they are connected, and watches them
/// until the end of the run.
fn supervise(
    s: Supervision<'_>,
    session: &zenoh::Session,
    connected: &AtomicUsize,
    plant_alive: &zenoh::pubsub::Subscriber<
        zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>,
    >,
    (end_of_run, stop): (&AtomicBool, &AtomicBool),
    (downlink, uplink): Threads<'_>,
) -> Result<(), BridgeError> {
    let mut children = Children::default();
    let result = (|| {
        for (&idx, &id) in s.indices.iter().zip(s.ids) {
            let (program, args, env, cwd) = controller_command(&s, idx)?;
            if s.options.attach {
                let vars: Vec<String> = env.iter().map(|(k, v)| format!("{k}={v}")).collect();
                eprintln!(
                    "hil-zenoh controller: controller {id} is attached; start it with\n  {} {} {}",
                    vars.join(" "),
                    program.display(),
                    args.join(" ")
                );
                continue;
            }
            children.spawn(id, &program, &args, &env, cwd.as_deref())?;
        }
        // Every controller connected to the local instance: then tell the plant side.
        let give_up = monotonic_ns() + s.startup.as_nanos() as u64;
        while connected.load(Ordering::Relaxed) < s.ids.len() {
            children.check()?;
            if stop.load(Ordering::Relaxed) || uplink.is_finished() || downlink.is_finished() {
                return Ok(()); // a thread's error is returned by the caller
            }
            if monotonic_ns() > give_up {
                return Err(BridgeError::Child(format!(
                    "only {} of {} remote controllers connected to the local instance {:?} within {} s",
                    connected.load(Ordering::Relaxed),
                    s.ids.len(),
                    s.local,
                    s.startup.as_secs_f64()
                )));
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        let _tokens = s
            .ids
            .iter()
            .map(|&id| {
                session
                    .liveliness()
                    .declare_token(s.keys.controller_alive(id))
                    .wait()
                    .map_err(zenoh_error(format!(
                        "declare controller {id}'s liveliness token"
                    )))
            })
            .collect::<Result<Vec<_>, BridgeError>>()?;
        eprintln!(
            "hil-zenoh controller: controller(s) {:?} of instance {:?} connected on {:?}",
            s.ids,
            s.keys.prefix.trim_start_matches("gantry-hil/"),
            s.local
        );
        let mut ended_at: Option<u64> = None;
        loop {
            if stop.load(Ordering::Relaxed) {
                return Ok(());
            }
            if downlink.is_finished() && !end_of_run.load(Ordering::Relaxed) {
                return Ok(()); // its error is returned by the caller
            }
            if uplink.is_finished() && !end_of_run.load(Ordering::Relaxed) {
                return Ok(());
            }
            if end_of_run.load(Ordering::Relaxed) {
                // Controllers leave on the end-of-run sample; give them 3 s.
                let at = *ended_at.get_or_insert_with(monotonic_ns);
                if children.all_exited() || monotonic_ns() - at > 3_000_000_000 {
                    return Ok(());
                }
            } else {
                children.check()?;
                while let Some(change) = plant_alive
                    .try_recv()
                    .map_err(zenoh_error("receive the plant side's liveliness"))?
                {
                    if change.kind() == SampleKind::Delete {
                        return Err(BridgeError::Peer(
                            "the plant side disappeared before the end of the run".into(),
                        ));
                    }
                }
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    })();
    children.stop_all();
    result
}

type CommandLine = (PathBuf, Vec<String>, Vec<(String, String)>, Option<PathBuf>);

/// The program, arguments, environment and working directory of controller `idx`.
fn controller_command(s: &Supervision<'_>, idx: usize) -> Result<CommandLine, BridgeError> {
    let c = &s.scenario.controllers[idx];
    let mut config = hil_sdk::Config::for_scenario(s.scenario, idx, s.local)
        .ok_or_else(|| BridgeError::Scenario(format!("no controller at index {idx}")))?;
    config.scenario = Some(s.scenario_path.clone());
    if c.is_external() {
        let external = launch::ExternalCommand::new(c, &config, None);
        let (program, args) = external.argv.split_first().ok_or_else(|| {
            BridgeError::Scenario(format!("controller {} has an empty command", c.id))
        })?;
        return Ok((
            PathBuf::from(program),
            args.to_vec(),
            external.env,
            external.cwd,
        ));
    }
    let hil = runtime::process::own_sibling_executable("hil", "hil")
        .map_err(|e| BridgeError::Child(e.to_string()))?;
    // `hil controller`'s own typed command line, as the launcher builds it.
    let controller = controllers::cli::Args {
        scenario: Some(s.scenario_path.clone()),
        instance: Some(s.local.to_string()),
        index: idx,
        law: None,
    };
    let args = std::iter::once("controller".to_string())
        .chain(controller.to_args())
        .collect();
    Ok((hil, args, Vec::new(), None))
}

/// The controller processes this side started.
#[derive(Default)]
struct Children {
    running: Vec<(u32, Child)>,
}

impl Children {
    fn spawn(
        &mut self,
        id: u32,
        program: &std::path::Path,
        args: &[String],
        env: &[(String, String)],
        cwd: Option<&std::path::Path>,
    ) -> Result<(), BridgeError> {
        let mut command = std::process::Command::new(program);
        command
            .args(args)
            .envs(env.iter().map(|(k, v)| (k.as_str(), v.as_str())))
            .stdin(Stdio::null())
            .stdout(Stdio::inherit())
            .stderr(Stdio::inherit());
        if let Some(cwd) = cwd {
            command.current_dir(cwd);
        }
        runtime::process::die_with_parent(&mut command);
        let child = command.spawn().map_err(|e| {
            BridgeError::Child(format!(
                "cannot start controller {id} ({}): {e}",
                program.display()
            ))
        })?;
        self.running.push((id, child));
        Ok(())
    }

    /// An error if a controller has exited.
    fn check(&mut self) -> Result<(), BridgeError> {
        for (id, child) in &mut self.running {
            if let Ok(Some(status)) = child.try_wait() {
                return Err(BridgeError::Child(format!(
                    "controller {id} exited before the run ended ({status})"
                )));
            }
        }
        Ok(())
    }

    fn all_exited(&mut self) -> bool {
        self.running
            .iter_mut()
            .all(|(_, child)| matches!(child.try_wait(), Ok(Some(_))))
    }

    /// SIGTERM to those still running, then SIGKILL after 2 s.
    fn stop_all(&mut self) {
        for (_, child) in &mut self.running {
            if matches!(child.try_wait(), Ok(None)) {
                // SAFETY: kill with the pid of a child we have not reaped.
                unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGTERM) };
            }
        }
        let give_up = monotonic_ns() + 2_000_000_000;
        while !self.all_exited() && monotonic_ns() < give_up {
            std::thread::sleep(Duration::from_millis(5));
        }
        for (_, child) in &mut self.running {
            if matches!(child.try_wait(), Ok(None)) {
                let _ = child.kill();
                let _ = child.wait();
            }
        }
    }
}
