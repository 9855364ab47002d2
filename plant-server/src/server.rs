//! The plant-server loop: publish the Sample, wait for the Commands answering it, apply
//! them at the moment they arrived, advance the model, publish Telemetry. The physics of a
//! cycle (which command counts, the piecewise integration, the records) is in
//! [`crate::cycle`], shared with `hil replay`; this module does the waiting, the counting and
//! the report.
//!
//! Loop delay as a real drive shows it: within a cycle of length T the plant integrates the
//! interval before a command's arrival with the previous voltages and the rest with the new
//! ones. In realtime mode the arrival is the measured wall-clock offset from the tick; in
//! lockstep mode it is the configured virtual latency, so results are bit-identical across
//! runs with the same seed.

use std::sync::atomic::{AtomicBool, Ordering};

use models::{DriveVoltages, Plant, PlantInfo, MAX_ENCODERS};
use runtime::clock::{monotonic_ns, period_ns, Pacer};
use runtime::ipc::{
    BoardWriter, CommandBoards, HilService, HilServices, IpcError, Origin, PublisherInfo, Receiver,
    Role, SamplePoster, Sender, ServiceLimits,
};
use runtime::report::RunReport;
use runtime::scenario::{ForeignPolicy, MissPolicy, Mode, RunStart, Scenario};
use runtime::stats::CycleStats;
use runtime::wait::receive_next_from;
use runtime::wire::{
    self, Command, PostedProgress, RecorderProgress, RunProgress, Sample, Telemetry,
};

use crate::authority::{Authority, Foreign};
pub use crate::cycle::MAX_CONTROLLERS;
use crate::cycle::{
    cycle_sample, cycle_telemetry, next_sample_status, CycleCommands, CycleLimits, Owners, Verdict,
};
use crate::io::{SensorError, Sensors};

/// Options of the plant-server that are not part of the scenario.
#[derive(Debug, Clone)]
pub struct ServerOptions {
    /// Plant instance (service prefix).
    pub instance: String,
    /// Recorders that must be connected before the first cycle.
    pub expect_recorders: usize,
    /// Monitors (the launcher's progress display, the live view) whose telemetry
    /// subscriber must be connected before the first cycle.
    pub expect_monitors: usize,
    /// Pids of the command publishers the launcher started; empty: whoever is connected at
    /// the start handshake.
    pub expect_pids: Vec<u32>,
}

/// How many of `connected` telemetry subscribers a publish must reach to count as
/// delivered: all but the monitors (the live view). A monitor that falls behind loses
/// display updates, not data, so it must not show up as undelivered messages in the report;
/// a recorder that loses a message finds the gap in the sequence numbers itself and fails.
fn telemetry_expected(connected: usize, options: &ServerOptions) -> usize {
    connected.saturating_sub(options.expect_monitors)
}

/// How many subscribers of the sample or command stream a message must reach to count as
/// delivered, of `connected`: the recorders. The others are monitors (the live view, which
/// subscribes to these streams after the start handshake); as on Telemetry, a monitor that falls behind loses display updates, not data.
fn stream_expected(connected: usize, options: &ServerOptions) -> usize {
    connected.min(options.expect_recorders)
}

