//! The `can-bridge` roles against can-utils (Debian's package): a `cangen` flood while the
//! closed loop runs, and a `candump -l` log of a python `canopen` master's session replayed
//! with `canplayer` into a fresh drive-sim.
//!
//! The programs come from the suite's `--tool can-utils=DIR` (tests/tests/vcan.rs).

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use can_bridge::bus::CanTransport;
use can_bridge::frame::CanFrame;
use can_bridge::io::SocketCanBus;
use can_bridge::log::{LogReader, OwnedLogRecord};
use tests::vm::suite::CaseResult;

use crate::closed_loop::{
    count_before, rand_tag, wait_boot_up, Finished, Loop, Proc, Sides, SCENARIO, STEP_M,
};
use crate::python::{can_util, eds, lockstep_scenario, python, PyReport};

/// One `cangen` process of the flood and what each frame it sends costs each receiver.
struct Flood {
    /// What the frames are, for messages.
    what: &'static str,
    /// cangen's generation options (`-I` id, `-L` length, `-D` data, `-e` extended,
    /// `-R` remote).
    args: &'static [&'static str],
    /// Counted per frame by the drive-sim's nodes together (a malformed frame by both).
    drive_sim: u64,
    /// Counted per frame by the master.
    master: u64,
    /// Dropped per frame by each role's transport as unsupported (extended, remote).
    unsupported: u64,
}

/// Frames that the protocol must drop and count, without one that could be taken for a
/// real command: random data goes only where no value is valid (node 2's RPDO2 voltages
/// are out of range unless both random i32 fall within ±300 000 mV: p = 2·10⁻⁸).
const FLOODS: [Flood; 11] = [
    Flood {
        what: "TIME 0x100, random length and data",
        args: &["-I", "100", "-L", "r", "-D", "r"],
        drive_sim: 2,
        master: 1,
        unsupported: 0,
    },
    Flood {
        what: "0x7E5 (LSS), random",
        args: &["-I", "7E5", "-L", "r", "-D", "r"],
        drive_sim: 2,
        master: 1,
        unsupported: 0,
    },
    Flood {
        what: "RPDO2 of node 1 with DLC 3",
        args: &["-I", "301", "-L", "3", "-D", "r"],
        drive_sim: 2,
        master: 1,
        unsupported: 0,
    },
    Flood {
        what: "NMT with DLC 1",
        args: &["-I", "000", "-L", "1", "-D", "r"],
        drive_sim: 2,
        master: 1,
        unsupported: 0,
    },
    Flood {
        what: "SYNC with DLC 2",
        args: &["-I", "080", "-L", "2", "-D", "r"],
        drive_sim: 2,
        master: 1,
        unsupported: 0,
    },
    Flood {
        what: "SDO request to node 1 with DLC 4",
        args: &["-I", "601", "-L", "4", "-D", "r"],
        drive_sim: 2,
        master: 1,
        unsupported: 0,
    },
    Flood {
        what: "TPDO4 of node 5 (not mapped)",
        args: &["-I", "485", "-L", "8", "-D", "r"],
        drive_sim: 2,
        master: 1,
        unsupported: 0,
    },
    Flood {
        what: "heartbeat of node 5 with state 0x99",
        args: &["-I", "705", "-L", "1", "-D", "99"],
        drive_sim: 2,
        master: 1,
        unsupported: 0,
    },
    Flood {
        what: "RPDO2 of node 2 with random voltages",
        args: &["-I", "302", "-L", "8", "-D", "r"],
        drive_sim: 1,
        master: 0,
        unsupported: 0,
    },
    Flood {
        what: "extended frames, random",
        args: &["-e", "-I", "r", "-L", "r", "-D", "r"],
        drive_sim: 0,
        master: 0,
        unsupported: 1,
    },
    Flood {
        what: "remote frames for TPDO1 of node 1",
        args: &["-R", "-I", "181", "-L", "6"],
        drive_sim: 0,
        master: 0,
        unsupported: 1,
    },
];
/// Frames per cangen process, one every [`FLOOD_GAP_MS`].
const FLOOD_FRAMES: u64 = 100;
const FLOOD_GAP_MS: &str = "15";

