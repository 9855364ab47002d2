//! Master and simulated drives over an in-memory bus: boot, cyclic PDOs, faults, floods.

mod common;

use can_bridge::bus::LoopbackBus;
use can_bridge::cia402::PowerState;
use can_bridge::diag::DropReason;
use can_bridge::drive::{DriveEvent, DriveMeasurement, FaultCause, VoltageCommand};
use can_bridge::frame::{emcy_code, CanFrame, Message, NmtState};
use can_bridge::master::NodePhase;
use can_bridge::timing::BusTiming;
use common::Rig;

fn emcy_codes_after(rig: &Rig, since_ns: u64) -> Vec<(u64, u8, u16)> {
    rig.trace
        .iter()
        .filter(|(t, _)| *t >= since_ns)
        .filter_map(|(t, frame)| match Message::decode(frame) {
            Ok(Message::Emcy { node, emcy }) => Some((*t, node.get(), emcy.error_code)),
            _ => None,
        })
        .collect()
}

#[test]
fn master_brings_two_drives_to_operation_enabled_and_exchanges_cyclic_pdos() {
    let mut rig = Rig::new(&[1, 2], LoopbackBus::new());
    let n_cycles = rig.boot(50);
    assert!(
        rig.master.all_enabled(),
        "not enabled after {n_cycles} cycles"
    );
    assert!(n_cycles <= 10, "boot took {n_cycles} cycles");
    for drive in &rig.drives {
        assert_eq!(drive.nmt_state(), NmtState::Operational);
        assert_eq!(drive.power_state(), PowerState::OperationEnabled);
        // Configured by the master over SDO.
        assert_eq!(drive.od().get(0x1017, 0), Some(50));
        assert_eq!(drive.od().get(0x1016, 1), Some(0x007F_0096));
    }

    rig.set_measurement(
        0,
        DriveMeasurement {
            position_counts: 123_456,
            velocity_counts_per_s: -2_000.4,
            current_d_a: 0.5,
            current_q_a: -1.25,
            status_flags: 0,
        },
    );
    let voltages = [
        VoltageCommand {
            ud_v: 1.5,
            uq_v: -24.0,
        },
        VoltageCommand {
            ud_v: 0.0,
            uq_v: 12.345,
        },
    ];
    rig.cycle(&voltages);
    assert!(rig.master.cycle_complete());
    let m = rig.master.measurement(0).unwrap();
    assert_eq!(m.position_counts, 123_456);
    assert_eq!(m.velocity_counts_per_s, -2_000);
    assert!((m.current_d_a - 0.5).abs() < 1e-9 && (m.current_q_a + 1.25).abs() < 1e-9);
    assert_eq!(
        PowerState::from_statusword(m.statusword),
        Some(PowerState::OperationEnabled)
    );
    assert_eq!(rig.drives[0].voltage_command(), voltages[0]);
    assert_eq!(rig.drives[1].voltage_command(), voltages[1]);

    // Many cycles later everything still runs, nothing was dropped.
    for _ in 0..500 {
        rig.cycle(&voltages);
        assert!(rig.master.cycle_complete());
    }
    assert!(rig.master.all_enabled());
    for drive in &rig.drives {
        assert_eq!(drive.counters().total(), 0);
        assert_eq!(drive.tx_overflows(), 0);
    }
    assert_eq!(rig.master.counters().total(), 0);
}

#[test]
fn timed_bus_at_1_mbit_reports_load_of_a_1khz_cycle_with_two_drives() {
    let mut rig = Rig::new(&[1, 2], LoopbackBus::with_timing(BusTiming::new(1_000_000)));
    rig.boot(50);
    assert!(rig.master.all_enabled());
    let _ = rig.bus.end_cycle(rig.period_ns);
    rig.cycle(&[VoltageCommand::default(); 2]);
    let load = rig.bus.end_cycle(rig.period_ns).unwrap();
    // SYNC + 2 × (TPDO1, TPDO2, RPDO2), plus at most a heartbeat or two.
    assert!((7..=9).contains(&load.n_frames), "{load:?}");
    assert!(load.load > 0.5 && load.load < 1.0, "{load:?}");
    assert!(rig.master.cycle_complete());
}

