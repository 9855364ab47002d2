//! Property tests: every valid message round-trips; no frame, byte or line panics.

use can_bridge::drive::{DriveConfig, DriveNode};
use can_bridge::frame::{
    AbortCode, CanFrame, Emergency, Message, NmtCommand, NmtState, NmtTarget, NodeId, RxPdo,
    SdoRequest, SdoResponse, TxPdo,
};
use can_bridge::log::{parse_line, write_line};
use can_bridge::master::{Master, MasterConfig};
use can_bridge::timing::{frame_bits, Stuffing};
use proptest::prelude::*;

fn node_id() -> impl Strategy<Value = NodeId> {
    (1u8..=127).prop_map(|raw| NodeId::new(raw).unwrap())
}

fn nmt_command() -> impl Strategy<Value = NmtCommand> {
    prop_oneof![
        Just(NmtCommand::Start),
        Just(NmtCommand::Stop),
        Just(NmtCommand::EnterPreOperational),
        Just(NmtCommand::ResetNode),
        Just(NmtCommand::ResetCommunication),
    ]
}

fn nmt_state() -> impl Strategy<Value = NmtState> {
    prop_oneof![
        Just(NmtState::BootUp),
        Just(NmtState::Stopped),
        Just(NmtState::Operational),
        Just(NmtState::PreOperational),
    ]
}

/// An unsupported SDO command byte: segment, block or invalid specifiers, or an
/// initiate download that is not expedited.
fn unsupported_sdo_command() -> impl Strategy<Value = u8> {
    any::<u8>().prop_filter("not an implemented command", |c| {
        let cs = c >> 5;
        !(cs == 2 || cs == 4 || (cs == 1 && c & 0x02 != 0))
    })
}

fn unsupported_sdo_response_command() -> impl Strategy<Value = u8> {
    any::<u8>().prop_filter("not an implemented response", |c| {
        let cs = c >> 5;
        !(cs == 3 || cs == 4 || (cs == 2 && c & 0x02 != 0))
    })
}

fn sdo_request() -> impl Strategy<Value = SdoRequest> {
    prop_oneof![
        (
            any::<u16>(),
            any::<u8>(),
            any::<[u8; 4]>(),
            proptest::option::of(1u8..=4)
        )
            .prop_map(|(index, sub, data, size)| SdoRequest::Download {
                index,
                sub,
                data,
                size
            }),
        (any::<u16>(), any::<u8>()).prop_map(|(index, sub)| SdoRequest::Upload { index, sub }),
        (any::<u16>(), any::<u8>(), any::<u32>()).prop_map(|(index, sub, code)| {
            SdoRequest::Abort {
                index,
                sub,
                code: AbortCode(code),
            }
        }),
        (unsupported_sdo_command(), any::<u16>(), any::<u8>()).prop_map(|(command, index, sub)| {
            SdoRequest::Unsupported {
                command,
                index,
                sub,
            }
        }),
    ]
}

fn sdo_response() -> impl Strategy<Value = SdoResponse> {
    prop_oneof![
        (any::<u16>(), any::<u8>())
            .prop_map(|(index, sub)| SdoResponse::DownloadAck { index, sub }),
        (any::<u16>(), any::<u8>(), any::<[u8; 4]>(), 1u8..=4).prop_map(
            |(index, sub, mut data, size)| {
                for byte in &mut data[usize::from(size)..] {
                    *byte = 0;
                }
                SdoResponse::Upload {
                    index,
                    sub,
                    data,
                    size,
                }
            }
        ),
        (any::<u16>(), any::<u8>(), any::<u32>()).prop_map(|(index, sub, code)| {
            SdoResponse::Abort {
                index,
                sub,
                code: AbortCode(code),
            }
        }),
        (
            unsupported_sdo_response_command(),
            any::<u16>(),
            any::<u8>()
        )
            .prop_map(|(command, index, sub)| SdoResponse::Unsupported {
                command,
                index,
                sub
            }),
    ]
}

fn rx_pdo() -> impl Strategy<Value = RxPdo> {
    prop_oneof![
        any::<u16>().prop_map(|controlword| RxPdo::Controlword { controlword }),
        (any::<i32>(), any::<i32>()).prop_map(|(ud_mv, uq_mv)| RxPdo::Voltage { ud_mv, uq_mv }),
        (any::<i16>(), any::<i8>()).prop_map(|(target_torque_permille, mode)| {
            RxPdo::TorqueMode {
                target_torque_permille,
                mode,
            }
        }),
        any::<i32>().prop_map(|target_position_counts| RxPdo::TargetPosition {
            target_position_counts
        }),
    ]
}

fn tx_pdo() -> impl Strategy<Value = TxPdo> {
    prop_oneof![
        (any::<u16>(), any::<i32>()).prop_map(|(statusword, position_counts)| {
            TxPdo::StatusPosition {
                statusword,
                position_counts,
            }
        }),
        (any::<i32>(), any::<i16>(), any::<i16>()).prop_map(|(v, d, q)| TxPdo::VelocityCurrent {
            velocity_counts_per_s: v,
            current_d_permille: d,
            current_q_permille: q,
        }),
        (any::<i8>(), any::<u16>()).prop_map(|(mode_display, error_code)| TxPdo::ModeError {
            mode_display,
            error_code
        }),
    ]
}

