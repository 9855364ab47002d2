//! What independent CANopen stacks found wrong (the vcan suite runs python `canopen` and
//! can-utils against the roles: tests/vm/suite/python.rs, can_utils.rs), each pinned here
//! over the in-memory bus.

mod common;

use std::collections::BTreeMap;

use can_bridge::bus::{EndpointId, LoopbackBus};
use can_bridge::diag::DropReason;
use can_bridge::drive::VoltageCommand;
use can_bridge::drive::{DriveConfig, DriveNode};
use can_bridge::frame::{CanFrame, Message, NodeId, SdoRequest, SdoResponse};
use can_bridge::role::drive_sim::{SyncGate, SyncStep};
use common::{node, Rig};

/// The sections of an EDS (CiA 306 INI syntax): name -> key -> value.
fn sections(text: &str) -> BTreeMap<String, BTreeMap<String, String>> {
    let mut out: BTreeMap<String, BTreeMap<String, String>> = BTreeMap::new();
    let mut current = String::new();
    for line in text.lines().map(str::trim) {
        if let Some(name) = line.strip_prefix('[').and_then(|l| l.strip_suffix(']')) {
            current = name.to_owned();
            out.entry(current.clone()).or_default();
        } else if let Some((key, value)) = line.split_once('=') {
            if !line.starts_with(';') {
                out.entry(current.clone())
                    .or_default()
                    .insert(key.to_owned(), value.to_owned());
            }
        }
    }
    out
}

/// An EDS DefaultValue for node `node`: decimal, 0x hex, or `$NODEID+...`.
fn default_value(text: &str, node: NodeId) -> i64 {
    let (base, text) = match text.strip_prefix("$NODEID+") {
        Some(rest) => (i64::from(node.get()), rest),
        None => (0, text),
    };
    let value = match text.strip_prefix("0x") {
        Some(hex) => i64::from_str_radix(hex, 16).unwrap(),
        None => text.parse().unwrap(),
    };
    base + value
}

/// SDO upload of index:sub from `drive` over the bus (endpoint 0 the client, 1 the drive).
fn upload(bus: &mut LoopbackBus, drive: &mut DriveNode, index: u16, sub: u8) -> SdoResponse {
    let request = Message::SdoRequest {
        node: drive.node_id(),
        request: SdoRequest::Upload { index, sub },
    }
    .encode();
    bus.send(EndpointId(0), request, 0);
    let mut to_drive = Vec::new();
    bus.deliver(0, |from, frame| {
        if from == EndpointId(0) {
            to_drive.push(*frame);
        }
    });
    for frame in &to_drive {
        drive.on_frame(frame, 0).unwrap();
    }
    drive.poll(0, &mut |frame| bus.send(EndpointId(1), frame, 0));
    let mut response = None;
    bus.deliver(0, |from, frame| {
        if from == EndpointId(1) {
            if let Ok(Message::SdoResponse { response: r, .. }) = Message::decode(frame) {
                response = Some(r);
            }
        }
    });
    response.expect("an SDO response")
}

/// python canopen's PDO code reads each PDO's mapping record as `map[0]`, `map[1]`, ...; the
/// EDS described TPDO4's mapping (0x1A03, nothing mapped) as a VAR, because it has only
/// sub-index 0, and the reader failed on it ("'SdoVariable' object is not subscriptable").
/// CiA 301 defines every PDO communication and mapping parameter as a record: an EDS reader
/// finds each as `ObjectType=0x9` with its sub-index 0, and walks it over SDO to the EDS's
/// values.
#[test]
fn an_eds_reader_walks_every_pdo_parameter_record_over_sdo() {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/drive.eds")).unwrap();
    let eds = sections(&text);
    let id = node(3);
    let mut drive = DriveNode::new(DriveConfig::new(id), 0);
    drive.poll(0, &mut |_| {});
    let mut bus = LoopbackBus::new();
    let mut n_records = 0;
    for index in (0x1400..=0x1403)
        .chain(0x1600..=0x1603)
        .chain(0x1800..=0x1803)
        .chain(0x1A00..=0x1A03)
    {
        let name = format!("{index:04X}");
        let object = &eds[&name];
        assert_eq!(object["ObjectType"], "0x9", "[{name}] must be a RECORD");
        let n_subs: usize = object["SubNumber"].parse().unwrap();
        let sub0 = &eds[&format!("{name}sub0")];
        let highest = default_value(&sub0["DefaultValue"], id);
        assert_eq!(
            n_subs as i64,
            highest + 1,
            "[{name}] SubNumber vs sub-index 0"
        );
        for sub in 0..=highest as u8 {
            let entry = &eds[&format!("{name}sub{sub:X}")];
            let want = default_value(&entry["DefaultValue"], id);
            match upload(&mut bus, &mut drive, index, sub) {
                SdoResponse::Upload { data, size, .. } => {
                    let raw = i64::from(u32::from_le_bytes(data));
                    assert_eq!(raw, want, "{name}sub{sub} over SDO");
                    assert_eq!(
                        u16::from(size) * 8,
                        entry_bits(&entry["DataType"]),
                        "{name}sub{sub}"
                    );
                }
                other => panic!("{name}sub{sub}: {other:?}"),
            }
        }
        n_records += 1;
    }
    assert_eq!(n_records, 16);
}