/// Why the plant-server could not run.
#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    /// The model could not be built.
    #[error("plant model")]
    Model(#[from] models::ModelError),
    /// Shared memory failed.
    #[error(transparent)]
    Ipc(#[from] IpcError),
    /// Not every process connected in time.
    #[error("startup: {waited} only {have} of {want} {what} connected to instance {instance:?}")]
    Startup {
        /// Instance.
        instance: String,
        /// What was awaited.
        what: &'static str,
        /// How many connected.
        have: usize,
        /// How many were expected.
        want: usize,
        /// `after 20 s`, or `when it was stopped`.
        waited: String,
    },
    /// The scenario has more controllers than the plant serves.
    #[error("scenario has {0} controllers; the plant-server serves at most {MAX_CONTROLLERS}")]
    TooManyControllers(usize),
    /// A scenario controller owns a drive the model does not have.
    #[error("controller {id} owns drive {drive}, but model {model} has {n_drives} drives")]
    NoSuchDrive {
        /// Controller id.
        id: u32,
        /// Drive.
        drive: usize,
        /// Model.
        model: String,
        /// Drives the model has.
        n_drives: usize,
    },
    /// The load trajectory table is invalid.
    #[error("plant.load_trajectory: {0}")]
    LoadTrajectory(String),
}

/// Builds the plant of a scenario (also used by the launcher to validate before spawning).
pub fn build_plant(scenario: &Scenario) -> Result<Box<dyn Plant>, ServerError> {
    let load_trajectory = match &scenario.plant.load_trajectory {
        None => None,
        Some(table) => Some(
            toml::Value::Table(table.clone())
                .try_into::<models::gantry6::LoadTrajectory>()
                .map_err(|e| ServerError::LoadTrajectory(e.to_string().trim_end().to_string()))?,
        ),
    };
    let plant = models::build(
        &scenario.plant.model,
        &models::BuildOptions {
            substeps: scenario.plant.substeps,
            params_file: scenario.plant.params_file.clone(),
            load_position_m: scenario.plant.load_position_m,
            load_trajectory,
        },
    )?;
    let n_drives = plant.info().n_drives;
    if scenario.controllers.len() > MAX_CONTROLLERS {
        return Err(ServerError::TooManyControllers(scenario.controllers.len()));
    }
    for c in &scenario.controllers {
        if let Some(&drive) = c.drives.iter().find(|&&d| d >= n_drives) {
            return Err(ServerError::NoSuchDrive {
                id: c.id,
                drive,
                model: scenario.plant.model.clone(),
                n_drives,
            });
        }
    }
    Ok(plant)
}

/// Tracking-error accumulators per axis.
#[derive(Default)]
struct Tracking {
    max_abs_m: [f64; MAX_ENCODERS],
    sum_sq_m2: [f64; MAX_ENCODERS],
    n: [u64; MAX_ENCODERS],
    max_sync_m: f64,
}

/// The counters of the report.
#[derive(Default)]
struct Counters {
    deadline_misses: u64,
    late_tick_misses: u64,
    late_commands: u64,
    rejected: u64,
    saturated_cycles: u64,
    /// Runs of consecutive misses; its current run drives `run.fault_after_misses`.
    miss_runs: runtime::stats::MissRuns,
    n_logged_rejections: u32,
    foreign_commands: u64,
    foreign_publishers: Vec<String>,
}

impl Counters {
    /// Counts a rejected command; the first ten are logged.
    fn reject(&mut self, rejection: &dyn std::fmt::Display) {
        self.rejected += 1;
        self.log(rejection);
    }

    /// Counts a command from a process the run did not plan for, naming its sender once.
    fn foreign(&mut self, foreign: &Foreign) {
        self.foreign_commands += 1;
        let text = foreign.to_string();
        if !self.foreign_publishers.contains(&text) && self.foreign_publishers.len() < 8 {
            self.foreign_publishers.push(text);
        }
        self.log(foreign);
    }

    fn log(&mut self, what: &dyn std::fmt::Display) {
        if self.n_logged_rejections < 10 {
            eprintln!("plant-server: rejected command: {what}");
            self.n_logged_rejections += 1;
            if self.n_logged_rejections == 10 {
                eprintln!("plant-server: further rejections are counted, not logged");
            }
        }
    }
}

/// In lockstep, how often the waits (for commands, for recorders) check that the processes
/// they wait for are alive.
const PEER_CHECK_NS: u64 = 100_000_000;

/// The open ports and the fixed settings of a run.
struct Loop<'a, S: HilService> {
    scenario: &'a Scenario,
    options: &'a ServerOptions,
    stop: &'a AtomicBool,
    node: runtime::iceoryx2::node::Node<S>,
    services: HilServices<S>,
    sample_tx: SamplePoster<S>,
    telemetry_tx: Sender<S, Telemetry>,
    command_rx: CommandBoards<S>,
    /// Every Command the plant receives, to the recorders.
    command_stream: Sender<S, Command>,
    progress_rx: Receiver<S, RecorderProgress>,
    authority: Authority,
    owners: Owners,
    needed_mask: u32,
    period_ns: u64,
    limits: CycleLimits,
    virtual_latency_ns: u64,
    lockstep_timeout_ns: u64,
    /// Per recorder (its progress publisher): telemetry taken, pid.
    recorders: Vec<(u128, RecorderProgress)>,
    /// In lockstep, no cycle is published more than this many cycles ahead of the slowest
    /// recorder, so its shared-memory buffers never overflow.
    recorder_window: u64,
}