fn message() -> impl Strategy<Value = Message> {
    prop_oneof![
        (nmt_command(), proptest::option::of(node_id())).prop_map(|(command, target)| {
            Message::Nmt {
                command,
                target: target.map_or(NmtTarget::All, NmtTarget::Node),
            }
        }),
        proptest::option::of(1u8..=240).prop_map(|counter| Message::Sync { counter }),
        (node_id(), any::<u16>(), any::<u8>(), any::<[u8; 5]>()).prop_map(
            |(node, error_code, error_register, manufacturer)| Message::Emcy {
                node,
                emcy: Emergency {
                    error_code,
                    error_register,
                    manufacturer
                }
            }
        ),
        (node_id(), nmt_state()).prop_map(|(node, state)| Message::Heartbeat { node, state }),
        (node_id(), sdo_request())
            .prop_map(|(node, request)| Message::SdoRequest { node, request }),
        (node_id(), sdo_response())
            .prop_map(|(node, response)| Message::SdoResponse { node, response }),
        (node_id(), rx_pdo()).prop_map(|(node, pdo)| Message::Rpdo { node, pdo }),
        (node_id(), tx_pdo()).prop_map(|(node, pdo)| Message::Tpdo { node, pdo }),
    ]
}

fn any_frame() -> impl Strategy<Value = CanFrame> {
    (0u16..=0x7FF, proptest::collection::vec(any::<u8>(), 0..=8))
        .prop_map(|(id, data)| CanFrame::new(id, &data).unwrap())
}

/// A drive already operational and enabled, so arbitrary frames reach every handler.
fn enabled_drive() -> DriveNode {
    let node = NodeId::new(1).unwrap();
    let mut drive = DriveNode::new(DriveConfig::new(node), 0);
    drive.poll(0, &mut |_| {});
    let start = Message::Nmt {
        command: NmtCommand::Start,
        target: NmtTarget::All,
    };
    drive.on_frame(&start.encode(), 0).unwrap();
    for controlword in [0x06, 0x07, 0x0F] {
        let rpdo = Message::Rpdo {
            node,
            pdo: RxPdo::Controlword { controlword },
        };
        drive.on_frame(&rpdo.encode(), 0).unwrap();
    }
    drive
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(2_000))]

    #[test]
    fn every_valid_message_round_trips(message in message()) {
        let frame = message.encode();
        prop_assert!(frame.id() <= 0x7FF && frame.dlc() <= 8);
        prop_assert_eq!(Message::decode(&frame), Ok(message));
    }

    #[test]
    fn decoding_any_frame_never_panics_and_what_decodes_re_encodes(frame in any_frame()) {
        match Message::decode(&frame) {
            Ok(message) => prop_assert_eq!(Message::decode(&message.encode()), Ok(message)),
            Err(err) => {
                prop_assert_eq!((err.cob_id, err.dlc), (frame.id(), frame.dlc()));
                prop_assert!(!err.to_string().is_empty());
            }
        }
    }

    #[test]
    fn drive_and_master_survive_any_frame_sequence(
        frames in proptest::collection::vec(any_frame(), 1..64),
        step_ns in 0u64..5_000_000,
    ) {
        let mut drive = enabled_drive();
        let mut master = Master::new(MasterConfig::new(&[NodeId::new(1).unwrap()]).unwrap());
        let mut now_ns = 0;
        let mut n_errors = 0u64;
        for frame in &frames {
            now_ns += step_ns;
            n_errors += u64::from(drive.on_frame(frame, now_ns).is_err());
            let _ = master.on_frame(frame, now_ns);
            drive.poll(now_ns, &mut |out| {
                let _ = master.on_frame(&out, now_ns);
            });
            master.begin_cycle(now_ns, &mut |_| {});
            master.send_commands(&mut |_| {});
        }
        prop_assert_eq!(drive.counters().total(), n_errors);
    }

    #[test]
    fn log_lines_round_trip(
        frame in any_frame(),
        micros in 0u64..=9_999_999_999_999_999,
        iface in "[a-z][a-z0-9]{0,14}",
    ) {
        let timestamp_ns = micros * 1_000;
        let mut line = Vec::new();
        write_line(&mut line, timestamp_ns, &iface, &frame).unwrap();
        let text = String::from_utf8(line).unwrap();
        let record = parse_line(text.trim_end()).unwrap();
        prop_assert_eq!(record.timestamp_ns, timestamp_ns);
        prop_assert_eq!(record.iface, iface.as_str());
        prop_assert_eq!(record.frame, frame);
    }

    #[test]
    fn parsing_any_text_never_panics(line in "\\PC{0,64}", tail in "[0-9A-Fa-f#R_.() ]{0,40}") {
        let _ = parse_line(&line);
        let _ = parse_line(&format!("(1.5) can0 {tail}"));
    }

    #[test]
    fn exact_frame_length_lies_between_no_stuffing_and_worst_case(frame in any_frame()) {
        let exact = frame_bits(&frame, Stuffing::Exact);
        prop_assert!(frame_bits(&frame, Stuffing::None) <= exact);
        prop_assert!(exact <= frame_bits(&frame, Stuffing::WorstCase));
    }
}
