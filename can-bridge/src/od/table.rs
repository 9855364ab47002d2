//! The drive's object dictionary as data: one row per entry ([`DEVICE_ENTRIES`]), the
//! RPDO and TPDO parameter objects built per group ([`PdoGroup`]), and the object names.
//!
//! A row gives what the entry is (type, access, PDO mapping) and where its reset value and
//! limits come from: a fixed number, or a field of the [`DeviceParams`]. Adding an object is
//! adding a row; the SDO checks (`od.rs`) and the EDS (`eds.rs`) follow from it.

use super::{
    consumer_heartbeat_raw, Access, DataType, DeviceParams, Entry, MODE_DIRECT_VOLTAGE,
    PDO_INVALID, PDO_NO_RTR, RPDO_MAPPING, RPDO_TRANSMISSION_TYPE, TPDO_MAPPING,
    TPDO_TRANSMISSION_TYPE,
};
use crate::frame::cob;

use Access::{Const, ReadOnly as Ro, ReadWrite as Rw};
use DataType::{I16, I32, I8, U16, U32, U8};
use Limit::{Max, OneOf, Symmetric};
use Reset::{Device, Fixed};

/// How CiA 306 describes an object: one value, or a record of sub-indices whose sub-index 0
/// counts them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum ObjectKind {
    /// A single value at sub-index 0 (`ObjectType=0x7`).
    Var,
    /// A record (`ObjectType=0x9`): sub-index 0 holds the highest sub-index. The PDO
    /// communication and mapping parameters are records even when sub-index 0 is all they
    /// hold (TPDO4's mapping: nothing mapped), as CiA 301 defines them and as EDS readers
    /// (e.g. python canopen's PDO code) index them.
    Record,
}

use ObjectKind::{Record, Var};

/// Names and kinds of the objects (the entries' names are per sub-index), for the EDS.
#[rustfmt::skip] // a table: one object per row
const OBJECTS: &[(u16, &str, ObjectKind)] = &[
    (0x1000, "Device type", Var),
    (0x1001, "Error register", Var),
    (0x1016, "Consumer heartbeat time", Record),
    (0x1017, "Producer heartbeat time", Var),
    (0x1018, "Identity object", Record),
    (0x1400, "RPDO1 communication parameter", Record),
    (0x1401, "RPDO2 communication parameter", Record),
    (0x1402, "RPDO3 communication parameter", Record),
    (0x1403, "RPDO4 communication parameter", Record),
    (0x1600, "RPDO1 mapping parameter", Record),
    (0x1601, "RPDO2 mapping parameter", Record),
    (0x1602, "RPDO3 mapping parameter", Record),
    (0x1603, "RPDO4 mapping parameter", Record),
    (0x1800, "TPDO1 communication parameter", Record),
    (0x1801, "TPDO2 communication parameter", Record),
    (0x1802, "TPDO3 communication parameter", Record),
    (0x1803, "TPDO4 communication parameter", Record),
    (0x1A00, "TPDO1 mapping parameter", Record),
    (0x1A01, "TPDO2 mapping parameter", Record),
    (0x1A02, "TPDO3 mapping parameter", Record),
    (0x1A03, "TPDO4 mapping parameter", Record),
    (0x2000, "Direct voltage command", Record),
    (0x2001, "Current actual dq", Record),
    (0x2002, "Simulated fault", Var),
    (0x2010, "Position encoder resolution", Var),
    (0x603F, "Error code", Var),
    (0x6040, "Controlword", Var),
    (0x6041, "Statusword", Var),
    (0x605A, "Quick stop option code", Var),
    (0x6060, "Modes of operation", Var),
    (0x6061, "Modes of operation display", Var),
    (0x6064, "Position actual value", Var),
    (0x606C, "Velocity actual value", Var),
    (0x607A, "Target position", Var),
    (0x6071, "Target torque", Var),
    (0x6075, "Motor rated current", Var),
    (0x6076, "Motor rated torque", Var),
    (0x6502, "Supported drive modes", Var),
];