fn is_master_heartbeat(frame: &CanFrame) -> bool {
    frame.id() == 0x77F
}

#[test]
fn heartbeat_loss_faults_the_drive_with_emcy_within_the_consumer_timeout_and_recovers() {
    let mut rig = Rig::new(&[1], LoopbackBus::new());
    rig.boot(50);
    assert!(rig.master.all_enabled());
    let volts = [VoltageCommand {
        ud_v: 0.0,
        uq_v: 10.0,
    }];
    // Monitoring starts with the first master heartbeat after 0x1016 was written
    // (CiA 301), the next one 50 ms after boot.
    while rig.now_ns < 60_000_000 {
        rig.cycle(&volts);
    }
    let last_heartbeat_ns = rig
        .trace
        .iter()
        .rev()
        .find(|(_, f)| is_master_heartbeat(f))
        .map(|(t, _)| *t)
        .unwrap();
    rig.drop_frame = is_master_heartbeat;
    while rig.drives[0].power_state() == PowerState::OperationEnabled && rig.now_ns < 1_000_000_000
    {
        rig.cycle(&volts);
    }
    let emcys = emcy_codes_after(&rig, last_heartbeat_ns);
    let &(emcy_ns, node, code) = emcys.first().expect("an EMCY");
    assert_eq!((node, code), (1, emcy_code::HEARTBEAT));
    // Consumer timeout is 150 ms (written by the master); detection within one cycle more.
    let latency_ns = emcy_ns - last_heartbeat_ns;
    assert!(
        latency_ns > 150_000_000 && latency_ns <= 152_000_000,
        "{latency_ns}"
    );
    assert_eq!(rig.drives[0].voltage_command(), VoltageCommand::default());
    assert_eq!(rig.drives[0].nmt_state(), NmtState::PreOperational);
    let mut saw_fault_line = false;
    while let Some(event) = rig.drives[0].pop_event() {
        if let DriveEvent::Fault { cause, .. } = event {
            assert!(matches!(cause, FaultCause::HeartbeatLoss { .. }));
            assert!(event.to_string().contains("heartbeat of master 127 lost"));
            saw_fault_line = true;
        }
    }
    assert!(saw_fault_line);
    rig.cycle(&volts);
    assert_eq!(rig.master.phase(0), Some(NodePhase::Faulted));

    // Recovery: heartbeat back, NMT + fault reset by the master.
    rig.drop_frame = |_| false;
    for _ in 0..20 {
        rig.cycle(&volts);
    }
    rig.master.recover(0, rig.now_ns);
    rig.boot(50);
    assert!(rig.master.all_enabled());
    assert_eq!(rig.drives[0].power_state(), PowerState::OperationEnabled);
    assert_eq!(rig.drives[0].od().get(0x1001, 0), Some(0));
    rig.cycle(&volts);
    assert_eq!(rig.drives[0].voltage_command(), volts[0]);
}

fn is_sync(frame: &CanFrame) -> bool {
    frame.id() == 0x080
}

#[test]
fn sync_loss_faults_the_drive_with_emcy_8700_within_the_sync_timeout() {
    let mut rig = Rig::new(&[3], LoopbackBus::new());
    rig.boot(50);
    let lost_at = rig.now_ns;
    rig.drop_frame = is_sync;
    for _ in 0..30 {
        rig.cycle(&[VoltageCommand::default()]);
    }
    let emcys = emcy_codes_after(&rig, lost_at);
    let &(emcy_ns, _, code) = emcys.first().expect("an EMCY");
    assert_eq!(code, emcy_code::SYNC_LOSS);
    // The last SYNC arrived one period before `lost_at`... at most; timeout 20 ms.
    assert!(emcy_ns - lost_at <= 21_000_000, "{}", emcy_ns - lost_at);
    assert!(matches!(
        rig.drives[0].power_state(),
        PowerState::Fault | PowerState::FaultReactionActive
    ));
    // One loss, one EMCY: the watchdog stays disarmed until the next NMT start.
    assert_eq!(emcys.len(), 1, "{emcys:?}");
}

fn is_drive_heartbeat(frame: &CanFrame) -> bool {
    frame.id() == 0x701
}