fn entry_bits(data_type: &str) -> u16 {
    match data_type {
        "0x0005" => 8,
        "0x0006" => 16,
        "0x0007" => 32,
        other => panic!("unexpected PDO parameter type {other}"),
    }
}

/// A drive-sim's bus cycle over the in-memory bus, with the role's SYNC rule: the master
/// is endpoint 0, the drive-sim (its gate and drives) endpoint 1.
struct DriveSimSide {
    gate: SyncGate,
    /// Whether the plant's latest Sample is unanswered.
    fresh: bool,
}

impl DriveSimSide {
    /// Delivers what is on the bus: the drive-sim's frames to the master, the rest through
    /// the gate (a SYNC that starts a cycle, or another frame) to the drives.
    fn pump(&mut self, rig: &mut Rig) {
        loop {
            let mut delivered = Vec::new();
            rig.bus
                .deliver(rig.now_ns, |from, frame| delivered.push((from, *frame)));
            if delivered.is_empty() {
                return;
            }
            for (from, frame) in delivered {
                if from == EndpointId(1) {
                    let _ = rig.master.on_frame(&frame, rig.now_ns);
                    continue;
                }
                match self
                    .gate
                    .on_frame(&frame, rig.now_ns, self.fresh, &rig.drives, true)
                {
                    SyncStep::Start | SyncStep::ToNodes => self.deliver_to_drives(rig, &frame),
                    SyncStep::Held | SyncStep::Replaced => {}
                }
            }
            let mut out = Vec::new();
            rig.master.flush(&mut |frame| out.push(frame));
            for frame in out {
                rig.bus.send(EndpointId(0), frame, rig.now_ns);
            }
        }
    }

    fn deliver_to_drives(&mut self, rig: &mut Rig, frame: &CanFrame) {
        let now = rig.now_ns;
        let mut out = Vec::new();
        for drive in &mut rig.drives {
            let _ = drive.on_frame(frame, now);
            drive.poll(now, &mut |f| out.push(f));
        }
        for f in out {
            rig.bus.send(EndpointId(1), f, now);
        }
    }
}

/// A `cangen` flood stalled the closed loop: the drive-sim took any frame with COB-ID 0x080
/// for a SYNC, so a malformed one (DLC 2) that came while the master's SYNC was held for the
/// plant replaced it; the nodes then dropped it, sent no TPDOs, and the master waited for
/// them until its lockstep timeout. A malformed frame on the SYNC COB-ID is counted by each
/// drive and never replaces the held SYNC, which starts its cycle once the plant answers.
#[test]
fn a_malformed_sync_while_a_sync_is_held_does_not_take_its_cycle() {
    let mut rig = Rig::new(&[1, 2], LoopbackBus::new());
    rig.boot(50);
    assert!(rig.master.all_enabled());
    let before: Vec<_> = rig.drives.iter().map(|d| *d.counters()).collect();
    let mut side = DriveSimSide {
        gate: SyncGate::default(),
        fresh: false,
    };
    rig.now_ns += rig.period_ns;
    let now = rig.now_ns;
    let mut out = Vec::new();
    rig.master.begin_cycle(now, &mut |frame| out.push(frame));
    for frame in out {
        rig.bus.send(EndpointId(0), frame, now);
    }
    side.pump(&mut rig);
    assert!(
        side.gate.holding(),
        "the plant has not answered: the SYNC waits"
    );
    // cangen: `-I 080 -L 2`, and a SYNC with counter 0.
    for bad in [&[0x12u8, 0x34][..], &[0x00]] {
        rig.bus
            .send(EndpointId(2), CanFrame::new(0x080, bad).unwrap(), now);
    }
    side.pump(&mut rig);
    assert!(!rig.master.cycle_complete());
    // The plant's next Sample: the held SYNC is the master's, and its TPDOs complete the cycle.
    side.fresh = true;
    let (sync, _) = side
        .gate
        .release(now, side.fresh, None)
        .expect("the master's SYNC is held");
    assert_eq!(Message::decode(&sync), Ok(Message::Sync { counter: None }));
    side.deliver_to_drives(&mut rig, &sync);
    side.pump(&mut rig);
    assert!(rig.master.cycle_complete(), "the cycle got its TPDOs");
    for (drive, before) in rig.drives.iter().zip(&before) {
        let counted = |reason| drive.counters().get(reason) - before.get(reason);
        assert_eq!(counted(DropReason::WrongDlc), 1, "node {}", drive.node_id());
        assert_eq!(
            counted(DropReason::OutOfRange),
            1,
            "node {}",
            drive.node_id()
        );
    }
}

