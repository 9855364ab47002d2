//! What independent CANopen stacks found wrong (the vcan suite runs python `canopen` and
//! can-utils against the roles: tests/vm/suite/python.rs, can_utils.rs), each pinned here
//! over the in-memory bus.

mod common;

use std::collections::BTreeMap;

use can_bridge::bus::{EndpointId, LoopbackBus};
use can_bridge::drive::{DriveConfig, DriveNode};
use can_bridge::frame::{Message, NodeId, SdoRequest, SdoResponse};
use common::node;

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
