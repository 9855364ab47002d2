//! The object dictionary of the simulated drive: entries, access rights, SDO checks.
//!
//! The entries are a table (`od/table.rs`: one row per entry, the PDO parameter objects
//! per group), built once per node (it is the only allocation of a node); every access
//! afterwards is a binary search over the sorted entries. SDO downloads are checked for
//! access, size and range, and refused with the CiA 301 abort code. The same entries
//! generate `can-bridge/drive.eds` ([`crate::eds`], [`ObjectDictionary::write_eds`]); a test
//! keeps the checked-in file equal to it.
//!
//! ```
//! use can_bridge::frame::{AbortCode, NodeId};
//! use can_bridge::od::{DeviceParams, ObjectDictionary};
//! let mut od = ObjectDictionary::new(&DeviceParams::new(NodeId::new(2).unwrap()));
//! assert_eq!(od.read(0x1000, 0), Ok((0x0002_0192, 4)));
//! assert_eq!(od.write(0x6041, 0, &[0, 0, 0, 0], Some(2)), Err(AbortCode::READ_ONLY));
//! assert_eq!(od.write(0x1017, 0, &[0xE8, 0x03, 0, 0], Some(4)), Err(AbortCode::LENGTH_TOO_HIGH));
//! ```

use crate::cia402::QuickStopOption;
use crate::frame::{AbortCode, NodeId};
use crate::units::Scaling;

mod table;

pub(crate) use table::{object_kind, object_name, ObjectKind};

/// Object indices the drive code refers to.
pub mod index {
    /// Device type.
    pub const DEVICE_TYPE: u16 = 0x1000;
    /// Error register.
    pub const ERROR_REGISTER: u16 = 0x1001;
    /// Consumer heartbeat time (sub 1: master node id << 16 | time in ms).
    pub const CONSUMER_HEARTBEAT: u16 = 0x1016;
    /// Producer heartbeat time \[ms\].
    pub const PRODUCER_HEARTBEAT: u16 = 0x1017;
    /// Identity object.
    pub const IDENTITY: u16 = 0x1018;
    /// Direct voltage command (sub 1 ud, sub 2 uq) \[mV\], manufacturer-specific.
    pub const VOLTAGE_COMMAND: u16 = 0x2000;
    /// Current actual (sub 1 d, sub 2 q) [‰ of rated current], manufacturer-specific.
    pub const CURRENT_ACTUAL_DQ: u16 = 0x2001;
    /// Simulated fault, manufacturer-specific: writing a non-zero EMCY code raises an
    /// external fault with that code (fault injection for tests); reads 0.
    pub const SIMULATED_FAULT: u16 = 0x2002;
    /// Position encoder resolution [counts/m], manufacturer-specific.
    pub const COUNTS_PER_METRE: u16 = 0x2010;
    /// Error code (CiA 402).
    pub const ERROR_CODE: u16 = 0x603F;
    /// Controlword.
    pub const CONTROLWORD: u16 = 0x6040;
    /// Statusword.
    pub const STATUSWORD: u16 = 0x6041;
    /// Quick stop option code.
    pub const QUICK_STOP_OPTION: u16 = 0x605A;
    /// Modes of operation.
    pub const MODES_OF_OPERATION: u16 = 0x6060;
    /// Modes of operation display.
    pub const MODES_OF_OPERATION_DISPLAY: u16 = 0x6061;
    /// Position actual value \[counts\].
    pub const POSITION_ACTUAL: u16 = 0x6064;
    /// Velocity actual value [counts/s].
    pub const VELOCITY_ACTUAL: u16 = 0x606C;
    /// Target position \[counts\] (carries the controller's reference; the direct
    /// voltage mode does not use it).
    pub const TARGET_POSITION: u16 = 0x607A;
    /// Target torque [‰ of rated torque].
    pub const TARGET_TORQUE: u16 = 0x6071;
    /// Motor rated current \[mA\].
    pub const MOTOR_RATED_CURRENT: u16 = 0x6075;
    /// Motor rated torque (force for a linear motor) \[mN\].
    pub const MOTOR_RATED_TORQUE: u16 = 0x6076;
    /// Supported drive modes.
    pub const SUPPORTED_DRIVE_MODES: u16 = 0x6502;
}