/// A `candump -l` log replayed with `canplayer` lost plant cycles: a replayed (or a cyclic
/// PLC) master sends its RPDOs right after the SYNC, without waiting for the TPDOs, and when
/// the plant's Sample came later than that, the drive-sim held the SYNC, took the RPDOs
/// meanwhile, and then waited for newer ones: every cycle after it answered a cycle late,
/// and the last one never. The RPDOs after a SYNC answer its cycle, held or not.
#[test]
fn rpdos_that_come_while_their_sync_is_held_answer_its_cycle() {
    let mut rig = Rig::new(&[1, 2], LoopbackBus::new());
    rig.boot(50);
    assert!(rig.master.all_enabled());
    let mut side = DriveSimSide {
        gate: SyncGate::default(),
        fresh: false,
    };
    rig.now_ns += rig.period_ns;
    let now = rig.now_ns;
    let mut out = Vec::new();
    rig.master.begin_cycle(now, &mut |frame| out.push(frame));
    // The master sends the voltages at once, without the TPDOs of this cycle.
    for drive_idx in 0..2 {
        rig.master.set_voltage(
            drive_idx,
            VoltageCommand {
                ud_v: 0.0,
                uq_v: 1.5 + drive_idx as f64,
            },
        );
    }
    rig.master.send_commands(&mut |frame| out.push(frame));
    for frame in out {
        rig.bus.send(EndpointId(0), frame, now);
    }
    side.pump(&mut rig);
    assert!(
        side.gate.holding(),
        "the plant has not answered: the SYNC waits"
    );
    assert!(
        rig.drives.iter().all(|d| d.n_voltage_rpdos() > 0),
        "the drives took the RPDOs"
    );
    side.fresh = true;
    let (sync, answer) = side.gate.release(now, true, None).expect("the held SYNC");
    side.deliver_to_drives(&mut rig, &sync);
    assert!(
        answer.complete(&rig.drives),
        "the RPDOs that followed the SYNC answer its cycle: the Command goes to the plant"
    );
    let applied: Vec<f64> = rig
        .drives
        .iter()
        .map(|d| d.voltage_command().uq_v)
        .collect();
    assert_eq!(applied, [1.5, 2.5]);
}

