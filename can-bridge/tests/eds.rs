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
    let body_of = |section: &str| -> &str {
        let start = text
            .find(section)
            .unwrap_or_else(|| panic!("{section} missing"));
        let body = &text[start..];
        &body[..body[1..].find("\n[").map_or(body.len(), |end| end + 1)]
    };
    for entry in od.entries() {
        // A record (ObjectType 0x9, also with sub-index 0 alone) has a section per sub-index.
        let object = format!("[{:04X}]", entry.index);
        let section = if body_of(&object).contains("ObjectType=0x9") {
            format!("[{:04X}sub{:X}]", entry.index, entry.sub)
        } else {
            assert_eq!(entry.sub, 0, "{object} is a VAR with sub-indices");
            object
        };
        let body = body_of(&section);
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
