//! The object dictionary of the simulated drive: entries, access rights, SDO checks, EDS.
//!
//! The dictionary is built once per node (it is the only allocation of a node); every
//! access afterwards is a binary search over a sorted table. SDO downloads are checked for
//! access, size and range, and refused with the CiA 301 abort code. The same table
//! generates `can-bridge/drive.eds` ([`ObjectDictionary::write_eds`]); a test keeps the
//! checked-in file equal to it.
//!
//! ```
//! use can_bridge::frame::{AbortCode, NodeId};
//! use can_bridge::od::{DeviceParams, ObjectDictionary};
//! let mut od = ObjectDictionary::new(&DeviceParams::new(NodeId::new(2).unwrap()));
//! assert_eq!(od.read(0x1000, 0), Ok((0x0002_0192, 4)));
//! assert_eq!(od.write(0x6041, 0, &[0, 0, 0, 0], Some(2)), Err(AbortCode::READ_ONLY));
//! assert_eq!(od.write(0x1017, 0, &[0xE8, 0x03, 0, 0], Some(4)), Err(AbortCode::LENGTH_TOO_HIGH));
//! ```

use core::fmt;

use crate::cia402::QuickStopOption;
use crate::frame::{cob, AbortCode, NodeId};
use crate::units::Scaling;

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

const OBJECT_NAMES: &[(u16, &str)] = &[
    (0x1000, "Device type"),
    (0x1001, "Error register"),
    (0x1016, "Consumer heartbeat time"),
    (0x1017, "Producer heartbeat time"),
    (0x1018, "Identity object"),
    (0x1400, "RPDO1 communication parameter"),
    (0x1401, "RPDO2 communication parameter"),
    (0x1402, "RPDO3 communication parameter"),
    (0x1403, "RPDO4 communication parameter"),
    (0x1600, "RPDO1 mapping parameter"),
    (0x1601, "RPDO2 mapping parameter"),
    (0x1602, "RPDO3 mapping parameter"),
    (0x1603, "RPDO4 mapping parameter"),
    (0x1800, "TPDO1 communication parameter"),
    (0x1801, "TPDO2 communication parameter"),
    (0x1802, "TPDO3 communication parameter"),
    (0x1803, "TPDO4 communication parameter"),
    (0x1A00, "TPDO1 mapping parameter"),
    (0x1A01, "TPDO2 mapping parameter"),
    (0x1A02, "TPDO3 mapping parameter"),
    (0x1A03, "TPDO4 mapping parameter"),
    (0x2000, "Direct voltage command"),
    (0x2001, "Current actual dq"),
    (0x2002, "Simulated fault"),
    (0x2010, "Position encoder resolution"),
    (0x603F, "Error code"),
    (0x6040, "Controlword"),
    (0x6041, "Statusword"),
    (0x605A, "Quick stop option code"),
    (0x6060, "Modes of operation"),
    (0x6061, "Modes of operation display"),
    (0x6064, "Position actual value"),
    (0x606C, "Velocity actual value"),
    (0x607A, "Target position"),
    (0x6071, "Target torque"),
    (0x6075, "Motor rated current"),
    (0x6076, "Motor rated torque"),
    (0x6502, "Supported drive modes"),
];

const QUICK_STOP_CODES: &[i64] = &[2, 6];
const SUPPORTED_MODES: &[i64] = &[MODE_DIRECT_VOLTAGE as i64];

struct Builder {
    entries: Vec<Entry>,
}

impl Builder {
    fn add(
        &mut self,
        index: u16,
        sub: u8,
        name: &'static str,
        data_type: DataType,
        access: Access,
        default: i64,
    ) -> &mut Entry {
        let (min, max) = data_type.range();
        let raw = data_type.to_raw(default);
        self.entries.push(Entry {
            index,
            sub,
            name,
            data_type,
            access,
            pdo_mappable: false,
            default_raw: raw,
            node_relative: None,
            min,
            max,
            allowed: None,
            value_raw: raw,
        });
        let last = self.entries.len() - 1;
        &mut self.entries[last]
    }

    /// Like [`add`](Self::add), for an entry that may be mapped into a PDO.
    fn add_mapped(
        &mut self,
        index: u16,
        sub: u8,
        name: &'static str,
        data_type: DataType,
        access: Access,
        default: i64,
    ) -> &mut Entry {
        let entry = self.add(index, sub, name, data_type, access, default);
        entry.pdo_mappable = true;
        entry
    }