/// The only mode of operation the simulated drive runs: manufacturer-specific "direct
/// voltage" (ud, uq from 0x2000 go straight to the motor model).
pub const MODE_DIRECT_VOLTAGE: i8 = -1;

/// Fixed RPDO1..4 mapping entries (0x1600..0x1603), `index << 16 | sub << 8 | bits`.
pub const RPDO_MAPPING: [&[u32]; 4] = [
    &[0x6040_0010],
    &[0x2000_0120, 0x2000_0220],
    &[0x6071_0010, 0x6060_0008],
    &[0x607A_0020],
];
/// Fixed TPDO1..4 mapping entries (0x1A00..0x1A03).
pub const TPDO_MAPPING: [&[u32]; 4] = [
    &[0x6041_0010, 0x6064_0020],
    &[0x606C_0020, 0x2001_0110, 0x2001_0210],
    &[0x6061_0008, 0x603F_0010],
    &[],
];
/// RPDO transmission types: 255, applied on reception.
pub const RPDO_TRANSMISSION_TYPE: [u8; 4] = [255, 255, 255, 255];
/// TPDO transmission types: 1 = every SYNC; 0 = at a SYNC when the content changed.
pub const TPDO_TRANSMISSION_TYPE: [u8; 4] = [1, 1, 0, 1];
/// COB-ID bit 31: the PDO does not exist / is not valid.
pub const PDO_INVALID: u32 = 0x8000_0000;
/// TPDO COB-ID bit 30: no RTR allowed on this PDO.
pub const PDO_NO_RTR: u32 = 0x4000_0000;

/// CANopen basic data types used by the dictionary (CiA 301 table 44).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum DataType {
    /// INTEGER8.
    I8,
    /// INTEGER16.
    I16,
    /// INTEGER32.
    I32,
    /// UNSIGNED8.
    U8,
    /// UNSIGNED16.
    U16,
    /// UNSIGNED32.
    U32,
}

impl DataType {
    /// Size in bytes.
    pub const fn size(self) -> u8 {
        match self {
            Self::I8 | Self::U8 => 1,
            Self::I16 | Self::U16 => 2,
            Self::I32 | Self::U32 => 4,
        }
    }

    /// CiA 306 data type index.
    pub const fn eds_code(self) -> u16 {
        match self {
            Self::I8 => 0x0002,
            Self::I16 => 0x0003,
            Self::I32 => 0x0004,
            Self::U8 => 0x0005,
            Self::U16 => 0x0006,
            Self::U32 => 0x0007,
        }
    }

    /// Interprets the low `size()` bytes of `raw` as a value of this type.
    pub const fn to_value(self, raw: u32) -> i64 {
        match self {
            Self::I8 => raw as u8 as i8 as i64,
            Self::I16 => raw as u16 as i16 as i64,
            Self::I32 => raw as i32 as i64,
            Self::U8 => (raw & 0xFF) as i64,
            Self::U16 => (raw & 0xFFFF) as i64,
            Self::U32 => raw as i64,
        }
    }

    /// The raw (little-endian, zero-extended) form of `value`, truncated to the type.
    pub const fn to_raw(self, value: i64) -> u32 {
        match self {
            Self::I8 | Self::U8 => (value as u32) & 0xFF,
            Self::I16 | Self::U16 => (value as u32) & 0xFFFF,
            Self::I32 | Self::U32 => value as u32,
        }
    }