#[test]
fn master_marks_a_silent_drive_lost_and_stops_its_voltages() {
    use can_bridge::master::MasterEvent;
    let mut rig = Rig::new(&[1], LoopbackBus::new());
    rig.boot(50);
    let silent_from = rig.now_ns;
    rig.drop_frame = is_drive_heartbeat;
    while rig.master.phase(0) != Some(NodePhase::Lost) && rig.now_ns < 1_000_000_000 {
        rig.cycle(&[VoltageCommand::default()]);
    }
    assert_eq!(rig.master.phase(0), Some(NodePhase::Lost));
    // Last heartbeat at most 50 ms before `silent_from`, timeout 150 ms.
    assert!(
        rig.now_ns - silent_from <= 152_000_000,
        "{}",
        rig.now_ns - silent_from
    );
    let mut lost = false;
    while let Some(event) = rig.master.pop_event() {
        lost |= matches!(event, MasterEvent::Lost { .. });
    }
    assert!(lost);
    let n_sent = rig.trace.len();
    rig.cycle(&[VoltageCommand::default()]);
    assert!(rig.trace[n_sent..].iter().all(|(_, f)| f.id() != 0x301));
}

#[test]
fn rpdo_timeout_faults_the_drive_with_emcy_8250() {
    let mut rig = Rig::new(&[4], LoopbackBus::new());
    rig.boot(50);
    let stopped_at = rig.now_ns;
    rig.send_commands = false;
    for _ in 0..30 {
        rig.cycle(&[VoltageCommand::default()]);
    }
    let emcys = emcy_codes_after(&rig, stopped_at);
    assert_eq!(emcys.first().map(|e| e.2), Some(emcy_code::RPDO_TIMEOUT));
    assert!(emcys[0].0 - stopped_at <= 21_000_000);
    assert_eq!(rig.drives[0].voltage_command(), VoltageCommand::default());
}

#[test]
fn malformed_frame_flood_is_counted_and_dropped_while_the_cycle_goes_on() {
    let mut rig = Rig::new(&[1], LoopbackBus::new());
    rig.boot(50);
    let volts = [VoltageCommand {
        ud_v: 5.0,
        uq_v: 5.0,
    }];
    let junk = [
        CanFrame::new(0x301, &[1, 2, 3]).unwrap(), // RPDO2, wrong DLC
        CanFrame::new(0x123, &[0; 8]).unwrap(),    // unknown COB-ID
        CanFrame::new(0x301, &i32::MAX.to_le_bytes().repeat(2)).unwrap(), // > 300 V
        CanFrame::new(0x481, &[0; 8]).unwrap(),    // TPDO4, not mapped
        CanFrame::new(0x000, &[0x99, 1]).unwrap(), // bad NMT command
    ];
    for _ in 0..100 {
        for frame in &junk {
            for _ in 0..20 {
                assert!(rig.drives[0].on_frame(frame, rig.now_ns).is_err());
            }
        }
        rig.cycle(&volts);
        assert!(rig.master.cycle_complete());
    }
    let counters = rig.drives[0].counters();
    assert_eq!(counters.get(DropReason::WrongDlc), 2_000);
    assert_eq!(counters.get(DropReason::UnknownCobId), 2_000);
    assert_eq!(counters.get(DropReason::OutOfRange), 4_000);
    assert_eq!(counters.get(DropReason::NotMapped), 2_000);
    assert_eq!(rig.drives[0].power_state(), PowerState::OperationEnabled);
    assert_eq!(rig.drives[0].voltage_command(), volts[0]);
}