    fn ro(&mut self, index: u16, sub: u8, name: &'static str, dt: DataType, value: i64) {
        self.add(index, sub, name, dt, Access::ReadOnly, value);
    }
}

/// The object dictionary of one simulated drive.
#[derive(Debug, Clone)]
pub struct ObjectDictionary {
    entries: Vec<Entry>,
    node_id: NodeId,
}

impl ObjectDictionary {
    /// Builds the dictionary for a device.
    pub fn new(params: &DeviceParams) -> Self {
        use Access::{Const, ReadOnly as Ro, ReadWrite as Rw};
        use DataType::*;
        let node = i64::from(params.node_id.get());
        let mut b = Builder {
            entries: Vec::with_capacity(80),
        };
        // 0x0192 = profile 402, 0x02 = servo drive.
        b.add(0x1000, 0, "Device type", U32, Const, 0x0002_0192);
        b.add_mapped(0x1001, 0, "Error register", U8, Ro, 0);
        b.ro(0x1016, 0, "Highest sub-index supported", U8, 1);
        b.add(
            0x1016,
            1,
            "Consumer heartbeat time 1",
            U32,
            Rw,
            i64::from(consumer_heartbeat_raw(params.consumer_heartbeat)),
        )
        .max = 0x007F_FFFF;
        b.add(
            0x1017,
            0,
            "Producer heartbeat time",
            U16,
            Rw,
            i64::from(params.producer_heartbeat_ms),
        );
        b.ro(0x1018, 0, "Highest sub-index supported", U8, 4);
        b.ro(0x1018, 1, "Vendor-ID", U32, 0);
        b.ro(0x1018, 2, "Product code", U32, 0x0000_0402);
        b.ro(0x1018, 3, "Revision number", U32, 0x0001_0000);
        b.ro(
            0x1018,
            4,
            "Serial number",
            U32,
            i64::from(params.serial_number),
        );
        for pdo_idx in 0..4 {
            let comm = 0x1400 + pdo_idx as u16;
            let base = u32::from(cob::RPDO[pdo_idx]);
            let invalid = if RPDO_MAPPING[pdo_idx].is_empty() {
                PDO_INVALID
            } else {
                0
            };
            b.ro(comm, 0, "Highest sub-index supported", U8, 2);
            let entry = b.add(
                comm,
                1,
                "COB-ID used by RPDO",
                U32,
                Ro,
                i64::from(invalid | (base + node as u32)),
            );
            entry.node_relative = Some(invalid | base);
            b.ro(
                comm,
                2,
                "Transmission type",
                U8,
                i64::from(RPDO_TRANSMISSION_TYPE[pdo_idx]),
            );
        }
        for (pdo_idx, mapping) in RPDO_MAPPING.iter().enumerate() {
            let map = 0x1600 + pdo_idx as u16;
            b.ro(map, 0, "Number of mapped objects", U8, mapping.len() as i64);
            for (i, raw) in mapping.iter().enumerate() {
                b.ro(map, i as u8 + 1, mapped_name(i), U32, i64::from(*raw));
            }
        }
        for pdo_idx in 0..4 {
            let comm = 0x1800 + pdo_idx as u16;
            let base = u32::from(cob::TPDO[pdo_idx]);
            let invalid = if TPDO_MAPPING[pdo_idx].is_empty() {
                PDO_INVALID
            } else {
                0
            };
            b.ro(comm, 0, "Highest sub-index supported", U8, 2);
            let entry = b.add(
                comm,
                1,
                "COB-ID used by TPDO",
                U32,
                Ro,
                i64::from(invalid | PDO_NO_RTR | (base + node as u32)),
            );
            entry.node_relative = Some(invalid | PDO_NO_RTR | base);
            b.ro(
                comm,
                2,
                "Transmission type",
                U8,
                i64::from(TPDO_TRANSMISSION_TYPE[pdo_idx]),
            );
        }
        for (pdo_idx, mapping) in TPDO_MAPPING.iter().enumerate() {
            let map = 0x1A00 + pdo_idx as u16;
            b.ro(map, 0, "Number of mapped objects", U8, mapping.len() as i64);
            for (i, raw) in mapping.iter().enumerate() {
                b.ro(map, i as u8 + 1, mapped_name(i), U32, i64::from(*raw));
            }
        }
        let max_mv = i64::from(params.max_voltage_mv.max(0));
        b.ro(0x2000, 0, "Highest sub-index supported", U8, 2);
        for (sub, name) in [
            (1, "Voltage command ud [mV]"),
            (2, "Voltage command uq [mV]"),
        ] {
            let entry = b.add_mapped(0x2000, sub, name, I32, Rw, 0);
            entry.min = -max_mv;
            entry.max = max_mv;
        }
        b.ro(0x2001, 0, "Highest sub-index supported", U8, 2);
        b.add_mapped(0x2001, 1, "Current actual d [permille]", I16, Ro, 0);
        b.add_mapped(0x2001, 2, "Current actual q [permille]", I16, Ro, 0);
        b.add(0x2002, 0, "Simulated fault (EMCY code)", U16, Rw, 0);
        b.ro(
            0x2010,
            0,
            "Position encoder resolution [counts/m]",
            U32,
            i64::from(params.scaling.counts_per_m),
        );
        b.add_mapped(0x603F, 0, "Error code", U16, Ro, 0);
        b.add_mapped(0x6040, 0, "Controlword", U16, Rw, 0);
        b.add_mapped(0x6041, 0, "Statusword", U16, Ro, 0);
        b.add(
            0x605A,
            0,
            "Quick stop option code",
            I16,
            Rw,
            i64::from(params.quick_stop_option.code()),
        )
        .allowed = Some(QUICK_STOP_CODES);
        b.add_mapped(
            0x6060,
            0,
            "Modes of operation",
            I8,
            Rw,
            i64::from(MODE_DIRECT_VOLTAGE),
        )
        .allowed = Some(SUPPORTED_MODES);
        b.add_mapped(
            0x6061,
            0,
            "Modes of operation display",
            I8,
            Ro,
            i64::from(MODE_DIRECT_VOLTAGE),
        );
        b.add_mapped(0x6064, 0, "Position actual value", I32, Ro, 0);
        b.add_mapped(0x606C, 0, "Velocity actual value", I32, Ro, 0);
        b.add_mapped(0x607A, 0, "Target position", I32, Rw, 0);
        let max_torque = i64::from(params.max_torque_permille.max(0));
        let entry = b.add_mapped(0x6071, 0, "Target torque", I16, Rw, 0);
        entry.min = -max_torque;
        entry.max = max_torque;
        b.ro(
            0x6075,
            0,
            "Motor rated current [mA]",
            U32,
            i64::from(params.scaling.rated_current_ma),
        );
        b.ro(
            0x6076,
            0,
            "Motor rated torque [mN]",
            U32,
            i64::from(params.scaling.rated_force_mn),
        );
        // Bit 16: the manufacturer-specific direct voltage mode (-1).
        b.ro(0x6502, 0, "Supported drive modes", U32, 0x0001_0000);
        let mut entries = b.entries;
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

    /// Writes the dictionary as a CiA 306 electronic data sheet.
    pub fn write_eds(&self, out: &mut impl fmt::Write) -> fmt::Result {
        writeln!(
            out,
            "; Electronic data sheet of the gantry-hil simulated PMLSM drive (CiA 306)."
        )?;
        writeln!(
            out,
            "; Generated by can_bridge::od::ObjectDictionary::write_eds; a test keeps it in sync."
        )?;
        writeln!(out)?;
        writeln!(out, "[FileInfo]")?;
        writeln!(out, "FileName=drive.eds")?;
        writeln!(out, "FileVersion=1")?;
        writeln!(out, "FileRevision=0")?;
        writeln!(out, "EDSVersion=4.0")?;
        writeln!(
            out,
            "Description=Simulated PMLSM servo drive, CiA 402 subset, direct voltage mode"
        )?;
        writeln!(out, "CreatedBy=gantry-hil can-bridge")?;
        writeln!(out)?;
        writeln!(out, "[DeviceInfo]")?;
        writeln!(out, "VendorName=gantry-hil")?;
        writeln!(out, "VendorNumber=0x00000000")?;
        writeln!(out, "ProductName=gantry-hil simulated drive")?;
        writeln!(out, "ProductNumber=0x00000402")?;
        writeln!(out, "RevisionNumber=0x00010000")?;
        for rate in [10, 20, 50, 125, 250, 500, 800, 1000] {
            writeln!(out, "BaudRate_{rate}=1")?;
        }
        writeln!(out, "SimpleBootUpMaster=0")?;
        writeln!(out, "SimpleBootUpSlave=1")?;
        writeln!(out, "Granularity=0")?;
        writeln!(out, "DynamicChannelsSupported=0")?;
        writeln!(out, "GroupMessaging=0")?;
        writeln!(out, "NrOfRXPDO=4")?;
        writeln!(out, "NrOfTXPDO=4")?;
        writeln!(out, "LSS_Supported=0")?;
        writeln!(out)?;
        writeln!(out, "[DummyUsage]")?;
        for dummy in 1..=7 {
            writeln!(out, "Dummy{dummy:04X}=0")?;
        }
        writeln!(out)?;
        let mandatory = [0x1000u16, 0x1001, 0x1018];
        let indices = self.object_indices();
        let optional: Vec<u16> = indices
            .iter()
            .copied()
            .filter(|i| !mandatory.contains(i) && !(0x2000..0x6000).contains(i))
            .collect();
        let manufacturer: Vec<u16> = indices
            .iter()
            .copied()
            .filter(|i| (0x2000..0x6000).contains(i))
            .collect();
        for (section, list) in [
            ("MandatoryObjects", &mandatory[..]),
            ("OptionalObjects", &optional[..]),
            ("ManufacturerObjects", &manufacturer[..]),
        ] {
            writeln!(out, "[{section}]")?;
            writeln!(out, "SupportedObjects={}", list.len())?;
            for (n, index) in list.iter().enumerate() {
                writeln!(out, "{}=0x{index:04X}", n + 1)?;
            }
            writeln!(out)?;
        }
        for index in indices {
            let subs: Vec<&Entry> = self.entries.iter().filter(|e| e.index == index).collect();
            let name = OBJECT_NAMES
                .iter()
                .find(|(i, _)| *i == index)
                .map_or("Unnamed", |(_, n)| *n);
            if subs.len() == 1 && subs[0].sub == 0 {
                writeln!(out, "[{index:04X}]")?;
                write_var(out, subs[0], name)?;
                writeln!(out)?;
                continue;
            }
            writeln!(out, "[{index:04X}]")?;
            writeln!(out, "ParameterName={name}")?;
            writeln!(out, "ObjectType=0x9")?;
            writeln!(out, "SubNumber={}", subs.len())?;
            writeln!(out)?;
            for entry in subs {
                writeln!(out, "[{index:04X}sub{:X}]", entry.sub)?;
                write_var(out, entry, entry.name)?;
                writeln!(out)?;
            }
        }
        Ok(())
    }

    fn object_indices(&self) -> Vec<u16> {
        let mut indices: Vec<u16> = self.entries.iter().map(|e| e.index).collect();
        indices.dedup();
        indices
    }
}

fn mapped_name(i: usize) -> &'static str {
    const NAMES: [&str; 8] = [
        "Mapped object 1",
        "Mapped object 2",
        "Mapped object 3",
        "Mapped object 4",
        "Mapped object 5",
        "Mapped object 6",
        "Mapped object 7",
        "Mapped object 8",
    ];
    NAMES.get(i).copied().unwrap_or("Mapped object")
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

fn write_var(out: &mut impl fmt::Write, entry: &Entry, name: &str) -> fmt::Result {
    writeln!(out, "ParameterName={name}")?;
    writeln!(out, "ObjectType=0x7")?;
    writeln!(out, "DataType=0x{:04X}", entry.data_type.eds_code())?;
    writeln!(out, "AccessType={}", entry.access.eds_name())?;
    match entry.node_relative {
        Some(base) => writeln!(out, "DefaultValue=$NODEID+0x{base:X}")?,
        None => match entry.data_type {
            DataType::U16 | DataType::U32 => {
                writeln!(out, "DefaultValue=0x{:X}", entry.default_raw)?
            }
            _ => writeln!(
                out,
                "DefaultValue={}",
                entry.data_type.to_value(entry.default_raw)
            )?,
        },
    }
    writeln!(out, "PDOMapping={}", u8::from(entry.pdo_mappable))?;
    let (type_min, type_max) = entry.data_type.range();
    // An allowed set is written as its hull; docs/can.md lists the exact values.
    let (low, high) = match entry.allowed {
        Some(allowed) => (
            allowed.iter().copied().min().unwrap_or(entry.min),
            allowed.iter().copied().max().unwrap_or(entry.max),
        ),
        None => (entry.min, entry.max),
    };
    if entry.access == Access::ReadWrite && (low, high) != (type_min, type_max) {
        writeln!(out, "LowLimit={low}")?;
        writeln!(out, "HighLimit={high}")?;
    }
    Ok(())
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