/// Waits until `n` SYNCs went by on `bus` after node 1's first voltage RPDO2 (the loop is
/// cycling); false if not within `timeout`.
fn cycling(bus: &mut SocketCanBus, n: u64, timeout: Duration) -> bool {
    let give_up = Instant::now() + timeout;
    let mut n_syncs = None::<u64>;
    while Instant::now() < give_up {
        let Ok(Some(frame)) = bus.recv_timeout(Duration::from_millis(50)) else {
            continue;
        };
        match (frame.id(), n_syncs.as_mut()) {
            (0x301, None) if frame.dlc() == 8 => n_syncs = Some(0),
            (0x080, Some(count)) if frame.dlc() == 0 => {
                *count += 1;
                if *count >= n {
                    return true;
                }
            }
            _ => {}
        }
    }
    false
}

/// SYNCs (as the master sends them: DLC 0) seen on `bus` until nothing is queued.
fn syncs_queued(bus: &mut SocketCanBus) -> u64 {
    let mut n = 0;
    loop {
        match bus.recv() {
            Ok(Some(frame)) if frame.id() == 0x080 && frame.dlc() == 0 => n += 1,
            Ok(Some(_)) => {}
            Ok(None) => return n,
            Err(_) => {} // an extended or remote frame of the flood
        }
    }
}

/// A `cangen` flood (eleven processes, 1 100 frames in 1.5 s: TIME and LSS ids, PDO, NMT,
/// SYNC and SDO frames of the wrong length, an unmapped TPDO, a heartbeat with an unknown
/// state, out-of-range voltages, extended and remote frames) while plant, drive-sim,
/// master and controller run the lockstep loop over vcan0: the loop completes all its
/// cycles as without the flood (no miss, no late or rejected command, no fault, every
/// process exits 0), it went on cycling during the flood, and each role counted exactly
/// the frames it had to drop, under their reasons' totals.
pub fn cangen_flood_is_counted_while_the_loop_runs_over_can() -> CaseResult {
    let cangen = can_util("cangen")?;
    let mut bus = SocketCanBus::open("vcan0")?;
    let run = Loop::start_sides(SCENARIO, "canflood", &[], Sides::Both)?;
    if !cycling(&mut bus, 30, Duration::from_secs(90)) {
        return run.finish().check(false, "the loop did not start cycling");
    }
    let flood_started = Instant::now();
    let _ = syncs_queued(&mut bus);
    let mut floods = Vec::new();
    for flood in &FLOODS {
        let mut command = Command::new(&cangen);
        command
            .args(["vcan0", "-g", FLOOD_GAP_MS, "-p", "10", "-n"])
            .arg(FLOOD_FRAMES.to_string())
            .args(flood.args);
        floods.push((flood, Proc::start("cangen", command)?));
    }
    let mut cangen_failures = Vec::new();
    let mut n_syncs_during = 0;
    for (flood, process) in floods {
        n_syncs_during += syncs_queued(&mut bus);
        let (code, _, err) = process.finish(Duration::from_secs(60));
        if code != Some(0) {
            cangen_failures.push(format!(
                "cangen {:?} ({}): exit {code:?} {err}",
                flood.args, flood.what
            ));
        }
    }
    let flood_time = flood_started.elapsed();
    n_syncs_during += syncs_queued(&mut bus);
    // The loop must still be running, so that every flood frame reached both roles.
    let still_cycling = cycling_after(&mut bus, Duration::from_secs(30));
    let run = run.finish();
    run.check(cangen_failures.is_empty(), &cangen_failures.join("\n"))?;
    run.check(
        still_cycling,
        &format!("the loop ended before the flood ({flood_time:?}): make it longer"),
    )?;
    run.check(
        n_syncs_during > 0,
        &format!("no SYNC during the {flood_time:?} of the flood: the loop stalled"),
    )?;
    run.check_lockstep_run(300, 0.9 * STEP_M)?;
    let want = |per: fn(&Flood) -> u64| FLOODS.iter().map(|f| per(f) * FLOOD_FRAMES).sum::<u64>();
    let drive_sim = run.stderr_of("drive-sim");
    let master = run.stderr_of("master");
    let counts = [
        (
            "drive-sim nodes",
            count_before(drive_sim, "frames dropped by the nodes"),
            want(|f| f.drive_sim),
        ),
        (
            "drive-sim transport",
            count_before(drive_sim, "unsupported dropped"),
            want(|f| f.unsupported),
        ),
        (
            "master",
            count_before(master, "frames dropped;"),
            want(|f| f.master),
        ),
        (
            "master transport",
            count_before(master, "unsupported dropped"),
            want(|f| f.unsupported),
        ),
    ];
    for (who, got, want) in counts {
        run.check(
            got == Some(want),
            &format!("{who} counted {got:?} dropped frames, the flood sent {want} it must drop"),
        )?;
    }
    // However many frames came behind a SYNC the lockstep plant held, the SYNC waited for
    // the plant's Sample (none answered with the previous one) and the nodes got them in
    // the bus's order (none ahead of it).
    for (what, want) in [("stale SYNCs", 0), ("ahead of a held SYNC", 0)] {
        let got = count_before(drive_sim, what);
        run.check(
            got == Some(want),
            &format!("drive-sim counted {got:?} {what}, expected {want}"),
        )?;
    }
    println!(
        "cangen flood over vcan0: {} frames from {} cangen processes in {:.2} s while the loop \
         ran ({n_syncs_during} SYNCs meanwhile); dropped and counted: drive-sim nodes {}, master {}, \
         each transport {} (extended, remote); 300 plant cycles, no miss, no fault, in {:.1} s",
        FLOOD_FRAMES * FLOODS.len() as u64,
        FLOODS.len(),
        flood_time.as_secs_f64(),
        want(|f| f.drive_sim),
        want(|f| f.master),
        want(|f| f.unsupported),
        run.loop_time.as_secs_f64(),
    );
    let _ = std::fs::remove_dir_all(&run.dir);
    Ok(())
}