#[test]
fn sdo_reads_of_live_objects_and_refused_writes_answer_over_the_bus() {
    use can_bridge::frame::{AbortCode, SdoRequest, SdoResponse};
    let mut rig = Rig::new(&[2], LoopbackBus::new());
    rig.boot(50);
    rig.set_measurement(
        0,
        DriveMeasurement {
            position_counts: -77,
            ..DriveMeasurement::default()
        },
    );
    let node = common::node(2);
    let requests = [
        SdoRequest::Upload {
            index: 0x6064,
            sub: 0,
        },
        SdoRequest::Upload {
            index: 0x6041,
            sub: 0,
        },
        SdoRequest::Download {
            index: 0x6041,
            sub: 0,
            data: [0; 4],
            size: Some(2),
        },
        SdoRequest::Unsupported {
            command: 0x21,
            index: 0x1008,
            sub: 0,
        },
    ];
    let mut responses = Vec::new();
    for request in requests {
        let frame = Message::SdoRequest { node, request }.encode();
        rig.drives[0].on_frame(&frame, rig.now_ns).unwrap();
        rig.drives[0].poll(rig.now_ns, &mut |f| {
            if let Ok(Message::SdoResponse { response, .. }) = Message::decode(&f) {
                responses.push(response);
            }
        });
    }
    assert_eq!(
        responses,
        [
            SdoResponse::Upload {
                index: 0x6064,
                sub: 0,
                data: (-77i32).to_le_bytes(),
                size: 4
            },
            SdoResponse::Upload {
                index: 0x6041,
                sub: 0,
                data: [0x37, 0x02, 0, 0],
                size: 2
            },
            SdoResponse::Abort {
                index: 0x6041,
                sub: 0,
                code: AbortCode::READ_ONLY
            },
            SdoResponse::Abort {
                index: 0x1008,
                sub: 0,
                code: AbortCode::UNKNOWN_COMMAND
            },
        ]
    );
}

#[test]
fn nmt_stop_quick_stops_an_enabled_drive_and_silences_its_pdos() {
    use can_bridge::frame::{NmtCommand, NmtTarget};
    let mut rig = Rig::new(&[1], LoopbackBus::new());
    rig.boot(50);
    let stop = Message::Nmt {
        command: NmtCommand::Stop,
        target: NmtTarget::All,
    }
    .encode();
    rig.drives[0].on_frame(&stop, rig.now_ns).unwrap();
    assert_eq!(rig.drives[0].nmt_state(), NmtState::Stopped);
    assert_eq!(rig.drives[0].power_state(), PowerState::QuickStopActive);
    assert_eq!(rig.drives[0].voltage_command(), VoltageCommand::default());
    let before = rig.drives[0].n_syncs();
    rig.cycle(&[VoltageCommand::default()]);
    assert_eq!(rig.drives[0].n_syncs(), before);
    // RPDOs are refused in stopped and counted.
    assert!(rig.drives[0].counters().get(DropReason::WrongNmtState) >= 1);
}

fn simulated_fault_sdo(node: u8, error_code: u16) -> CanFrame {
    Message::SdoRequest {
        node: common::node(node),
        request: can_bridge::frame::SdoRequest::Download {
            index: can_bridge::od::index::SIMULATED_FAULT,
            sub: 0,
            data: u32::from(error_code).to_le_bytes(),
            size: Some(2),
        },
    }
    .encode()
}