/// How often the plant posts its running figures on the progress board [ns]: a display
/// redraws ten times a second, so 5 ms keeps it current at the cost of one board update
/// per 5 ms (never one per cycle).
const RUN_PROGRESS_PERIOD_NS: u64 = 5_000_000;

/// The run's running figures, posted on the progress board for displays.
struct ProgressBoard<S: HilService> {
    board: BoardWriter<S, PostedProgress>,
    figures: RunProgress,
    realtime: bool,
    next_post_ns: u64,
}

impl<S: HilService> ProgressBoard<S> {
    /// Takes a finished cycle into account; posts when the last post is old enough.
    fn record(&mut self, telemetry: &Telemetry) {
        if telemetry.seq == 0 {
            // Under `run.start = "first-answer"` the clock starts at cycle 0's answer: now.
            self.figures.started_ns = if telemetry.flags & wire::TELEMETRY_CLOCK_START != 0 {
                monotonic_ns()
            } else {
                telemetry.sample_publish_ns
            };
        }
        self.figures.record(telemetry, self.realtime);
        if telemetry.sample_publish_ns >= self.next_post_ns {
            self.post(telemetry.sample_publish_ns);
        }
    }

    fn post(&mut self, now_ns: u64) {
        self.figures.posted_ns = now_ns;
        self.board.post(&self.figures);
        self.next_post_ns = now_ns + RUN_PROGRESS_PERIOD_NS;
    }
}

/// How the collection of a cycle's commands ended.
struct Collected {
    cycle: CycleCommands,
    /// In lockstep: a command publisher died (or all left) before the cycle was answered.
    publishers_gone: Option<String>,
    /// When the commands were due (CLOCK_MONOTONIC) [ns].
    deadline_ns: u64,
    /// Telemetry flags raised while collecting.
    flags: u32,
    /// A foreign command under `run.foreign_publisher = "fail"`.
    foreign_fault: Option<String>,
    /// In lockstep: a stop request came while waiting.
    stopped: bool,
}

