//! Prints the simulated drive's EDS: `cargo run -p can-bridge --example write_eds > can-bridge/drive.eds`.

use can_bridge::frame::NodeId;
use can_bridge::od::{DeviceParams, ObjectDictionary};

fn main() {
    let od = ObjectDictionary::new(&DeviceParams::new(NodeId::MASTER_DEFAULT));
    let mut text = String::new();
    if od.write_eds(&mut text).is_ok() {
        print!("{text}");
    }
}