    /// Full range of the type.
    pub const fn range(self) -> (i64, i64) {
        match self {
            Self::I8 => (i8::MIN as i64, i8::MAX as i64),
            Self::I16 => (i16::MIN as i64, i16::MAX as i64),
            Self::I32 => (i32::MIN as i64, i32::MAX as i64),
            Self::U8 => (0, u8::MAX as i64),
            Self::U16 => (0, u16::MAX as i64),
            Self::U32 => (0, u32::MAX as i64),
        }
    }
}

/// SDO access right of an entry.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Access {
    /// Read only; the drive updates it.
    ReadOnly,
    /// Read and write.
    ReadWrite,
    /// Constant.
    Const,
}

impl Access {
    /// CiA 306 `AccessType` value.
    pub const fn eds_name(self) -> &'static str {
        match self {
            Self::ReadOnly => "ro",
            Self::ReadWrite => "rw",
            Self::Const => "const",
        }
    }
}

/// One sub-index of the dictionary.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Entry {
    /// Object index.
    pub index: u16,
    /// Sub-index.
    pub sub: u8,
    /// Parameter name (of the sub-index).
    pub name: &'static str,
    /// Data type.
    pub data_type: DataType,
    /// SDO access.
    pub access: Access,
    /// Whether the entry may be mapped into a PDO.
    pub pdo_mappable: bool,
    /// Value after reset (raw).
    pub default_raw: u32,
    /// `Some(base)`: the default is `base + node id` (EDS writes `$NODEID+base`).
    pub node_relative: Option<u32>,
    /// Smallest value a download may write.
    pub min: i64,
    /// Largest value a download may write.
    pub max: i64,
    /// If set, the only values a download may write.
    pub allowed: Option<&'static [i64]>,
    value_raw: u32,
}

/// Device parameters that shape the dictionary's defaults and limits.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DeviceParams {
    /// Node id.
    pub node_id: NodeId,
    /// Producer heartbeat time 0x1017 after reset \[ms\]; 0 = no heartbeat.
    pub producer_heartbeat_ms: u16,
    /// Consumer heartbeat 0x1016:1 after reset: the master's node id and timeout \[ms\];
    /// `None` = not monitored.
    pub consumer_heartbeat: Option<(NodeId, u16)>,
    /// Process data scaling.
    pub scaling: Scaling,
    /// Largest |ud|, |uq| accepted \[mV\] (the simulated DC bus voltage).
    pub max_voltage_mv: i32,
    /// Largest |target torque| accepted [‰].
    pub max_torque_permille: i16,
    /// Identity serial number 0x1018:4.
    pub serial_number: u32,
    /// Quick stop option code 0x605A after reset.
    pub quick_stop_option: QuickStopOption,
}

impl DeviceParams {
    /// Defaults for node `node_id`: heartbeat every 100 ms, master 127 monitored with a
    /// 300 ms timeout, 300 V DC bus.
    pub const fn new(node_id: NodeId) -> Self {
        Self {
            node_id,
            producer_heartbeat_ms: 100,
            consumer_heartbeat: Some((NodeId::MASTER_DEFAULT, 300)),
            scaling: Scaling {
                counts_per_m: 10_000_000,
                rated_current_ma: 10_000,
                rated_force_mn: 100_000,
            },
            max_voltage_mv: 300_000,
            max_torque_permille: 3_000,
            serial_number: 0,
            quick_stop_option: QuickStopOption::StopThenDisable,
        }
    }
}

/// Consumer heartbeat entry value: `node << 16 | time_ms`.
pub const fn consumer_heartbeat_raw(consumer: Option<(NodeId, u16)>) -> u32 {
    match consumer {
        Some((node, time_ms)) => (node.get() as u32) << 16 | time_ms as u32,
        None => 0,
    }
}

/// The object dictionary of one simulated drive.
#[derive(Debug, Clone)]
pub struct ObjectDictionary {
    entries: Vec<Entry>,
    node_id: NodeId,
}

impl ObjectDictionary {
    /// Builds the dictionary for a device from the table in `od/table.rs`.
    pub fn new(params: &DeviceParams) -> Self {
        let mut entries = table::entries(params);
        entries.sort_by_key(|e| (e.index, e.sub));
        Self {
            entries,
            node_id: params.node_id,
        }
    }