impl<S: HilService> Loop<'_, S> {
    /// Receives the commands answering sample `seq` until each needed drive has one or the
    /// deadline passes, filling the reference and timestamps of `telemetry`. `arming`: the
    /// realtime run's cycle 0 under `run.start = "first-answer"`, waited for as in lockstep,
    /// its commands taking effect at once (the clock starts after it).
    #[allow(clippy::too_many_arguments)]
    fn collect(
        &mut self,
        seq: u64,
        due_ns: u64,
        publish_ns: u64,
        arming: bool,
        n_drives: usize,
        telemetry: &mut Telemetry,
        counters: &mut Counters,
    ) -> Result<Collected, ServerError> {
        let run = &self.scenario.run;
        let wait_mode = if arming { Mode::Lockstep } else { run.mode };
        let deadline_ns = match wait_mode {
            Mode::Realtime => due_ns + (run.deadline_fraction * self.period_ns as f64) as u64,
            Mode::Lockstep => publish_ns + self.lockstep_timeout_ns,
        };
        let mut collected = Collected {
            cycle: CycleCommands::new(seq, self.needed_mask),
            publishers_gone: None,
            deadline_ns,
            flags: 0,
            foreign_fault: None,
            stopped: false,
        };
        while !collected.cycle.is_complete() {
            // Lockstep waits long: look every 100 ms whether those it waits for are alive.
            let wait_until = match wait_mode {
                Mode::Realtime => deadline_ns,
                Mode::Lockstep => deadline_ns.min(monotonic_ns().saturating_add(PEER_CHECK_NS)),
            };
            let received =
                receive_next_from(&mut self.command_rx, run.plant_wait, None, wait_until)?;
            let Some((cmd, origin)) = received else {
                if wait_until < deadline_ns {
                    if self.stop.load(Ordering::Relaxed) {
                        collected.stopped = true;
                        break;
                    }
                    collected.publishers_gone = self.publishers_gone();
                    if collected.publishers_gone.is_some() {
                        break;
                    }
                    continue;
                }
                break;
            };
            let arrival_ns = monotonic_ns();
            let subscribers = self.services.command_stream_subscriber_count();
            if subscribers > 0 {
                self.command_stream
                    .send(&cmd, stream_expected(subscribers, self.options))?;
            }
            if let Err(foreign) = self.authority.check(cmd.controller_id, &origin) {
                self.on_foreign(&foreign, &mut collected, counters);
                continue;
            }
            let offset_ns = match run.mode {
                Mode::Realtime if arming => 0,
                Mode::Realtime => arrival_ns.saturating_sub(due_ns),
                Mode::Lockstep => self.virtual_latency_ns,
            };
            let owned = self.owners.mask_of(cmd.controller_id);
            let cycle = &mut collected.cycle;
            match cycle.offer(&cmd, owned, n_drives, offset_ns, arrival_ns, telemetry) {
                Verdict::Answered => {}
                Verdict::Late => counters.late_commands += 1,
                Verdict::Rejected(rejection) => {
                    counters.reject(&rejection);
                    collected.flags |= wire::TELEMETRY_REJECTED;
                }
            }
        }
        Ok(collected)
    }

    fn on_foreign(&self, foreign: &Foreign, collected: &mut Collected, counters: &mut Counters) {
        counters.foreign(foreign);
        collected.flags |= wire::TELEMETRY_REJECTED | wire::TELEMETRY_FOREIGN;
        if self.scenario.run.foreign_publisher == ForeignPolicy::Fail
            && collected.foreign_fault.is_none()
        {
            collected.foreign_fault = Some(format!(
                "foreign command rejected: {foreign} (run.foreign_publisher = \"fail\")"
            ));
        }
    }

    /// In lockstep, why the command publishers of the handshake can no longer answer: some
    /// died (iceoryx2's dead-node detection; their resources are removed), or all left.
    fn publishers_gone(&self) -> Option<String> {
        let dead = runtime::ipc::reap_dead_nodes(&self.node);
        let pids: Vec<u32> = self.authority.pids().collect();
        let dead_publishers: Vec<String> = dead
            .iter()
            .filter(|d| pids.contains(&d.pid))
            .map(|d| format!("{} (pid {})", d.name, d.pid))
            .collect();
        if !dead_publishers.is_empty() {
            return Some(format!("{} died", dead_publishers.join(", ")));
        }
        if self.services.command_writer_count() == 0 {
            return Some(
                "every command publisher (controller or CAN drive-sim) has gone".to_string(),
            );
        }
        None
    }

    /// Counts a missed cycle and applies the miss policy; returns the fault it causes.
    fn on_miss(
        &self,
        seq: u64,
        due_ns: u64,
        lateness_ns: i64,
        collected: &mut Collected,
        counters: &mut Counters,
    ) -> Option<String> {
        let run = &self.scenario.run;
        let missing = collected.cycle.missing();
        let mut fault = if let Some(gone) = &collected.publishers_gone {
            Some(format!(
                "lockstep: no command for drives {missing:#b} of sample {seq}: {gone}"
            ))
        } else if run.mode == Mode::Lockstep {
            Some(format!(
                "lockstep: no command for drives {missing:#b} of sample {seq} within {} s",
                run.startup_timeout_s
            ))
        } else {
            None
        };
        counters.deadline_misses += 1;
        if run.mode == Mode::Realtime
            && runtime::clock::woke_past_deadline(
                lateness_ns,
                collected.deadline_ns.saturating_sub(due_ns),
            )
        {
            counters.late_tick_misses += 1;
        }
        counters.miss_runs.record(true);
        collected.flags |= wire::TELEMETRY_DEADLINE_MISS;
        if run.miss_policy == MissPolicy::ZeroVoltage {
            collected
                .cycle
                .zero_voltage_from(missing, collected.deadline_ns.saturating_sub(due_ns));
        }
        let in_a_row = counters.miss_runs.current();
        if run.fault_after_misses > 0 && in_a_row >= run.fault_after_misses {
            fault = Some(format!(
                "fault stop after {} consecutive deadline misses (run.fault_after_misses = {})",
                in_a_row, run.fault_after_misses
            ));
        }
        fault
    }

    /// Lockstep back-pressure: waits until every recorder has taken the recording up to
    /// `seq - recorder_window`, so no buffer of a recorder overflows however long the run
    /// is. A recorder that died, or made no progress for `run.startup_timeout_s`, ends the
    /// run with a fault (the plant never waits forever, never drops silently).
    fn wait_for_recorders(&mut self, seq: u64) -> Result<Option<String>, ServerError> {
        let needed = seq.saturating_sub(self.recorder_window);
        let mut waited_since: Option<u64> = None;
        loop {
            while let Some((progress, origin)) = self.progress_rx.try_receive_from()? {
                self.note_progress(progress, &origin);
            }
            let slowest = self.recorders.iter().map(|(_, p)| p.telemetry_taken).min();
            if self.recorders.len() >= self.options.expect_recorders
                && slowest.is_none_or(|taken| taken >= needed)
            {
                return Ok(None);
            }
            if self.stop.load(Ordering::Relaxed) {
                return Ok(Some(format!("stopped by signal after {seq} cycles")));
            }
            let now = monotonic_ns();
            let since = *waited_since.get_or_insert(now);
            let dead = runtime::ipc::reap_dead_nodes(&self.node);
            if let Some(d) = dead.iter().find(|d| d.name.starts_with("recorder")) {
                return Ok(Some(format!(
                    "lockstep: recorder {} (pid {}) died before cycle {seq}",
                    d.name, d.pid
                )));
            }
            if now - since > self.lockstep_timeout_ns {
                return Ok(Some(format!(
                    "lockstep: a recorder made no progress for {} s (it has {} of {seq} cycles); \
                     the run cannot go on without losing data",
                    self.scenario.run.startup_timeout_s,
                    slowest.unwrap_or(0)
                )));
            }
            std::thread::sleep(std::time::Duration::from_micros(50));
        }
    }

    fn note_progress(&mut self, progress: RecorderProgress, origin: &Origin) {
        match self
            .recorders
            .iter_mut()
            .find(|(id, _)| *id == origin.publisher_id)
        {
            Some((_, latest)) => *latest = progress,
            None => self.recorders.push((origin.publisher_id, progress)),
        }
    }

    /// Posts `sample` for the controllers and streams it to the recorders and monitors.
    fn post_sample(&mut self, sample: &Sample) -> Result<(), ServerError> {
        let subscribers = self.services.sample_stream_subscriber_count();
        self.sample_tx.post_reaching(
            sample,
            subscribers,
            stream_expected(subscribers, self.options),
        )?;
        Ok(())
    }

    /// Streams the cycle's telemetry to its subscribers (none: nothing to send) and takes
    /// it into the running figures of the progress board.
    fn publish_telemetry(
        &mut self,
        telemetry: &Telemetry,
        progress: &mut ProgressBoard<S>,
    ) -> Result<(), ServerError> {
        progress.record(telemetry);
        let subscribers = self.services.telemetry_subscriber_count();
        if subscribers == 0 {
            return Ok(());
        }
        self.telemetry_tx
            .send(telemetry, telemetry_expected(subscribers, self.options))?;
        Ok(())
    }
}