/// Whether a master SYNC goes by within `timeout`.
fn cycling_after(bus: &mut SocketCanBus, timeout: Duration) -> bool {
    let give_up = Instant::now() + timeout;
    while Instant::now() < give_up {
        if let Ok(Some(frame)) = bus.recv_timeout(Duration::from_millis(50)) {
            if frame.id() == 0x080 && frame.dlc() == 0 {
                return true;
            }
        }
    }
    false
}

/// Frames a CANopen master sends (NMT, SYNC, RPDO1..4, SDO requests, its heartbeat as node
/// 127); everything else on the bus came from the drives.
fn from_master(frame: &CanFrame) -> bool {
    let id = frame.id();
    let node = id & 0x7F;
    match id & !0x7F {
        0x000 => id == 0x000,
        0x080 => id == 0x080,
        0x200 | 0x300 | 0x400 | 0x500 | 0x600 => node != 0,
        0x700 => node == 0x7F,
        _ => false,
    }
}

/// A drive frame that does not depend on wall-clock time (heartbeats do).
fn timeless_drive_frame(frame: &CanFrame) -> bool {
    !from_master(frame) && !(0x701..=0x77F).contains(&frame.id())
}

fn read_log(path: &Path) -> Result<Vec<OwnedLogRecord>, String> {
    let file = std::fs::File::open(path).map_err(|e| format!("{}: {e}", path.display()))?;
    LogReader::new(std::io::BufReader::new(file))
        .collect::<Result<_, _>>()
        .map_err(|e| format!("{}: {e}", path.display()))
}

/// candump's log in `dir` (`candump -l` names it after the time it started).
fn candump_file(dir: &Path) -> Result<PathBuf, String> {
    std::fs::read_dir(dir)
        .map_err(|e| format!("{}: {e}", dir.display()))?
        .flatten()
        .map(|entry| entry.path())
        .find(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("candump-") && n.ends_with(".log"))
        })
        .ok_or_else(|| format!("candump -l wrote no candump-*.log into {}", dir.display()))
}