    /// The node this dictionary belongs to.
    pub fn node_id(&self) -> NodeId {
        self.node_id
    }

    /// All entries, sorted by (index, sub).
    pub fn entries(&self) -> &[Entry] {
        &self.entries
    }

    fn find(&self, index: u16, sub: u8) -> Result<usize, AbortCode> {
        match self
            .entries
            .binary_search_by_key(&(index, sub), |e| (e.index, e.sub))
        {
            Ok(pos) => Ok(pos),
            Err(pos) => {
                let index_exists = self.entries.get(pos).is_some_and(|e| e.index == index)
                    || pos
                        .checked_sub(1)
                        .and_then(|p| self.entries.get(p))
                        .is_some_and(|e| e.index == index);
                Err(if index_exists {
                    AbortCode::NO_SUB_INDEX
                } else {
                    AbortCode::NO_OBJECT
                })
            }
        }
    }

    /// The entry at (index, sub), if any.
    pub fn entry(&self, index: u16, sub: u8) -> Option<&Entry> {
        self.find(index, sub).ok().map(|pos| &self.entries[pos])
    }

    /// SDO upload: the raw value and its size in bytes.
    pub fn read(&self, index: u16, sub: u8) -> Result<(u32, u8), AbortCode> {
        let entry = &self.entries[self.find(index, sub)?];
        Ok((entry.value_raw, entry.data_type.size()))
    }

    /// Checks that `value` may be written to (index, sub) without writing it; the codes
    /// are those of an SDO download.
    pub fn check_value(&self, index: u16, sub: u8, value: i64) -> Result<(), AbortCode> {
        let entry = &self.entries[self.find(index, sub)?];
        check_entry_value(entry, value)
    }

    /// SDO download: checks access, size and range, then stores. Returns the new value.
    pub fn write(
        &mut self,
        index: u16,
        sub: u8,
        data: &[u8; 4],
        size: Option<u8>,
    ) -> Result<i64, AbortCode> {
        let pos = self.find(index, sub)?;
        let entry = &self.entries[pos];
        if entry.access != Access::ReadWrite {
            return Err(AbortCode::READ_ONLY);
        }
        let expected = entry.data_type.size();
        if let Some(size) = size {
            if size > expected {
                return Err(AbortCode::LENGTH_TOO_HIGH);
            }
            if size < expected {
                return Err(AbortCode::LENGTH_TOO_LOW);
            }
        }
        let raw = u32::from_le_bytes(*data);
        let value = entry.data_type.to_value(raw);
        check_entry_value(entry, value)?;
        let raw = entry.data_type.to_raw(value);
        self.entries[pos].value_raw = raw;
        Ok(value)
    }

    /// The value at (index, sub), interpreted by its type; `None` if there is no entry.
    pub fn get(&self, index: u16, sub: u8) -> Option<i64> {
        self.entry(index, sub)
            .map(|e| e.data_type.to_value(e.value_raw))
    }

    /// Sets a value from the device side (no access or range check; truncated to the
    /// type). Returns `false` if there is no such entry.
    pub fn set(&mut self, index: u16, sub: u8, value: i64) -> bool {
        match self.find(index, sub) {
            Ok(pos) => {
                let entry = &mut self.entries[pos];
                entry.value_raw = entry.data_type.to_raw(value);
                true
            }
            Err(_) => false,
        }
    }

    /// Restores the communication profile area 0x1000..=0x1FFF (NMT reset communication).
    pub fn reset_communication(&mut self) {
        for entry in &mut self.entries {
            if (0x1000..=0x1FFF).contains(&entry.index) {
                entry.value_raw = entry.default_raw;
            }
        }
    }

    /// Restores every entry (NMT reset node).
    pub fn reset_all(&mut self) {
        for entry in &mut self.entries {
            entry.value_raw = entry.default_raw;
        }
    }
}