/// Runs the plant-server until the scenario's duration, a fault, or `stop`.
pub fn run<S: HilService>(
    scenario: &Scenario,
    options: &ServerOptions,
    stop: &AtomicBool,
) -> Result<RunReport, ServerError> {
    let mut plant = build_plant(scenario)?;
    let info = plant.info().clone();
    let run = &scenario.run;
    let period = period_ns(run.rate_hz);
    let n_controllers = scenario.controllers.len();

    let node = runtime::ipc::create_node::<S>(&options.instance, "plant-server")?;
    let limits = ServiceLimits::for_run(
        scenario.controllers.iter().map(|c| c.id).collect(),
        options.expect_recorders,
        options.expect_monitors,
    );
    let services = HilServices::<S>::join(&node, &options.instance, Role::Owner(limits))?;
    let mut lp = Loop {
        sample_tx: services.sample_poster()?,
        telemetry_tx: services.telemetry_publisher()?,
        command_rx: services.command_reader(&node)?,
        command_stream: services.command_stream()?,
        progress_rx: services.progress_subscriber()?,
        node,
        services,
        scenario,
        options,
        stop,
        authority: Authority::default(),
        owners: Owners::of(scenario),
        needed_mask: scenario.owned_drives_mask(),
        period_ns: period,
        limits: CycleLimits {
            period_ns: period,
            n_drives: info.n_drives,
            bus_voltage_v: scenario.plant.bus_voltage_v,
        },
        virtual_latency_ns: (run.virtual_latency_us * 1000.0).round() as u64,
        lockstep_timeout_ns: (run.startup_timeout_s * 1e9) as u64,
        recorders: Vec::new(),
        recorder_window: (runtime::ipc::MAX_SUBSCRIBER_BUFFER / (2 * (n_controllers + 1))) as u64,
    };
    let connected = wait_for_peers(&lp.services, scenario, options, stop)?;

    let mut counters = Counters::default();
    let mut fault: Option<String> = None;
    // The start handshake: the command publishers connected now are the ones that command.
    let (authority, unplanned) = Authority::handshake(connected, &options.expect_pids);
    lp.authority = authority;
    for foreign in &unplanned {
        counters.foreign(foreign);
        if run.foreign_publisher == ForeignPolicy::Fail && fault.is_none() {
            fault = Some(format!(
                "start handshake: {foreign} (run.foreign_publisher = \"fail\")"
            ));
        }
    }

    let mut sensors = Sensors::new(&scenario.plant, run.seed);
    let mut stats = CycleStats::default();
    let mut tracking = Tracking::default();
    let mut applied = DriveVoltages::default();
    let mut sample_status = 0u32;
    let lockstep_recorders = run.mode == Mode::Lockstep && options.expect_recorders > 0;

    let mut progress = ProgressBoard {
        board: lp.services.run_progress_poster()?,
        figures: RunProgress {
            n_cycles: scenario.n_cycles(),
            ..RunProgress::default()
        },
        realtime: run.mode == Mode::Realtime,
        next_post_ns: 0,
    };

    // Realtime under `run.start = "first-answer"`: cycle 0 is answered before the clock
    // starts (a booting CAN bus, a controller still initializing).
    let arm_first = run.mode == Mode::Realtime && run.start == RunStart::FirstAnswer;
    let mut wall_start = monotonic_ns();
    let spin_tail_ns = run.spin_tail_us * 1000;
    let mut pacer = Pacer::new(wall_start + 2_000_000, period, spin_tail_ns);
    let mut cycles_done = 0u64;

    for seq in 0..scenario.n_cycles() {
        let arming = arm_first && seq == 0;
        if fault.is_some() {
            break;
        }
        if lockstep_recorders {
            fault = lp.wait_for_recorders(seq)?;
            if fault.is_some() {
                break;
            }
        }
        let (due_ns, lateness_ns) = match run.mode {
            Mode::Realtime if !arming => {
                let (tick, lateness) = pacer.wait_next();
                (pacer.due_ns(tick), lateness)
            }
            Mode::Realtime | Mode::Lockstep => (monotonic_ns(), 0),
        };
        if run.mode == Mode::Realtime && !arming {
            stats.tick_lateness.record(lateness_ns);
        }

        let measurement = match sensors.measure(plant.as_ref()) {
            Ok(m) => m,
            Err(e @ SensorError::PositionOutOfRange { .. }) => {
                fault = Some(e.to_string());
                break;
            }
        };
        let mut telemetry = cycle_telemetry(seq, period, lateness_ns, plant.as_ref());
        let publish_ns = monotonic_ns();
        let sample = cycle_sample(seq, period, &measurement, sample_status, &info, publish_ns);
        lp.post_sample(&sample)?;
        telemetry.sample_publish_ns = publish_ns;

        let mut collected = lp.collect(
            seq,
            due_ns,
            publish_ns,
            arming,
            info.n_drives,
            &mut telemetry,
            &mut counters,
        )?;
        if collected.stopped {
            fault = Some(format!("stopped by signal in cycle {seq}"));
        } else if collected.cycle.is_complete() {
            counters.miss_runs.record(false);
            if !arming {
                stats.record_exchange(
                    publish_ns,
                    telemetry.controller_rx_ns,
                    telemetry.controller_tx_ns,
                    telemetry.command_arrival_ns,
                );
            }
        } else if arming {
            fault = Some(first_answer_missing(
                collected.cycle.missing(),
                collected.publishers_gone.as_deref(),
                run.startup_timeout_s,
            ));
        } else {
            fault = lp.on_miss(seq, due_ns, lateness_ns, &mut collected, &mut counters);
        }
        if fault.is_none() {
            fault = collected.foreign_fault.take();
        }
        if fault.is_some() {
            // Fault reaction: zero voltage (recorded as applied), then the run ends.
            telemetry.flags = collected.flags | wire::TELEMETRY_FAULT;
            lp.publish_telemetry(&telemetry, &mut progress)?;
            cycles_done = seq + 1;
            break;
        }

        let done = collected
            .cycle
            .integrate(plant.as_mut(), &mut applied, &lp.limits);
        if done.clipped {
            counters.saturated_cycles += 1;
            collected.flags |= wire::TELEMETRY_SATURATED;
        }
        telemetry.applied_ud_v = done.voltages.ud_v;
        telemetry.applied_uq_v = done.voltages.uq_v;
        telemetry.flags = collected.flags;
        if arming {
            telemetry.flags |= wire::TELEMETRY_CLOCK_START;
        }
        lp.publish_telemetry(&telemetry, &mut progress)?;
        track(&mut tracking, &telemetry, info.n_encoders, info.sync_pair);

        sample_status = next_sample_status(collected.flags);
        cycles_done = seq + 1;
        if arming {
            // The clock starts now: cycle 1 is due one period after the answer.
            wall_start = monotonic_ns();
            pacer = Pacer::new(wall_start + period, period, spin_tail_ns);
        }
        if stop.load(Ordering::Relaxed) {
            fault = Some(format!("stopped by signal after {cycles_done} cycles"));
            break;
        }
    }
    let wall_s = (monotonic_ns() - wall_start) as f64 * 1e-9;
    progress.post(monotonic_ns());

    // Tell the controllers the run is over.
    let mut last = Sample {
        seq: cycles_done,
        sim_time_ns: cycles_done * period,
        publish_ns: monotonic_ns(),
        status: wire::SAMPLE_END_OF_RUN
            | if fault.is_some() {
                wire::SAMPLE_FAULT
            } else {
                0
            },
        n_encoders: info.n_encoders as u16,
        n_drives: info.n_drives as u16,
        ..Sample::default()
    };
    if let Ok(m) = sensors.measure(plant.as_ref()) {
        last.encoder_counts = m.encoder_counts;
    }
    lp.post_sample(&last)?;

    let mut final_position = [0.0; MAX_ENCODERS];
    plant.encoder_positions_m(&mut final_position[..info.n_encoders]);
    let finished = Finished {
        cycles_done,
        wall_s,
        fault,
        final_position,
        undelivered: lp.sample_tx.n_undelivered()
            + lp.telemetry_tx.n_undelivered
            + lp.command_stream.n_undelivered,
        overwritten: lp.command_rx.n_overwritten(),
    };
    Ok(report(
        scenario, options, &info, finished, counters, &tracking, &stats,
    ))
}