/// The bus log around the `at`-th of the drive's `answers` in `log`: every frame, with
/// its time since the log's first, from 12 frames before to 12 after.
fn around(log: &[OwnedLogRecord], at: usize) -> String {
    let t0 = log.first().map_or(0, |r| r.timestamp_ns);
    let mut n_answers = 0;
    let mut position = log.len();
    for (idx, record) in log.iter().enumerate() {
        if timeless_drive_frame(&record.frame) {
            if n_answers == at {
                position = idx;
                break;
            }
            n_answers += 1;
        }
    }
    log[position.saturating_sub(12)..(position + 12).min(log.len())]
        .iter()
        .map(|r| {
            format!(
                "{:10.6} {}{}",
                (r.timestamp_ns - t0) as f64 * 1e-9,
                r.frame,
                if std::ptr::eq(r, &log[position.min(log.len() - 1)]) {
                    "   <--"
                } else {
                    ""
                }
            )
        })
        .collect::<Vec<_>>()
        .join("\n")
}

const REPLAY_CYCLES: u64 = 60;
/// How much slower than recorded the log is played.
const REPLAY_SLOWDOWN: u64 = 2;

/// What feeds the drive-sim's bus in one session.
enum Feed<'a> {
    /// `master.py --short`: boot, PDO configuration, enable, the SYNC-driven exchange.
    Python,
    /// `canplayer -I` of this log.
    Replay(&'a Path),
}

/// A plant-server and drive-sim fed by `feed`, with `candump -l` recording the bus.
fn session(name: &str, feed: Feed) -> Result<(Finished, Vec<OwnedLogRecord>), String> {
    let dump_dir = std::env::temp_dir().join(format!(
        "gantry-{name}-dump-{}-{:x}",
        std::process::id(),
        rand_tag()
    ));
    std::fs::create_dir_all(&dump_dir).map_err(|e| e.to_string())?;
    let mut candump = Command::new(can_util("candump")?);
    candump.args(["-l", "vcan0"]).current_dir(&dump_dir);
    let candump = Proc::start("candump", candump)?;
    let mut bus = SocketCanBus::open("vcan0").map_err(|e| e.to_string())?;
    let mut run = Loop::start_sides(&lockstep_scenario(REPLAY_CYCLES), name, &[], Sides::Plant)?;
    wait_boot_up(&mut bus, &[1, 2], Duration::from_secs(60)).map_err(|e| e.to_string())?;
    let feeder = match feed {
        Feed::Python => {
            let eds = eds()?;
            let mut master = python("master.py")?;
            master.args([
                "--iface",
                "vcan0",
                "--eds",
                &eds,
                "--nodes",
                "1,2",
                "--rate-hz",
                "1000",
                "--cycles",
                &REPLAY_CYCLES.to_string(),
                "--short",
                // Room in the log between a cycle's SYNC and the next for the replayed
                // plant's step: a SYNC that comes while the one before is still held for
                // the plant replaces it, and the replay loses that cycle.
                "--rpdo-delay-ms",
                "40",
            ]);
            Proc::start("python-master", master)?
        }
        Feed::Replay(log) => {
            let mut player = Command::new(can_util("canplayer")?);
            player.arg("-I").arg(log);
            Proc::start("canplayer", player)?
        }
    };
    run.add(feeder, Duration::from_secs(120));
    let run = run.finish();
    let (code, _, err) = candump.terminate(Duration::from_secs(10));
    let path = candump_file(&dump_dir)?;
    let records = read_log(&path)?;
    let _ = std::fs::remove_dir_all(&dump_dir);
    if code.is_some_and(|c| c != 0) {
        return Err(format!("candump exit {code:?}: {err}"));
    }
    Ok((run, records))
}