/// The name of object `index`, if it has one.
pub(crate) fn object_name(index: u16) -> Option<&'static str> {
    OBJECTS
        .iter()
        .find(|(object, ..)| *object == index)
        .map(|(_, name, _)| *name)
}

/// The kind of object `index`, if it is one.
pub(crate) fn object_kind(index: u16) -> Option<ObjectKind> {
    OBJECTS
        .iter()
        .find(|(object, ..)| *object == index)
        .map(|(.., kind)| *kind)
}

/// Where an entry's value after reset comes from.
#[derive(Clone, Copy)]
enum Reset {
    /// This value on every device.
    Fixed(i64),
    /// A device parameter.
    Device(fn(&DeviceParams) -> i64),
}

/// What an SDO download may write to an entry, within its type's range.
#[derive(Clone, Copy)]
enum Limit {
    /// Anything the type holds.
    Type,
    /// At most this.
    Max(i64),
    /// Between minus and plus a device parameter (taken as 0 when negative).
    Symmetric(fn(&DeviceParams) -> i64),
    /// Only these values.
    OneOf(&'static [i64]),
}

/// One row of [`DEVICE_ENTRIES`].
#[derive(Clone, Copy)]
struct Row {
    index: u16,
    sub: u8,
    name: &'static str,
    data_type: DataType,
    access: Access,
    pdo_mappable: bool,
    reset: Reset,
    limit: Limit,
}

/// A row not mappable into a PDO, writable within its type's range if `access` allows.
const fn row(
    index: u16,
    sub: u8,
    name: &'static str,
    data_type: DataType,
    access: Access,
    reset: Reset,
) -> Row {
    Row {
        index,
        sub,
        name,
        data_type,
        access,
        pdo_mappable: false,
        reset,
        limit: Limit::Type,
    }
}

impl Row {
    /// The entry may be mapped into a PDO.
    const fn mapped(self) -> Self {
        Self {
            pdo_mappable: true,
            ..self
        }
    }

    /// A download is further limited.
    const fn limit(self, limit: Limit) -> Self {
        Self { limit, ..self }
    }