#[test]
fn drive_fault_mid_run_is_answered_with_zero_voltage_and_fault_reset_recovers_it() {
    use can_bridge::bus::EndpointId;
    use can_bridge::role::drive_sim::CycleAnswer;

    let mut rig = Rig::new(&[1, 2], LoopbackBus::new());
    assert!(rig.boot(200) < 200, "boot");
    let volts = [VoltageCommand {
        ud_v: 1.0,
        uq_v: 5.0,
    }; 2];
    // Boot: before the run started every node's RPDO is awaited, enabled or not.
    assert!(CycleAnswer::at_sync(&rig.drives, false).needs_rpdo(0));
    for _ in 0..5 {
        let answer = CycleAnswer::at_sync(&rig.drives, true);
        rig.cycle(&volts);
        assert!(rig.master.cycle_complete() && answer.complete(&rig.drives));
    }
    assert_eq!(rig.drives[0].voltage_command().uq_v, 5.0);

    // Without the master's RPDOs the cycle stays open: the plant is not answered early.
    rig.send_commands = false;
    let answer = CycleAnswer::at_sync(&rig.drives, true);
    rig.cycle(&volts);
    assert!(!answer.complete(&rig.drives));
    rig.send_commands = true;

    // Node 1 faults (SDO to 0x2002) just before a SYNC it was expected to answer.
    let answer = CycleAnswer::at_sync(&rig.drives, true);
    assert!(answer.needs_rpdo(0) && answer.needs_rpdo(1));
    let fault_ns = rig.now_ns;
    rig.bus
        .send(EndpointId(0), simulated_fault_sdo(1, 0xFF01), rig.now_ns);
    rig.cycle(&volts);
    assert_eq!(rig.drives[0].power_state(), PowerState::FaultReactionActive);
    assert_eq!(emcy_codes_after(&rig, fault_ns), [(fault_ns, 1, 0xFF01)]);
    assert_eq!(
        rig.drives[0]
            .od()
            .get(can_bridge::od::index::SIMULATED_FAULT, 0),
        Some(0)
    );
    assert_eq!(rig.drives[0].voltage_command(), VoltageCommand::default());
    assert_eq!(rig.drives[1].voltage_command().uq_v, 5.0);
    // The master got no RPDO2 out to node 1, yet the cycle is answered (zero for it).
    assert!(answer.complete(&rig.drives) && answer.faulted(&rig.drives[0]));
    assert_eq!(rig.master.phase(0), Some(NodePhase::Faulted));
    assert!(!rig.master.cycle_complete());
    // Its TPDOs go on (still NMT operational), so the master's cycle has data.
    assert!(rig.master.cycle_measured());
    assert_eq!(rig.master.nmt_state(0), Some(NmtState::Operational));

    // Fault reset without a reboot; the other drive keeps its voltage throughout.
    assert!(
        !rig.master.reset_fault(1, rig.now_ns),
        "node 2 is not faulted"
    );
    assert!(rig.master.reset_fault(0, rig.now_ns));
    let mut n_cycles = 0;
    while rig.master.phase(0) != Some(NodePhase::OperationEnabled) && n_cycles < 100 {
        let answer = CycleAnswer::at_sync(&rig.drives, true);
        // Node 1's RPDO is awaited again only once it is enabled (the master then sees
        // that in this cycle's TPDO1 and sends it one).
        assert_eq!(answer.needs_rpdo(0), rig.drives[0].output_enabled());
        assert!(answer.needs_rpdo(1));
        rig.cycle(&volts);
        assert!(answer.complete(&rig.drives));
        assert!(rig.master.cycle_measured());
        assert_eq!(rig.drives[1].voltage_command().uq_v, 5.0);
        n_cycles += 1;
    }
    // Stop hold 10 ms at a 1 ms cycle, then fault reset, shutdown, switch on, enable.
    assert!((10..30).contains(&n_cycles), "{n_cycles} cycles to recover");
    assert_eq!(
        rig.drives[0].od().get(can_bridge::od::index::ERROR_CODE, 0),
        Some(0)
    );
    rig.cycle(&volts);
    assert!(rig.master.cycle_complete());
    assert_eq!(rig.drives[0].voltage_command().uq_v, 5.0);

    // Both drives faulted: the cycle is answered at its SYNC, all zero.
    rig.bus
        .send(EndpointId(0), simulated_fault_sdo(1, 0xFF02), rig.now_ns);
    rig.bus
        .send(EndpointId(0), simulated_fault_sdo(2, 0xFF02), rig.now_ns);
    rig.cycle(&volts);
    let answer = CycleAnswer::at_sync(&rig.drives, true);
    assert!(!answer.needs_rpdo(0) && !answer.needs_rpdo(1));
    assert!(answer.complete(&rig.drives));
    assert!(rig.master.cycle_measured());
}

