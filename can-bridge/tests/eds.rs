//! The checked-in `drive.eds` is exactly what the object dictionary generates.

use can_bridge::frame::NodeId;
use can_bridge::od::{DeviceParams, ObjectDictionary};

fn generated() -> String {
    // The node id does not matter: node-relative defaults are written as $NODEID+base.
    let od = ObjectDictionary::new(&DeviceParams::new(NodeId::MASTER_DEFAULT));
    let mut text = String::new();
    od.write_eds(&mut text).unwrap();
    text
}

#[test]
fn checked_in_eds_matches_the_object_dictionary() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/drive.eds");
    let on_disk = std::fs::read_to_string(path).unwrap_or_default();
    assert!(
        on_disk == generated(),
        "{path} is out of date; regenerate it with \
         `cargo run -p can-bridge --example write_eds > can-bridge/drive.eds`"
    );
}

#[test]
fn eds_describes_every_entry_with_type_access_and_default() {
    let od = ObjectDictionary::new(&DeviceParams::new(NodeId::new(5).unwrap()));
    let text = generated();
    for entry in od.entries() {
        let single = od
            .entries()
            .iter()
            .filter(|e| e.index == entry.index)
            .count()
            == 1;
        let section = if single && entry.sub == 0 {
            format!("[{:04X}]", entry.index)
        } else {
            format!("[{:04X}sub{:X}]", entry.index, entry.sub)
        };
        let start = text
            .find(&section)
            .unwrap_or_else(|| panic!("{section} missing"));
        let body = &text[start..];
        let body = &body[..body[1..].find("\n[").map_or(body.len(), |end| end + 1)];
        assert!(
            body.contains(&format!("DataType=0x{:04X}", entry.data_type.eds_code())),
            "{section}"
        );
        assert!(
            body.contains(&format!("AccessType={}", entry.access.eds_name())),
            "{section}"
        );
        assert!(body.contains("DefaultValue="), "{section}");
    }
    assert!(
        text.contains("DefaultValue=$NODEID+0x180")
            || text.contains("DefaultValue=$NODEID+0x40000180")
    );
}
