//! Pins what goes on the bus and into the drive: one golden frame per message kind, a hash
//! of how every COB-ID with many payloads decodes (messages and errors alike) and
//! re-encodes, and a hash of every object dictionary entry.
//!
//! The property tests prove that encode and decode agree with each other; these prove that
//! both still agree with what the bus carried before (`docs/can.md`), so a change that moved
//! a field in both directions at once would still fail here. `drive.eds` is pinned by
//! `tests/eds.rs`.

use can_bridge::frame::{
    AbortCode, CanFrame, Emergency, FrameErrorKind, Message, NmtCommand, NmtState, NmtTarget,
    NodeId, RxPdo, SdoRequest, SdoResponse, TxPdo,
};

fn node(raw: u8) -> NodeId {
    NodeId::new(raw).unwrap()
}

#[test]
fn every_message_kind_encodes_to_its_documented_frame() {
    let n = node(0x12);
    let (index, sub) = (0x2001, 2);
    let golden: Vec<(Message, &str)> = vec![
        (
            Message::Nmt {
                command: NmtCommand::ResetCommunication,
                target: NmtTarget::Node(n),
            },
            "000#8212",
        ),
        (
            Message::Nmt {
                command: NmtCommand::Start,
                target: NmtTarget::All,
            },
            "000#0100",
        ),
        (Message::Sync { counter: None }, "080#"),
        (Message::Sync { counter: Some(240) }, "080#F0"),
        (
            Message::Emcy {
                node: n,
                emcy: Emergency {
                    error_code: 0x8130,
                    error_register: 0x11,
                    manufacturer: [1, 2, 3, 4, 5],
                },
            },
            "092#3081110102030405",
        ),
        (
            Message::Heartbeat {
                node: n,
                state: NmtState::PreOperational,
            },
            "712#7F",
        ),
        (
            Message::SdoRequest {
                node: n,
                request: SdoRequest::Download {
                    index,
                    sub,
                    data: [0xAA, 0xBB, 0xCC, 0xDD],
                    size: Some(3),
                },
            },
            "612#27012002AABBCCDD",
        ),
        (
            Message::SdoRequest {
                node: n,
                request: SdoRequest::Download {
                    index,
                    sub,
                    data: [1, 2, 3, 4],
                    size: None,
                },
            },
            "612#2201200201020304",
        ),
        (
            Message::SdoRequest {
                node: n,
                request: SdoRequest::Upload { index, sub },
            },
            "612#4001200200000000",
        ),
        (
            Message::SdoRequest {
                node: n,
                request: SdoRequest::Abort {
                    index,
                    sub,
                    code: AbortCode::NO_OBJECT,
                },
            },
            "612#8001200200000206",
        ),
        (
            Message::SdoRequest {
                node: n,
                request: SdoRequest::Unsupported {
                    command: 0xA4,
                    index,
                    sub,
                },
            },
            "612#A401200200000000",
        ),
        (
            Message::SdoResponse {
                node: n,
                response: SdoResponse::DownloadAck { index, sub },
            },
            "592#6001200200000000",
        ),
        (
            Message::SdoResponse {
                node: n,
                response: SdoResponse::Upload {
                    index,
                    sub,
                    data: [0x34, 0x12, 0, 0],
                    size: 2,
                },
            },
            "592#4B01200234120000",
        ),
        (
            Message::SdoResponse {
                node: n,
                response: SdoResponse::Abort {
                    index,
                    sub,
                    code: AbortCode::READ_ONLY,
                },
            },
            "592#8001200202000106",
        ),
        (
            Message::SdoResponse {
                node: n,
                response: SdoResponse::Unsupported {
                    command: 0x00,
                    index,
                    sub,
                },
            },
            "592#0001200200000000",
        ),
        (
            Message::Rpdo {
                node: n,
                pdo: RxPdo::Controlword {
                    controlword: 0x000F,
                },
            },
            "212#0F00",
        ),
        (
            Message::Rpdo {
                node: n,
                pdo: RxPdo::Voltage {
                    ud_mv: -2,
                    uq_mv: 0x0102_0304,
                },
            },
            "312#FEFFFFFF04030201",
        ),
        (
            Message::Rpdo {
                node: n,
                pdo: RxPdo::TorqueMode {
                    target_torque_permille: -1000,
                    mode: -1,
                },
            },
            "412#18FCFF",
        ),
        (
            Message::Rpdo {
                node: n,
                pdo: RxPdo::TargetPosition {
                    target_position_counts: 0x1122_3344,
                },
            },
            "512#44332211",
        ),
        (
            Message::Tpdo {
                node: n,
                pdo: TxPdo::StatusPosition {
                    statusword: 0x0637,
                    position_counts: -3,
                },
            },
            "192#3706FDFFFFFF",
        ),
        (
            Message::Tpdo {
                node: n,
                pdo: TxPdo::VelocityCurrent {
                    velocity_counts_per_s: 0x0A0B_0C0D,
                    current_d_permille: -7,
                    current_q_permille: 0x0123,
                },
            },
            "292#0D0C0B0AF9FF2301",
        ),
        (
            Message::Tpdo {
                node: n,
                pdo: TxPdo::ModeError {
                    mode_display: -1,
                    error_code: 0x8700,
                },
            },
            "392#FF0087",
        ),
    ];
    for (message, frame) in golden {
        assert_eq!(message.encode().to_string(), frame, "{message:?}");
        let parsed = parse(frame);
        assert_eq!(Message::decode(&parsed), Ok(message), "{frame}");
    }
}

/// `123#0A0B` to a frame.
fn parse(text: &str) -> CanFrame {
    let (id, data) = text.split_once('#').unwrap();
    let bytes: Vec<u8> = (0..data.len())
        .step_by(2)
        .map(|at| u8::from_str_radix(&data[at..at + 2], 16).unwrap())
        .collect();
    CanFrame::new(u16::from_str_radix(id, 16).unwrap(), &bytes).unwrap()
}