fn check_entry_value(entry: &Entry, value: i64) -> Result<(), AbortCode> {
    if let Some(allowed) = entry.allowed {
        return if allowed.contains(&value) {
            Ok(())
        } else {
            Err(AbortCode::INVALID_VALUE)
        };
    }
    if value > entry.max {
        Err(AbortCode::VALUE_TOO_HIGH)
    } else if value < entry.min {
        Err(AbortCode::VALUE_TOO_LOW)
    } else {
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn od() -> ObjectDictionary {
        ObjectDictionary::new(&DeviceParams::new(NodeId::new(4).unwrap()))
    }

    #[test]
    fn sdo_access_size_and_range_errors_use_cia301_abort_codes() {
        let mut od = od();
        type Case = (u16, u8, [u8; 4], Option<u8>, AbortCode);
        let cases: [Case; 8] = [
            (0x6041, 0, [0; 4], Some(2), AbortCode::READ_ONLY),
            (0x1000, 0, [0; 4], Some(4), AbortCode::READ_ONLY),
            (0x1234, 0, [0; 4], Some(1), AbortCode::NO_OBJECT),
            (0x1018, 9, [0; 4], Some(4), AbortCode::NO_SUB_INDEX),
            (0x6040, 0, [0; 4], Some(4), AbortCode::LENGTH_TOO_HIGH),
            (0x2000, 1, [0; 4], Some(2), AbortCode::LENGTH_TOO_LOW),
            (0x6060, 0, [10, 0, 0, 0], Some(1), AbortCode::INVALID_VALUE),
            (
                0x2000,
                1,
                (-300_001i32).to_le_bytes(),
                Some(4),
                AbortCode::VALUE_TOO_LOW,
            ),
        ];
        for (index, sub, data, size, code) in cases {
            assert_eq!(
                od.write(index, sub, &data, size),
                Err(code),
                "{index:#06x}:{sub}"
            );
        }
        assert_eq!(
            od.write(0x2000, 2, &300_000i32.to_le_bytes(), Some(4)),
            Ok(300_000)
        );
        assert_eq!(od.get(0x2000, 2), Some(300_000));
        // Size not indicated: the object's own size is used.
        assert_eq!(od.write(0x1017, 0, &[0xF4, 0x01, 0, 0], None), Ok(500));
    }

    #[test]
    fn node_relative_cob_ids_and_resets() {
        let mut od = od();
        assert_eq!(od.get(0x1400, 1), Some(0x204));
        assert_eq!(od.get(0x1800, 1), Some(0x4000_0184));
        assert_eq!(od.get(0x1403, 1), Some(0x504));
        assert_eq!(od.get(0x1803, 1), Some(0xC000_0484));
        od.write(0x1017, 0, &[1, 0, 0, 0], Some(2)).unwrap();
        od.write(0x6040, 0, &[6, 0, 0, 0], Some(2)).unwrap();
        od.reset_communication();
        assert_eq!(od.get(0x1017, 0), Some(100));
        assert_eq!(od.get(0x6040, 0), Some(6));
        od.reset_all();
        assert_eq!(od.get(0x6040, 0), Some(0));
    }

    #[test]
    fn pdo_mapping_lengths_fit_in_a_frame_and_name_existing_mappable_objects() {
        let od = od();
        for mapping in RPDO_MAPPING.iter().chain(TPDO_MAPPING.iter()) {
            let bits: u32 = mapping.iter().map(|m| m & 0xFF).sum();
            assert!(bits <= 64);
            for raw in mapping.iter() {
                let (index, sub) = ((raw >> 16) as u16, ((raw >> 8) & 0xFF) as u8);
                let entry = od.entry(index, sub).expect("mapped object exists");
                assert!(entry.pdo_mappable, "{index:#06x}:{sub}");
                assert_eq!(u32::from(entry.data_type.size()) * 8, raw & 0xFF);
            }
        }
    }
}
