//! CANopen CiA 402 drive bus bridge.