/// With the flood's stall the master waited for TPDOs for seconds and sent no heartbeat
/// meanwhile (it went out only when a cycle began), so its drives took it for lost. CiA 301
/// has the producer send at its period whatever else it does: while one cycle waits (for
/// TPDOs that do not come, for the controller) the master's heartbeat goes on every 50 ms,
/// and a drive monitoring it with a short consumer time stays operation enabled.
#[test]
fn master_heartbeat_keeps_its_period_while_a_cycle_waits() {
    use can_bridge::cia402::PowerState;
    use can_bridge::frame::NmtState;
    use can_bridge::master::{Master, MasterConfig};

    // The drive's SYNC and RPDO watchdogs are off: only its heartbeat consumer watches.
    let drive = DriveNode::new(
        DriveConfig {
            sync_timeout_ns: 0,
            rpdo_timeout_ns: 0,
            ..DriveConfig::new(node(1))
        },
        0,
    );
    let master = Master::new(MasterConfig::new(&[node(1)]).unwrap());
    let mut rig = Rig::with_parts(master, vec![drive], LoopbackBus::new());
    rig.boot(50);
    assert!(rig.master.all_enabled());
    // Configured by the master: its heartbeat is monitored with 150 ms.
    assert_eq!(rig.drives[0].od().get(0x1016, 1), Some(0x007F_0096));
    rig.now_ns += rig.period_ns;
    let start = rig.now_ns;
    rig.master.begin_cycle(start, &mut |_| {});
    // One cycle that waits 1 s (its SYNC is lost): the master only polls meanwhile.
    let mut beats = Vec::new();
    for step in 1..=100u64 {
        let now = start + step * 10_000_000;
        let mut out = Vec::new();
        rig.master.poll(now, &mut |frame| out.push(frame));
        for frame in out {
            if frame.id() == 0x77F {
                beats.push(now);
            }
            rig.bus.send(EndpointId(0), frame, now);
        }
        let mut delivered = Vec::new();
        rig.bus.deliver(now, |_, frame| delivered.push(*frame));
        for frame in delivered {
            let _ = rig.drives[0].on_frame(&frame, now);
        }
        rig.drives[0].poll(now, &mut |_| {});
    }
    let gaps: Vec<u64> = beats.windows(2).map(|w| w[1] - w[0]).collect();
    assert!(
        beats.len() >= 19 && gaps.iter().all(|g| *g <= 50_000_000),
        "{} heartbeats in 1 s, gaps {gaps:?} ns",
        beats.len()
    );
    let drive = &rig.drives[0];
    assert_eq!(drive.nmt_state(), NmtState::Operational);
    assert_eq!(drive.power_state(), PowerState::OperationEnabled);
}

/// The bridges sleep until `Master::next_due_ns` instead of polling in slices: woken only
/// then, the master still sends every heartbeat on its period, and at no wake-up is there
/// nothing to send (the time it names is the heartbeat's, not earlier).
#[test]
fn master_woken_only_when_next_due_sends_every_heartbeat_on_time() {
    use can_bridge::master::{Master, MasterConfig};

    let master = Master::new(MasterConfig::new(&[node(1)]).unwrap());
    let mut rig = Rig::with_parts(
        master,
        vec![DriveNode::new(DriveConfig::new(node(1)), 0)],
        LoopbackBus::new(),
    );
    assert_eq!(
        rig.master.next_due_ns(),
        None,
        "nothing due before the master started"
    );
    rig.boot(50);
    rig.now_ns += rig.period_ns;
    let start = rig.now_ns;
    rig.master.begin_cycle(start, &mut |_| {});
    let mut beats = Vec::new();
    let mut now = start;
    for _ in 0..20 {
        let due = rig
            .master
            .next_due_ns()
            .expect("a started master has its heartbeat due");
        assert!(
            due > now && due <= now + 50_000_000,
            "due {due} ns at {now} ns"
        );
        now = due;
        let mut out = Vec::new();
        rig.master.poll(now, &mut |frame| out.push(frame));
        assert!(
            out.iter().any(|f| f.id() == 0x77F),
            "woken at {now} ns for its heartbeat, it sent {out:?}"
        );
        beats.push(now);
    }
    let gaps: Vec<u64> = beats.windows(2).map(|w| w[1] - w[0]).collect();
    assert!(gaps.iter().all(|g| *g == 50_000_000), "gaps {gaps:?} ns");
}

/// A booted master and drives whose SYNC and RPDO watchdogs are off (cycles here are
/// driven by hand), the master counting answers as in lockstep if `count_answers`.
fn counting_rig(count_answers: bool) -> Rig {
    use can_bridge::master::{Master, MasterConfig};
    let ids = [node(1), node(2)];
    let mut config = MasterConfig::new(&ids).unwrap();
    config.count_answers = count_answers;
    let drives = ids
        .iter()
        .map(|id| {
            DriveNode::new(
                DriveConfig {
                    sync_timeout_ns: 0,
                    rpdo_timeout_ns: 0,
                    ..DriveConfig::new(*id)
                },
                0,
            )
        })
        .collect();
    let mut rig = Rig::with_parts(Master::new(config), drives, LoopbackBus::new());
    rig.boot(50);
    assert!(rig.master.all_enabled());
    rig
}

/// Begins a master cycle at `now` and hands its frames to the drives, not to the bus:
/// what the drives answer is returned, to be delivered to the master when a test says.
fn sync_to_drives(rig: &mut Rig, now: u64) -> Vec<CanFrame> {
    let mut out = Vec::new();
    rig.master.begin_cycle(now, &mut |frame| out.push(frame));
    let mut answers = Vec::new();
    for frame in &out {
        for drive in &mut rig.drives {
            let _ = drive.on_frame(frame, now);
            drive.poll(now, &mut |f| answers.push(f));
        }
    }
    answers
}