/// How the cycle loop ended.
struct Finished {
    cycles_done: u64,
    wall_s: f64,
    fault: Option<String>,
    final_position: [f64; MAX_ENCODERS],
    undelivered: u64,
    overwritten: u64,
}

fn report(
    scenario: &Scenario,
    options: &ServerOptions,
    info: &PlantInfo,
    finished: Finished,
    counters: Counters,
    tracking: &Tracking,
    stats: &CycleStats,
) -> RunReport {
    let run = &scenario.run;
    let period = period_ns(run.rate_hz);
    let Finished {
        cycles_done,
        wall_s,
        fault,
        final_position,
        undelivered,
        overwritten,
    } = finished;
    let n_enc = info.n_encoders;
    let latency = stats.summary();
    RunReport {
        instance: options.instance.clone(),
        model: info.model.to_string(),
        laws: scenario.controllers.iter().map(|c| c.law.clone()).collect(),
        mode: run.mode.to_string(),
        rate_hz: run.rate_hz,
        cycles: cycles_done,
        simulated_s: cycles_done as f64 * period as f64 * 1e-9,
        wall_s,
        cycles_per_s: if wall_s > 0.0 {
            cycles_done as f64 / wall_s
        } else {
            0.0
        },
        axes: info.encoder_names[..n_enc]
            .iter()
            .map(|s| s.to_string())
            .collect(),
        max_tracking_error_m: (0..n_enc)
            .map(|a| (tracking.n[a] > 0).then_some(tracking.max_abs_m[a]))
            .collect(),
        rms_tracking_error_m: (0..n_enc)
            .map(|a| {
                (tracking.n[a] > 0).then(|| (tracking.sum_sq_m2[a] / tracking.n[a] as f64).sqrt())
            })
            .collect(),
        max_sync_error_mm: info.sync_pair.map(|_| tracking.max_sync_m * 1e3),
        final_position_m: final_position[..n_enc].to_vec(),
        deadline_misses: counters.deadline_misses,
        late_tick_misses: counters.late_tick_misses,
        miss_runs: counters.miss_runs.runs(),
        longest_miss_run: counters.miss_runs.longest(),
        late_commands: counters.late_commands,
        overwritten_commands: overwritten,
        rejected_commands: counters.rejected,
        saturated_cycles: counters.saturated_cycles,
        undelivered_messages: undelivered,
        foreign_commands: counters.foreign_commands,
        foreign_publishers: counters.foreign_publishers,
        fault,
        round_trip_ns: latency.round_trip_ns,
        sample_latency_ns: latency.sample_latency_ns,
        compute_ns: latency.compute_ns,
        command_latency_ns: latency.command_latency_ns,
        tick_lateness_ns: latency.tick_lateness_ns,
    }
}