#[test]
fn reference_travels_as_target_position_0x607a_before_the_voltage_each_cycle() {
    use can_bridge::role::drive_sim::CycleAnswer;

    let mut rig = Rig::new(&[1, 2], LoopbackBus::new());
    assert!(rig.boot(200) < 200, "boot");
    let volts = [VoltageCommand::default(); 2];
    // No reference set: no RPDO4, the drive-sim knows no reference.
    let answer = CycleAnswer::at_sync(&rig.drives, true);
    rig.cycle(&volts);
    assert_eq!(answer.target_counts(0, &rig.drives[0]), None);

    // 1.23456 mm at 10^7 counts/m; a negative one on drive 2.
    rig.master.set_target_position(0, 0.001_234_56);
    rig.master.set_target_position(1, -0.25);
    let since = rig.now_ns;
    let answer = CycleAnswer::at_sync(&rig.drives, true);
    rig.cycle(&volts);
    assert_eq!(answer.target_counts(0, &rig.drives[0]), Some(12_346));
    assert_eq!(answer.target_counts(1, &rig.drives[1]), Some(-2_500_000));
    assert_eq!(
        rig.drives[0]
            .od()
            .get(can_bridge::od::index::TARGET_POSITION, 0),
        Some(12_346)
    );
    // On the wire: RPDO4 0x501 (DLC 4) right before RPDO2 0x301 of the same node.
    let ids: Vec<u16> = rig
        .trace
        .iter()
        .filter(|(t, _)| *t >= since)
        .map(|(_, f)| f.id())
        .filter(|id| (0x300..0x600).contains(id))
        .collect();
    assert_eq!(ids, [0x501, 0x301, 0x502, 0x302]);

    // NaN (an axis without reference) sends none.
    rig.master.set_target_position(0, f64::NAN);
    let answer = CycleAnswer::at_sync(&rig.drives, true);
    rig.cycle(&volts);
    assert_eq!(answer.target_counts(0, &rig.drives[0]), None);
    assert_eq!(answer.target_counts(1, &rig.drives[1]), Some(-2_500_000));
}

#[test]
fn derived_velocity_reaches_the_master_in_tpdo2() {
    use can_bridge::role::drive_sim::EncoderVelocity;

    let mut rig = Rig::new(&[1], LoopbackBus::new());
    assert!(rig.boot(200) < 200, "boot");
    let mut velocity = EncoderVelocity::default();
    let volts = [VoltageCommand::default()];
    // 1 mm/s at 10^7 counts/m: 10 counts per 1 ms sample.
    for seq in 0..5u64 {
        let counts = 7_000 + 10 * seq as i64;
        let v = velocity.update(seq, seq * 1_000_000, counts);
        rig.set_measurement(
            0,
            DriveMeasurement {
                position_counts: counts,
                velocity_counts_per_s: v,
                ..DriveMeasurement::default()
            },
        );
        rig.cycle(&volts);
    }
    let m = rig.master.measurement(0).unwrap();
    assert_eq!(m.velocity_counts_per_s, 10_000);
    assert_eq!(m.position_counts, 7_040);
}

#[test]
fn drive_stopped_by_someone_else_is_faulted_by_its_heartbeat_and_rebooted_while_the_other_runs() {
    use can_bridge::bus::EndpointId;
    use can_bridge::frame::{NmtCommand, NmtTarget};

    let mut rig = Rig::new(&[1, 2], LoopbackBus::new());
    assert!(rig.boot(200) < 200, "boot");
    let volts = [VoltageCommand {
        ud_v: 0.0,
        uq_v: 2.0,
    }; 2];
    rig.cycle(&volts);
    let stop = Message::Nmt {
        command: NmtCommand::Stop,
        target: NmtTarget::Node(common::node(1)),
    }
    .encode();
    // From a third party (endpoint 9): the master does not know of it.
    rig.bus.send(EndpointId(9), stop, rig.now_ns);
    let mut n_cycles = 0;
    while rig.master.phase(0) == Some(NodePhase::OperationEnabled) && n_cycles < 200 {
        rig.cycle(&volts);
        n_cycles += 1;
    }
    // Its next heartbeat (50 ms period as configured by the master) says stopped.
    assert!(n_cycles <= 52, "{n_cycles} cycles until the fault");
    assert_eq!(rig.master.phase(0), Some(NodePhase::Faulted));
    assert_eq!(rig.master.nmt_state(0), Some(NmtState::Stopped));
    assert!(
        !rig.master.reset_fault(0, rig.now_ns),
        "stopped: needs a reboot"
    );
    // Node 2 carries the cycle meanwhile (until the heartbeat the roles wait for node 1's
    // TPDOs, which the rig does not).
    rig.cycle(&volts);
    assert!(rig.master.cycle_measured() && !rig.master.cycle_complete());
    rig.master.recover(0, rig.now_ns);
    let mut n_boot = 0;
    while rig.master.phase(0) != Some(NodePhase::OperationEnabled) && n_boot < 200 {
        rig.cycle(&volts);
        assert!(rig.master.cycle_measured());
        n_boot += 1;
    }
    assert!(n_boot < 200, "node 1 did not come back");
    assert_eq!(rig.drives[1].voltage_command().uq_v, 2.0);
}