/// python drives, slow to send their first TPDOs on an emulated machine, had SYNCs queued
/// while the master sent on; TPDOs do not say which SYNC they answer, so the master took
/// each drive's answer to an earlier SYNC for the current one's, for the rest of the run,
/// and saw every state change (the drive's fault too) 7 SYNCs late. Counting (lockstep):
/// a drive answers every SYNC after its NMT start, in order, so the answers to the three
/// earlier SYNCs are not this cycle's, and the fourth completes it.
#[test]
fn answers_to_earlier_syncs_are_not_taken_for_this_cycles_in_lockstep() {
    for count_answers in [true, false] {
        let mut rig = counting_rig(count_answers);
        let mut now = rig.now_ns + rig.period_ns;
        let mut queued = Vec::new();
        for _ in 0..3 {
            queued.extend(sync_to_drives(&mut rig, now));
            now += rig.period_ns;
        }
        let this_cycles = sync_to_drives(&mut rig, now);
        for frame in &queued {
            rig.master.on_frame(frame, now).unwrap();
        }
        if !count_answers {
            // Without counting, the first queued answers complete the cycle: the bug.
            assert!(rig.master.cycle_complete());
            continue;
        }
        assert!(
            !rig.master.cycle_complete(),
            "the answers to three earlier SYNCs do not complete this cycle"
        );
        assert_eq!(
            rig.master.n_stale_answers(),
            3 * 2 * 2,
            "TPDO1 and TPDO2 of 2 drives"
        );
        for frame in &this_cycles {
            rig.master.on_frame(frame, now).unwrap();
        }
        assert!(
            rig.master.cycle_complete(),
            "this cycle's own answers complete it"
        );
        // Caught up: the next cycle's answers are its own at once.
        now += rig.period_ns;
        for frame in sync_to_drives(&mut rig, now) {
            rig.master.on_frame(&frame, now).unwrap();
        }
        assert!(rig.master.cycle_complete());
        assert_eq!(rig.master.n_stale_answers(), 12);
        assert_eq!(rig.master.n_settled(), 0);
    }
}

/// A SYNC a drive never answers (lost, or replaced while the drive-sim held it) must not
/// leave the count one behind for good, which would have the lockstep master wait for an
/// answer that never comes in every cycle: once the drive was quiet for `answer_quiet_ns`
/// after an answer counted as an earlier SYNC's, that answer is this cycle's.
#[test]
fn a_sync_never_answered_is_given_up_after_a_quiet_time() {
    let mut rig = counting_rig(true);
    let quiet_ns = rig.master.config().answer_quiet_ns;
    let mut now = rig.now_ns + rig.period_ns;
    // This SYNC is lost: nothing reaches the drives.
    rig.master.begin_cycle(now, &mut |_| {});
    now += rig.period_ns;
    let answers = sync_to_drives(&mut rig, now);
    for frame in &answers {
        rig.master.on_frame(frame, now).unwrap();
    }
    assert!(
        !rig.master.cycle_complete(),
        "taken for the lost SYNC's, at first"
    );
    let due = rig
        .master
        .next_due_ns()
        .expect("the master wakes to settle");
    assert!(
        due <= now + quiet_ns + 1,
        "due {due}, now {now}: it wakes to give up"
    );
    // Meanwhile the heartbeats go both ways (each side monitors the other's).
    let answered_ns = now;
    while now < answered_ns + quiet_ns {
        now += 10_000_000;
        assert!(!rig.master.cycle_complete(), "not quiet long enough yet");
        let mut out = Vec::new();
        rig.master.poll(now, &mut |frame| out.push(frame));
        let mut beats = Vec::new();
        for drive in &mut rig.drives {
            for frame in &out {
                let _ = drive.on_frame(frame, now);
            }
            drive.poll(now, &mut |frame| beats.push(frame));
        }
        for frame in &beats {
            rig.master.on_frame(frame, now).unwrap();
        }
    }
    rig.master.poll(answered_ns + quiet_ns + 1, &mut |_| {});
    assert!(
        rig.master.cycle_complete(),
        "quiet: the answers were this cycle's"
    );
    assert_eq!(rig.master.n_settled(), 2);
    // And the count is right again.
    now += rig.period_ns;
    for frame in sync_to_drives(&mut rig, now) {
        rig.master.on_frame(&frame, now).unwrap();
    }
    assert!(rig.master.cycle_complete());
}