fn track(
    tracking: &mut Tracking,
    telemetry: &Telemetry,
    n_encoders: usize,
    sync_pair: Option<(usize, usize)>,
) {
    for axis in 0..n_encoders {
        let r = telemetry.reference_m[axis];
        if r.is_finite() {
            let e = telemetry.position_m[axis] - r;
            tracking.max_abs_m[axis] = tracking.max_abs_m[axis].max(e.abs());
            tracking.sum_sq_m2[axis] += e * e;
            tracking.n[axis] += 1;
        }
    }
    if let Some((a, b)) = sync_pair {
        let sync = (telemetry.position_m[a] - telemetry.position_m[b]).abs();
        tracking.max_sync_m = tracking.max_sync_m.max(sync);
    }
}

/// The fault of a realtime run whose cycle 0 was not answered under
/// `run.start = "first-answer"`.
fn first_answer_missing(missing: u32, gone: Option<&str>, timeout_s: f64) -> String {
    let why = match gone {
        Some(gone) => gone.to_string(),
        None => format!("none within run.startup_timeout_s = {timeout_s} s"),
    };
    format!(
        "realtime start (run.start = \"first-answer\"): no command for drives {missing:#b} of \
         sample 0, so the clock never started: {why}"
    )
}

/// Waits until every controller (and recorder) is connected, so cycle 0 is not missed;
/// returns the command-board writers then connected (the start handshake's).
///
/// The writers are counted from their listing, not from iceoryx2's writer count: a port
/// counts as soon as it takes its slot, before its details are written, so the count can
/// see a writer that the listing does not show yet (and the handshake would then take its
/// commands for a foreign publisher's).
fn wait_for_peers<S: HilService>(
    services: &HilServices<S>,
    scenario: &Scenario,
    options: &ServerOptions,
    stop: &AtomicBool,
) -> Result<Vec<PublisherInfo>, ServerError> {
    let n_controllers = scenario.controllers.len();
    let timeout_s = scenario.run.startup_timeout_s;
    let give_up = monotonic_ns() + (timeout_s * 1e9) as u64;
    loop {
        let writers = services.command_writers();
        let checks = [
            (
                "command board writers (controllers)",
                writers.len(),
                n_controllers,
            ),
            (
                "sample board readers (controllers)",
                services.sample_reader_count(),
                n_controllers,
            ),
            (
                "sample stream subscribers (recorders)",
                services.sample_stream_subscriber_count(),
                options.expect_recorders,
            ),
            (
                "telemetry subscribers (recorders and monitors)",
                services.telemetry_subscriber_count(),
                options.expect_recorders + options.expect_monitors,
            ),
            (
                "recorders",
                services.recorder_count(),
                options.expect_recorders,
            ),
        ];
        let missing = checks.iter().find(|(_, have, want)| have < want);
        match missing {
            None => return Ok(writers),
            Some(&(what, have, want)) => {
                let stopped = stop.load(Ordering::Relaxed);
                if monotonic_ns() > give_up || stopped {
                    return Err(ServerError::Startup {
                        instance: options.instance.clone(),
                        what,
                        have,
                        want,
                        waited: if stopped {
                            "when it was stopped".to_string()
                        } else {
                            format!("after {timeout_s} s")
                        },
                    });
                }
            }
        }
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
}