#[test]
fn each_rejection_names_its_reason() {
    let wrong_dlc = |object, min, max| FrameErrorKind::WrongDlc { object, min, max };
    let out_of_range = |field, value| FrameErrorKind::OutOfRange { field, value };
    let cases = [
        ("000#01", wrong_dlc("NMT", 2, 2)),
        ("000#0300", out_of_range("NMT command specifier", 3)),
        ("000#0380", out_of_range("NMT command specifier", 3)),
        ("000#0180", out_of_range("NMT node id", 0x80)),
        ("080#0102", wrong_dlc("SYNC", 0, 1)),
        ("080#F1", out_of_range("SYNC counter", 241)),
        ("080#00", out_of_range("SYNC counter", 0)),
        ("081#00", wrong_dlc("EMCY", 8, 8)),
        ("100#", FrameErrorKind::UnknownCobId),
        ("005#0000", FrameErrorKind::UnknownCobId),
        ("180#000000000000", FrameErrorKind::UnknownCobId),
        ("680#0000000000000000", FrameErrorKind::UnknownCobId),
        ("7FF#05", FrameErrorKind::UnknownCobId),
        ("481#", FrameErrorKind::NotMapped { object: "TPDO4" }),
        ("480#", FrameErrorKind::UnknownCobId),
        ("181#00", wrong_dlc("TPDO1", 6, 6)),
        ("281#00", wrong_dlc("TPDO2", 8, 8)),
        ("381#00", wrong_dlc("TPDO3", 3, 3)),
        ("201#00", wrong_dlc("RPDO1", 2, 2)),
        ("301#00", wrong_dlc("RPDO2", 8, 8)),
        ("401#00", wrong_dlc("RPDO3", 3, 3)),
        ("501#00", wrong_dlc("RPDO4", 4, 4)),
        ("581#00", wrong_dlc("SDO response", 8, 8)),
        ("601#00", wrong_dlc("SDO request", 8, 8)),
        ("701#", wrong_dlc("heartbeat", 1, 1)),
        ("701#06", out_of_range("heartbeat NMT state", 6)),
    ];
    for (frame, kind) in cases {
        let parsed = parse(frame);
        let err = Message::decode(&parsed).unwrap_err();
        assert_eq!(err.kind, kind, "{frame}");
        assert_eq!(
            (err.cob_id, err.dlc),
            (parsed.id(), parsed.dlc()),
            "{frame}"
        );
    }
}

/// FNV-1a, to pin a long sequence of outcomes in one number.
fn fnv(hash: &mut u64, bytes: &[u8]) {
    for byte in bytes {
        *hash ^= u64::from(*byte);
        *hash = hash.wrapping_mul(0x0000_0100_0000_01b3);
    }
}

#[test]
fn how_every_cob_id_decodes_and_re_encodes_is_unchanged() {
    let mut hash = 0xcbf2_9ce4_8422_2325;
    let mut seed = 0x9E37_79B9_7F4A_7C15_u64;
    let mut n_decoded = 0;
    for id in 0..=0x7FF_u16 {
        for dlc in 0..=8 {
            for pattern_idx in 0..4 {
                let mut data = [0u8; 8];
                for byte in &mut data {
                    // xorshift: deterministic bytes, with the all-zero pattern first.
                    seed ^= seed << 13;
                    seed ^= seed >> 7;
                    seed ^= seed << 17;
                    *byte = if pattern_idx == 0 { 0 } else { seed as u8 };
                }
                let frame = CanFrame::new(id, &data[..dlc]).unwrap();
                let decoded = Message::decode(&frame);
                fnv(&mut hash, format!("{frame} {decoded:?}\n").as_bytes());
                if let Ok(message) = decoded {
                    n_decoded += 1;
                    fnv(&mut hash, message.encode().to_string().as_bytes());
                }
            }
        }
    }
    assert_eq!(n_decoded, 5223, "hash {hash:#018x}");
    assert_eq!(
        hash, 0x8b8e_92a8_259d_2666,
        "decoding changed: hash now {hash:#018x}"
    );
}

/// Every entry of the dictionary (type, access, mapping, default, limits, allowed values,
/// node-relative base and present value) for the default device and one with every
/// parameter changed; the EDS does not show all of it (allowed sets, the present values).
#[test]
fn object_dictionary_entries_are_unchanged() {
    use can_bridge::cia402::QuickStopOption;
    use can_bridge::od::{DeviceParams, ObjectDictionary};
    let mut changed = DeviceParams::new(node(0x33));
    changed.producer_heartbeat_ms = 250;
    changed.consumer_heartbeat = None;
    changed.scaling.counts_per_m = 1_000_000;
    changed.scaling.rated_current_ma = 4_000;
    changed.scaling.rated_force_mn = 77_000;
    changed.max_voltage_mv = 48_000;
    changed.max_torque_permille = 1_500;
    changed.serial_number = 0xDEAD_BEEF;
    changed.quick_stop_option = QuickStopOption::StopAndStay;
    let mut hash = 0xcbf2_9ce4_8422_2325;
    let mut n_entries = 0;
    for params in [DeviceParams::new(node(4)), changed] {
        for entry in ObjectDictionary::new(&params).entries() {
            fnv(&mut hash, format!("{entry:?}\n").as_bytes());
            n_entries += 1;
        }
    }
    assert_eq!(n_entries, 152, "hash {hash:#018x}");
    assert_eq!(
        hash, 0x1df6_1e22_b4a2_3e55,
        "dictionary changed: hash now {hash:#018x}"
    );
}