/// A real exchange recorded by can-utils and played back: `candump -l` records a python
/// `canopen` master (`master.py --short`) booting, configuring and enabling the drive-sim's
/// nodes and running 60 SYNC cycles with its lockstep plant; the master's frames of that
/// log (NMT, SYNC, RPDOs, SDO requests, heartbeat) are then played with `canplayer -I`, at
/// half speed, into a fresh plant-server and drive-sim. The replayed drive-sim answers exactly as the
/// original did (every SDO response, TPDO and EMCY, in order; heartbeats aside, which
/// follow the wall clock), and its plant ends the run in the same state (same cycles,
/// final positions and tracking errors, bit for bit).
pub fn candump_log_replayed_with_canplayer_into_the_drive_sim() -> CaseResult {
    let (original, recorded) = session("canrec", Feed::Python)?;
    let report = PyReport::parse(original.stdout_of("python-master"))
        .map_err(|e| format!("{e}\n{}", original.transcript()))?;
    original.check(
        report.failed.is_empty() && original.exit_code_of("python-master") == Some(0),
        &format!("the recorded session failed: {:?}", report.failed),
    )?;
    let original_plant = original.report()?;
    let script: Vec<&OwnedLogRecord> = recorded.iter().filter(|r| from_master(&r.frame)).collect();
    // At half speed (the log's times stretched by REPLAY_SLOWDOWN): the replayed
    // drive-sim may run slower than the recorded one (a loaded machine), and a SYNC that
    // comes while the one before still waits for the plant replaces it: a lost cycle.
    let master_log = original.dir.join("master-frames.log");
    let t0 = script.first().map_or(0, |r| r.timestamp_ns);
    let mut text = Vec::new();
    for r in &script {
        let at_ns = t0 + (r.timestamp_ns - t0) * REPLAY_SLOWDOWN;
        can_bridge::log::write_line(&mut text, at_ns, &r.iface, &r.frame)
            .map_err(|e| e.to_string())?;
    }
    std::fs::write(&master_log, text).map_err(|e| format!("{}: {e}", master_log.display()))?;

    let (replay, replayed) = session("canplay", Feed::Replay(&master_log))?;
    let n_stale = count_before(replay.stderr_of("drive-sim"), "stale SYNCs").unwrap_or(0);
    replay.check(
        n_stale == 0,
        &format!(
            "the replayed plant fell behind the log ({n_stale} SYNCs came while the one before \
             still waited for the plant): the machine ran the replay much slower than the recording"
        ),
    )?;
    replay.check_exit_codes()?;
    let replay_plant = replay.report()?;
    let answers = |log: &[OwnedLogRecord]| -> Vec<CanFrame> {
        log.iter()
            .map(|r| r.frame)
            .filter(timeless_drive_frame)
            .collect()
    };
    let (want, got) = (answers(&recorded), answers(&replayed));
    if want != got {
        let at = want
            .iter()
            .zip(&got)
            .position(|(a, b)| a != b)
            .unwrap_or(want.len().min(got.len()));
        return replay.check(
            false,
            &format!(
                "the replayed drive-sim answered {} frames, the original {}; they differ from \
                 answer {at}:\n--- original around it\n{}\n--- replay around it\n{}",
                got.len(),
                want.len(),
                around(&recorded, at),
                around(&replayed, at)
            ),
        );
    }
    let played: BTreeSet<u16> = replayed
        .iter()
        .filter(|r| from_master(&r.frame))
        .map(|r| r.frame.id())
        .collect();
    let n_played = replayed.iter().filter(|r| from_master(&r.frame)).count();
    replay.check(
        n_played == script.len(),
        &format!(
            "canplayer sent {n_played} of the {} master frames (ids {played:x?})",
            script.len()
        ),
    )?;
    for field in [
        "cycles",
        "final_position_m",
        "max_tracking_error_m",
        "rms_tracking_error_m",
        "fault",
    ] {
        replay.check(
            replay_plant[field] == original_plant[field],
            &format!(
                "replayed plant {field} = {}, original {}",
                replay_plant[field], original_plant[field]
            ),
        )?;
    }
    let kinds = |ids: &[u16]| {
        want.iter()
            .filter(|f| ids.contains(&(f.id() & !0x7F)))
            .count()
    };
    println!(
        "candump -l of a python canopen session: {} frames ({} from the master: {} SDO requests, {} SYNCs), \
         replayed with canplayer into a fresh drive-sim: {} answers identical ({} SDO responses, {} TPDOs, \
         {} EMCY), plant {} cycles, final positions {} m in both",
        recorded.len(),
        script.len(),
        script.iter().filter(|r| r.frame.id() & !0x7F == 0x600).count(),
        script.iter().filter(|r| r.frame.id() == 0x080).count(),
        want.len(),
        kinds(&[0x580]),
        kinds(&[0x180, 0x280, 0x380]),
        kinds(&[0x080]),
        replay_plant["cycles"],
        replay_plant["final_position_m"],
    );
    let _ = std::fs::remove_dir_all(&original.dir);
    let _ = std::fs::remove_dir_all(&replay.dir);
    Ok(())
}