    /// The entry on a device with `params`, holding its reset value.
    fn entry(&self, params: &DeviceParams) -> Entry {
        let reset = match self.reset {
            Fixed(value) => value,
            Device(of) => of(params),
        };
        let (mut min, mut max) = self.data_type.range();
        let mut allowed = None;
        match self.limit {
            Limit::Type => {}
            Max(limit) => max = limit,
            Symmetric(of) => {
                let bound = of(params).max(0);
                (min, max) = (-bound, bound);
            }
            OneOf(values) => allowed = Some(values),
        }
        let raw = self.data_type.to_raw(reset);
        Entry {
            index: self.index,
            sub: self.sub,
            name: self.name,
            data_type: self.data_type,
            access: self.access,
            pdo_mappable: self.pdo_mappable,
            default_raw: raw,
            node_relative: None,
            min,
            max,
            allowed,
            value_raw: raw,
        }
    }
}

const HIGHEST_SUB: &str = "Highest sub-index supported";
const QUICK_STOP_CODES: &[i64] = &[2, 6];
const SUPPORTED_MODES: &[i64] = &[MODE_DIRECT_VOLTAGE as i64];
const DIRECT_VOLTAGE: Reset = Fixed(MODE_DIRECT_VOLTAGE as i64);

/// Every entry except the PDO parameter objects, which [`PDO_GROUPS`] build.
#[rustfmt::skip] // one row per line, so the table reads as a table
const DEVICE_ENTRIES: &[Row] = &[
    // 0x0192 = profile 402, 0x02 = servo drive.
    row(0x1000, 0, "Device type", U32, Const, Fixed(0x0002_0192)),
    row(0x1001, 0, "Error register", U8, Ro, Fixed(0)).mapped(),
    row(0x1016, 0, HIGHEST_SUB, U8, Ro, Fixed(1)),
    row(0x1016, 1, "Consumer heartbeat time 1", U32, Rw, Device(consumer_heartbeat))
        .limit(Max(0x007F_FFFF)),
    row(0x1017, 0, "Producer heartbeat time", U16, Rw, Device(producer_heartbeat_ms)),
    row(0x1018, 0, HIGHEST_SUB, U8, Ro, Fixed(4)),
    row(0x1018, 1, "Vendor-ID", U32, Ro, Fixed(0)),
    row(0x1018, 2, "Product code", U32, Ro, Fixed(0x0000_0402)),
    row(0x1018, 3, "Revision number", U32, Ro, Fixed(0x0001_0000)),
    row(0x1018, 4, "Serial number", U32, Ro, Device(serial_number)),
    row(0x2000, 0, HIGHEST_SUB, U8, Ro, Fixed(2)),
    row(0x2000, 1, "Voltage command ud [mV]", I32, Rw, Fixed(0)).mapped()
        .limit(Symmetric(max_voltage_mv)),
    row(0x2000, 2, "Voltage command uq [mV]", I32, Rw, Fixed(0)).mapped()
        .limit(Symmetric(max_voltage_mv)),
    row(0x2001, 0, HIGHEST_SUB, U8, Ro, Fixed(2)),
    row(0x2001, 1, "Current actual d [permille]", I16, Ro, Fixed(0)).mapped(),
    row(0x2001, 2, "Current actual q [permille]", I16, Ro, Fixed(0)).mapped(),
    row(0x2002, 0, "Simulated fault (EMCY code)", U16, Rw, Fixed(0)),
    row(0x2010, 0, "Position encoder resolution [counts/m]", U32, Ro, Device(counts_per_m)),
    row(0x603F, 0, "Error code", U16, Ro, Fixed(0)).mapped(),
    row(0x6040, 0, "Controlword", U16, Rw, Fixed(0)).mapped(),
    row(0x6041, 0, "Statusword", U16, Ro, Fixed(0)).mapped(),
    row(0x605A, 0, "Quick stop option code", I16, Rw, Device(quick_stop_option))
        .limit(OneOf(QUICK_STOP_CODES)),
    row(0x6060, 0, "Modes of operation", I8, Rw, DIRECT_VOLTAGE).mapped()
        .limit(OneOf(SUPPORTED_MODES)),
    row(0x6061, 0, "Modes of operation display", I8, Ro, DIRECT_VOLTAGE).mapped(),
    row(0x6064, 0, "Position actual value", I32, Ro, Fixed(0)).mapped(),
    row(0x606C, 0, "Velocity actual value", I32, Ro, Fixed(0)).mapped(),
    row(0x607A, 0, "Target position", I32, Rw, Fixed(0)).mapped(),
    row(0x6071, 0, "Target torque", I16, Rw, Fixed(0)).mapped()
        .limit(Symmetric(max_torque_permille)),
    row(0x6075, 0, "Motor rated current [mA]", U32, Ro, Device(rated_current_ma)),
    row(0x6076, 0, "Motor rated torque [mN]", U32, Ro, Device(rated_force_mn)),
    // Bit 16: the manufacturer-specific direct voltage mode (-1).
    row(0x6502, 0, "Supported drive modes", U32, Ro, Fixed(0x0001_0000)),
];

// The device parameters the rows read.
fn consumer_heartbeat(p: &DeviceParams) -> i64 {
    consumer_heartbeat_raw(p.consumer_heartbeat).into()
}
fn producer_heartbeat_ms(p: &DeviceParams) -> i64 {
    p.producer_heartbeat_ms.into()
}
fn serial_number(p: &DeviceParams) -> i64 {
    p.serial_number.into()
}
fn max_voltage_mv(p: &DeviceParams) -> i64 {
    p.max_voltage_mv.into()
}
fn counts_per_m(p: &DeviceParams) -> i64 {
    p.scaling.counts_per_m.into()
}
fn quick_stop_option(p: &DeviceParams) -> i64 {
    p.quick_stop_option.code().into()
}
fn max_torque_permille(p: &DeviceParams) -> i64 {
    p.max_torque_permille.into()
}
fn rated_current_ma(p: &DeviceParams) -> i64 {
    p.scaling.rated_current_ma.into()
}
fn rated_force_mn(p: &DeviceParams) -> i64 {
    p.scaling.rated_force_mn.into()
}

/// The four RPDOs or TPDOs: their communication (`comm_index + n`) and mapping
/// (`map_index + n`) parameter objects, all read-only.
struct PdoGroup {
    comm_index: u16,
    map_index: u16,
    cob_id_name: &'static str,
    /// COB-ID bases, RPDO or TPDO 1..4.
    cob_bases: [u16; 4],
    /// Bits set in every COB-ID (TPDOs: no RTR).
    cob_id_flags: u32,
    mapping: [&'static [u32]; 4],
    transmission_type: [u8; 4],
}

const PDO_GROUPS: [PdoGroup; 2] = [
    PdoGroup {
        comm_index: 0x1400,
        map_index: 0x1600,
        cob_id_name: "COB-ID used by RPDO",
        cob_bases: cob::RPDO,
        cob_id_flags: 0,
        mapping: RPDO_MAPPING,
        transmission_type: RPDO_TRANSMISSION_TYPE,
    },
    PdoGroup {
        comm_index: 0x1800,
        map_index: 0x1A00,
        cob_id_name: "COB-ID used by TPDO",
        cob_bases: cob::TPDO,
        cob_id_flags: PDO_NO_RTR,
        mapping: TPDO_MAPPING,
        transmission_type: TPDO_TRANSMISSION_TYPE,
    },
];

impl PdoGroup {
    fn entries(&self, params: &DeviceParams, out: &mut Vec<Entry>) {
        for pdo_idx in 0..4 {
            let comm = self.comm_index + pdo_idx as u16;
            let mapping = self.mapping[pdo_idx];
            // A PDO that maps nothing does not exist (COB-ID bit 31).
            let invalid = if mapping.is_empty() { PDO_INVALID } else { 0 };
            let base = invalid | self.cob_id_flags | u32::from(self.cob_bases[pdo_idx]);
            let cob_id = Fixed((base + u32::from(params.node_id.get())).into());
            let transmission_type = Fixed(self.transmission_type[pdo_idx].into());
            out.push(row(comm, 0, HIGHEST_SUB, U8, Ro, Fixed(2)).entry(params));
            let mut cob_id_entry = row(comm, 1, self.cob_id_name, U32, Ro, cob_id).entry(params);
            cob_id_entry.node_relative = Some(base);
            out.push(cob_id_entry);
            out.push(row(comm, 2, "Transmission type", U8, Ro, transmission_type).entry(params));

            let map = self.map_index + pdo_idx as u16;
            let n_mapped = Fixed(mapping.len() as i64);
            out.push(row(map, 0, "Number of mapped objects", U8, Ro, n_mapped).entry(params));
            for (object_idx, raw) in mapping.iter().enumerate() {
                let (sub, name) = (object_idx as u8 + 1, mapped_name(object_idx));
                out.push(row(map, sub, name, U32, Ro, Fixed((*raw).into())).entry(params));
            }
        }
    }
}

fn mapped_name(object_idx: usize) -> &'static str {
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
    NAMES.get(object_idx).copied().unwrap_or("Mapped object")
}

/// Every entry of a device's dictionary, unsorted.
pub(super) fn entries(params: &DeviceParams) -> Vec<Entry> {
    let mut entries = Vec::with_capacity(80);
    entries.extend(DEVICE_ENTRIES.iter().map(|row| row.entry(params)));
    for group in &PDO_GROUPS {
        group.entries(params, &mut entries);
    }
    entries
}
