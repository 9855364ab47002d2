//! The wire layout of every [`Message`], written once and read by both [`Message::encode`]
//! and [`Message::decode`], so the two directions cannot disagree.
//!
//! - *Where*: [`Cob`] says where a message goes. The node objects' COB-ID bases and names are
//!   one table, [`NodeObject::row`]; encode adds the node id to the base, decode looks a
//!   frame's base up in the same table.
//! - *What*: a payload is a sequence of little-endian [`Field`]s, listed once per message in
//!   `Message::fields`. Encoding visits them with a [`Writer`]; decoding visits a zeroed
//!   message of the frame's kind ([`Cob::template`]) with a [`Reader`].
//! - *How long*: the DLC a decoder accepts is the length the encoder writes for that kind
//!   ([`Cob::dlc_range`]), not a second list of numbers.
//!
//! Reading and writing go through `get`/`get_mut` and zip, never a bare index, so no frame
//! can make the codec panic.

use super::{
    cob, AbortCode, CanFrame, Emergency, FrameError, FrameErrorKind, Message, NmtCommand, NmtState,
    NmtTarget, NodeId, RxPdo, SdoRequest, SdoResponse, TxPdo, MAX_DATA_LEN, MAX_SYNC_COUNTER,
};

impl Message {
    /// Encodes the message into its frame.
    pub fn encode(&self) -> CanFrame {
        let mut data = [0u8; MAX_DATA_LEN];
        let dlc = write_fields(*self, &mut data);
        CanFrame::from_parts(self.cob().id(), dlc, data)
    }

    /// Decodes a frame. Never panics; rejects frames outside the subset with a
    /// [`FrameError`] naming COB-ID and DLC.
    pub fn decode(frame: &CanFrame) -> Result<Self, FrameError> {
        decode_payload(frame).map_err(|kind| FrameError::new(frame, kind))
    }

    /// The payload's fields in frame order: the one description of each layout
    /// (`docs/can.md`), for both directions.
    fn fields(&mut self, fields: &mut impl Fields) {
        match self {
            Message::Nmt { command, target } => {
                fields.field(command);
                fields.field(target);
            }
            Message::Sync { counter: None } => {}
            Message::Sync {
                counter: Some(counter),
            } => {
                let mut checked = SyncCounter(*counter);
                fields.field(&mut checked);
                *counter = checked.0;
            }
            Message::Emcy { emcy, .. } => {
                fields.field(&mut emcy.error_code);
                fields.field(&mut emcy.error_register);
                fields.field(&mut emcy.manufacturer);
            }
            Message::Heartbeat { state, .. } => fields.field(state),
            Message::SdoRequest { request, .. } => fields.field(request),
            Message::SdoResponse { response, .. } => fields.field(response),
            Message::Rpdo { pdo, .. } => pdo.fields(fields),
            Message::Tpdo { pdo, .. } => pdo.fields(fields),
        }
    }

    /// Where the message goes; the inverse of [`Cob::template`].
    fn cob(&self) -> Cob {
        let (object, node) = match *self {
            Message::Nmt { .. } => return Cob::Nmt,
            Message::Sync { .. } => return Cob::Sync,
            Message::Emcy { node, .. } => (NodeObject::Emcy, node),
            Message::Heartbeat { node, .. } => (NodeObject::Heartbeat, node),
            Message::SdoRequest { node, .. } => (NodeObject::SdoRequest, node),
            Message::SdoResponse { node, .. } => (NodeObject::SdoResponse, node),
            Message::Rpdo { node, pdo } => (
                match pdo {
                    RxPdo::Controlword { .. } => NodeObject::Rpdo1,
                    RxPdo::Voltage { .. } => NodeObject::Rpdo2,
                    RxPdo::TorqueMode { .. } => NodeObject::Rpdo3,
                    RxPdo::TargetPosition { .. } => NodeObject::Rpdo4,
                },
                node,
            ),
            Message::Tpdo { node, pdo } => (
                match pdo {
                    TxPdo::StatusPosition { .. } => NodeObject::Tpdo1,
                    TxPdo::VelocityCurrent { .. } => NodeObject::Tpdo2,
                    TxPdo::ModeError { .. } => NodeObject::Tpdo3,
                },
                node,
            ),
        };
        Cob::Node(object, node)
    }
}

impl RxPdo {
    /// The mapped objects in frame order (`od::RPDO_MAPPING`).
    fn fields(&mut self, fields: &mut impl Fields) {
        match self {
            Self::Controlword { controlword } => fields.field(controlword),
            Self::Voltage { ud_mv, uq_mv } => {
                fields.field(ud_mv);
                fields.field(uq_mv);
            }
            Self::TorqueMode {
                target_torque_permille,
                mode,
            } => {
                fields.field(target_torque_permille);
                fields.field(mode);
            }
            Self::TargetPosition {
                target_position_counts,
            } => fields.field(target_position_counts),
        }
    }
}

impl TxPdo {
    /// The mapped objects in frame order (`od::TPDO_MAPPING`).
    fn fields(&mut self, fields: &mut impl Fields) {
        match self {
            Self::StatusPosition {
                statusword,
                position_counts,
            } => {
                fields.field(statusword);
                fields.field(position_counts);
            }
            Self::VelocityCurrent {
                velocity_counts_per_s,
                current_d_permille,
                current_q_permille,
            } => {
                fields.field(velocity_counts_per_s);
                fields.field(current_d_permille);
                fields.field(current_q_permille);
            }
            Self::ModeError {
                mode_display,
                error_code,
            } => {
                fields.field(mode_display);
                fields.field(error_code);
            }
        }
    }
}

fn decode_payload(frame: &CanFrame) -> Result<Message, FrameErrorKind> {
    let cob = Cob::of_id(frame.id())?;
    let (min, max) = cob.dlc_range();
    if frame.dlc() < min || frame.dlc() > max {
        return Err(FrameErrorKind::WrongDlc {
            object: cob.name(),
            min,
            max,
        });
    }
    let mut message = cob.template(frame.dlc());
    let mut reader = Reader::new(frame.data());
    message.fields(&mut reader);
    reader.finish(message)
}

/// Writes `message`'s payload into `data`; returns its length.
fn write_fields(mut message: Message, data: &mut [u8; MAX_DATA_LEN]) -> u8 {
    let mut writer = Writer { out: data, len: 0 };
    message.fields(&mut writer);
    writer.len as u8
}

// ---------------------------------------------------------------------------------------
// Where: COB-IDs.

/// The objects a node sends or receives; the COB-ID is the base plus the node id.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum NodeObject {
    Emcy,
    Tpdo1,
    Tpdo2,
    Tpdo3,
    Rpdo1,
    Rpdo2,
    Rpdo3,
    Rpdo4,
    SdoResponse,
    SdoRequest,
    Heartbeat,
}

impl NodeObject {
    /// Every node object, for looking a COB-ID up.
    const ALL: [Self; 11] = [
        Self::Emcy,
        Self::Tpdo1,
        Self::Tpdo2,
        Self::Tpdo3,
        Self::Rpdo1,
        Self::Rpdo2,
        Self::Rpdo3,
        Self::Rpdo4,
        Self::SdoResponse,
        Self::SdoRequest,
        Self::Heartbeat,
    ];

    /// The table of node objects. A row: the COB-ID base (CiA 301 predefined connection
    /// set; the node id is added), the name errors use, and a zeroed message of the object
    /// for the decoder to fill in, whose fields give the layout and so the DLC.
    #[rustfmt::skip] // a table: one object per row
    fn row(self, node: NodeId) -> (u16, &'static str, Message) {
        let rpdo = |pdo| Message::Rpdo { node, pdo };
        let tpdo = |pdo| Message::Tpdo { node, pdo };
        let (index, sub) = (0, 0);
        match self {
            Self::Emcy => (cob::EMCY, "EMCY", Message::Emcy { node, emcy: Emergency {
                error_code: 0, error_register: 0, manufacturer: [0; 5] } }),
            Self::Tpdo1 => (cob::TPDO[0], "TPDO1", tpdo(TxPdo::StatusPosition {
                statusword: 0, position_counts: 0 })),
            Self::Tpdo2 => (cob::TPDO[1], "TPDO2", tpdo(TxPdo::VelocityCurrent {
                velocity_counts_per_s: 0, current_d_permille: 0, current_q_permille: 0 })),
            Self::Tpdo3 => (cob::TPDO[2], "TPDO3", tpdo(TxPdo::ModeError {
                mode_display: 0, error_code: 0 })),
            Self::Rpdo1 => (cob::RPDO[0], "RPDO1", rpdo(RxPdo::Controlword { controlword: 0 })),
            Self::Rpdo2 => (cob::RPDO[1], "RPDO2", rpdo(RxPdo::Voltage { ud_mv: 0, uq_mv: 0 })),
            Self::Rpdo3 => (cob::RPDO[2], "RPDO3", rpdo(RxPdo::TorqueMode {
                target_torque_permille: 0, mode: 0 })),
            Self::Rpdo4 => (cob::RPDO[3], "RPDO4", rpdo(RxPdo::TargetPosition {
                target_position_counts: 0 })),
            Self::SdoResponse => (cob::SDO_TX, "SDO response", Message::SdoResponse { node,
                response: SdoResponse::DownloadAck { index, sub } }),
            Self::SdoRequest => (cob::SDO_RX, "SDO request", Message::SdoRequest { node,
                request: SdoRequest::Upload { index, sub } }),
            Self::Heartbeat => (cob::HEARTBEAT, "heartbeat", Message::Heartbeat { node,
                state: NmtState::BootUp }),
        }
    }
}

/// Where a message goes on the bus: a broadcast COB-ID, or a node object of one node.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Cob {
    Nmt,
    Sync,
    Node(NodeObject, NodeId),
}

impl Cob {
    /// The frame's kind from its COB-ID: `UnknownCobId` outside the subset (including node
    /// id 0), `NotMapped` for TPDO4, which exists in CiA 301 but carries nothing here.
    fn of_id(id: u16) -> Result<Self, FrameErrorKind> {
        if id == cob::NMT {
            return Ok(Self::Nmt);
        }
        if id == cob::SYNC {
            return Ok(Self::Sync);
        }
        let node = NodeId::new((id & 0x7F) as u8).map_err(|_| FrameErrorKind::UnknownCobId)?;
        let base = id & !0x7F;
        if base == cob::TPDO[3] {
            return Err(FrameErrorKind::NotMapped { object: "TPDO4" });
        }
        NodeObject::ALL
            .into_iter()
            .find(|object| object.row(node).0 == base)
            .map(|object| Self::Node(object, node))
            .ok_or(FrameErrorKind::UnknownCobId)
    }

    /// The COB-ID.
    fn id(self) -> u16 {
        match self {
            Self::Nmt => cob::NMT,
            Self::Sync => cob::SYNC,
            Self::Node(object, node) => object.row(node).0 + u16::from(node.get()),
        }
    }

    /// The object's name in errors.
    fn name(self) -> &'static str {
        match self {
            Self::Nmt => "NMT",
            Self::Sync => "SYNC",
            Self::Node(object, node) => object.row(node).1,
        }
    }

    /// A message of this kind with every field zero, for the decoder to fill in; a SYNC
    /// has a counter when its DLC says so.
    fn template(self, dlc: u8) -> Message {
        match self {
            Self::Nmt => Message::Nmt {
                command: NmtCommand::Start,
                target: NmtTarget::All,
            },
            Self::Sync => Message::Sync {
                counter: (dlc > 0).then_some(1),
            },
            Self::Node(object, node) => object.row(node).2,
        }
    }

    /// The DLCs a frame of this kind may have: the lengths the encoder writes for it,
    /// without and with its optional field (only SYNC has one).
    fn dlc_range(self) -> (u8, u8) {
        let mut scratch = [0u8; MAX_DATA_LEN];
        (
            write_fields(self.template(0), &mut scratch),
            write_fields(self.template(MAX_DATA_LEN as u8), &mut scratch),
        )
    }
}

// ---------------------------------------------------------------------------------------
// What: fields and the two directions over them.

/// A value with a fixed-size little-endian wire form.
trait Field: Sized {
    /// Bytes on the wire.
    const SIZE: usize;
    /// Writes the value to `out` (`SIZE` bytes).
    fn put(&self, out: &mut [u8]);
    /// Reads a value from `bytes` (`SIZE` bytes); a value the protocol does not accept is an
    /// error.
    fn get(bytes: &[u8]) -> Result<Self, FrameErrorKind>;
}

/// Moves fields to or from a frame's bytes, in frame order.
trait Fields {
    /// Writes `value` to the next `T::SIZE` bytes, or reads it from them.
    fn field<T: Field>(&mut self, value: &mut T);
}

/// Encoding: appends each field's bytes.
struct Writer<'a> {
    out: &'a mut [u8],
    len: usize,
}

impl Fields for Writer<'_> {
    fn field<T: Field>(&mut self, value: &mut T) {
        // Every layout fits in a frame (`every_layout_fits_in_a_frame`); a longer one would
        // be cut here rather than panic.
        if let Some(out) = self.out.get_mut(self.len..self.len + T::SIZE) {
            value.put(out);
        }
        self.len += T::SIZE;
    }
}

/// Decoding: reads each field from the next bytes and keeps the first error.
struct Reader<'a> {
    bytes: &'a [u8],
    len: usize,
    error: Option<FrameErrorKind>,
}

impl<'a> Reader<'a> {
    fn new(bytes: &'a [u8]) -> Self {
        Self {
            bytes,
            len: 0,
            error: None,
        }
    }

    /// `value` as read, or the first field's error.
    fn finish<T>(self, value: T) -> Result<T, FrameErrorKind> {
        self.error.map_or(Ok(value), Err)
    }
}

impl Fields for Reader<'_> {
    fn field<T: Field>(&mut self, value: &mut T) {
        // After the DLC check every field's bytes are there; a missing one would leave the
        // template's value.
        if let (None, Some(bytes)) = (self.error, self.bytes.get(self.len..self.len + T::SIZE)) {
            match T::get(bytes) {
                Ok(read) => *value = read,
                Err(kind) => self.error = Some(kind),
            }
        }
        self.len += T::SIZE;
    }
}

/// Copies `bytes` into the front of an array (the rest stays zero).
fn array<const N: usize>(bytes: &[u8]) -> [u8; N] {
    let mut raw = [0u8; N];
    for (slot, byte) in raw.iter_mut().zip(bytes) {
        *slot = *byte;
    }
    raw
}

/// Copies `bytes` into the front of `out`.
fn put_bytes(out: &mut [u8], bytes: &[u8]) {
    for (slot, byte) in out.iter_mut().zip(bytes) {
        *slot = *byte;
    }
}

macro_rules! integer_fields {
    ($($int:ty),*) => {$(
        impl Field for $int {
            const SIZE: usize = core::mem::size_of::<$int>();
            fn put(&self, out: &mut [u8]) {
                put_bytes(out, &self.to_le_bytes());
            }
            fn get(bytes: &[u8]) -> Result<Self, FrameErrorKind> {
                Ok(Self::from_le_bytes(array(bytes)))
            }
        }
    )*};
}

integer_fields!(u8, i8, u16, i16, u32, i32);

impl<const N: usize> Field for [u8; N] {
    const SIZE: usize = N;
    fn put(&self, out: &mut [u8]) {
        put_bytes(out, self);
    }
    fn get(bytes: &[u8]) -> Result<Self, FrameErrorKind> {
        Ok(array(bytes))
    }
}

/// Reads the byte of a one-byte enum, or `OutOfRange` naming `field`.
fn enum_byte<T>(
    bytes: &[u8],
    field: &'static str,
    parse: impl FnOnce(u8) -> Option<T>,
) -> Result<T, FrameErrorKind> {
    let raw = u8::get(bytes)?;
    parse(raw).ok_or(FrameErrorKind::OutOfRange {
        field,
        value: i64::from(raw),
    })
}

impl Field for NmtCommand {
    const SIZE: usize = 1;
    fn put(&self, out: &mut [u8]) {
        self.to_u8().put(out);
    }
    fn get(bytes: &[u8]) -> Result<Self, FrameErrorKind> {
        enum_byte(bytes, "NMT command specifier", Self::from_u8)
    }
}

/// Node id 0 addresses every node.
impl Field for NmtTarget {
    const SIZE: usize = 1;
    fn put(&self, out: &mut [u8]) {
        let raw = match self {
            Self::All => 0,
            Self::Node(node) => node.get(),
        };
        raw.put(out);
    }
    fn get(bytes: &[u8]) -> Result<Self, FrameErrorKind> {
        enum_byte(bytes, "NMT node id", |raw| match raw {
            0 => Some(Self::All),
            raw => NodeId::new(raw).ok().map(Self::Node),
        })
    }
}

impl Field for NmtState {
    const SIZE: usize = 1;
    fn put(&self, out: &mut [u8]) {
        self.to_u8().put(out);
    }
    fn get(bytes: &[u8]) -> Result<Self, FrameErrorKind> {
        enum_byte(bytes, "heartbeat NMT state", Self::from_u8)
    }
}

/// A SYNC counter, 1..=[`MAX_SYNC_COUNTER`] on reception (sent as given).
struct SyncCounter(u8);

impl Field for SyncCounter {
    const SIZE: usize = 1;
    fn put(&self, out: &mut [u8]) {
        self.0.put(out);
    }
    fn get(bytes: &[u8]) -> Result<Self, FrameErrorKind> {
        enum_byte(bytes, "SYNC counter", |raw| {
            (1..=MAX_SYNC_COUNTER).contains(&raw).then_some(Self(raw))
        })
    }
}

// ---------------------------------------------------------------------------------------
// SDO: the command byte selects the variant, so SDO messages go through their wire form.

/// Command specifier: the top three bits of the command byte (CiA 301 §7.2.4.3).
const SPECIFIER_SHIFT: u8 = 5;
/// Client: initiate download.
const CCS_DOWNLOAD: u8 = 1;
/// Client: initiate upload; server: its response.
const UPLOAD: u8 = 2;
/// Server: initiate download response.
const SCS_DOWNLOAD: u8 = 3;
/// Abort transfer (both directions).
const ABORT: u8 = 4;
/// `e`: expedited transfer (the data is in this frame).
const EXPEDITED: u8 = 0x02;
/// `s`: the size is indicated (by `n`, bits 2..=3, the number of unused bytes).
const SIZE_INDICATED: u8 = 0x01;

/// Command byte of an expedited transfer carrying `size` bytes: `specifier | n<<2 | e | s`.
/// Sizes outside 1..=4 are clamped so the encoder cannot panic.
fn expedited_command(specifier: u8, size: u8) -> u8 {
    let unused = 4 - size.clamp(1, 4);
    specifier << SPECIFIER_SHIFT | unused << 2 | EXPEDITED | SIZE_INDICATED
}

/// The size an expedited command byte indicates, if it indicates one.
fn indicated_size(command: u8) -> Option<u8> {
    (command & SIZE_INDICATED != 0).then_some(4 - ((command >> 2) & 0x03))
}

/// An SDO frame as it is on the wire: command byte, multiplexer (index, sub), 4 data bytes.
#[derive(Clone, Copy)]
struct SdoWire {
    command: u8,
    index: u16,
    sub: u8,
    data: [u8; 4],
}

impl SdoWire {
    fn new(command: u8, index: u16, sub: u8, data: [u8; 4]) -> Self {
        Self {
            command,
            index,
            sub,
            data,
        }
    }

    /// A frame without data (the data bytes are zero).
    fn bare(command: u8, index: u16, sub: u8) -> Self {
        Self::new(command, index, sub, [0; 4])
    }

    /// An abort transfer frame (both directions).
    fn abort(index: u16, sub: u8, code: AbortCode) -> Self {
        Self::new(ABORT << SPECIFIER_SHIFT, index, sub, code.0.to_le_bytes())
    }

    /// The abort code an abort frame carries.
    fn abort_code(&self) -> AbortCode {
        AbortCode(u32::from_le_bytes(self.data))
    }

    fn specifier(&self) -> u8 {
        self.command >> SPECIFIER_SHIFT
    }

    fn fields(&mut self, fields: &mut impl Fields) {
        fields.field(&mut self.command);
        fields.field(&mut self.index);
        fields.field(&mut self.sub);
        fields.field(&mut self.data);
    }
}

impl Field for SdoWire {
    const SIZE: usize = u8::SIZE + u16::SIZE + u8::SIZE + <[u8; 4]>::SIZE;
    fn put(&self, out: &mut [u8]) {
        let mut wire = *self;
        wire.fields(&mut Writer { out, len: 0 });
    }
    fn get(bytes: &[u8]) -> Result<Self, FrameErrorKind> {
        let mut wire = Self::bare(0, 0, 0);
        let mut reader = Reader::new(bytes);
        wire.fields(&mut reader);
        reader.finish(wire)
    }
}

impl Field for SdoRequest {
    const SIZE: usize = SdoWire::SIZE;
    fn put(&self, out: &mut [u8]) {
        let wire = match *self {
            Self::Download {
                index,
                sub,
                data,
                size: Some(size),
            } => SdoWire::new(expedited_command(CCS_DOWNLOAD, size), index, sub, data),
            Self::Download {
                index,
                sub,
                data,
                size: None,
            } => SdoWire::new(
                CCS_DOWNLOAD << SPECIFIER_SHIFT | EXPEDITED,
                index,
                sub,
                data,
            ),
            Self::Upload { index, sub } => SdoWire::bare(UPLOAD << SPECIFIER_SHIFT, index, sub),
            Self::Abort { index, sub, code } => SdoWire::abort(index, sub, code),
            Self::Unsupported {
                command,
                index,
                sub,
            } => SdoWire::bare(command, index, sub),
        };
        wire.put(out);
    }
    fn get(bytes: &[u8]) -> Result<Self, FrameErrorKind> {
        let wire = SdoWire::get(bytes)?;
        let SdoWire {
            command,
            index,
            sub,
            data,
        } = wire;
        Ok(match wire.specifier() {
            CCS_DOWNLOAD if command & EXPEDITED != 0 => Self::Download {
                index,
                sub,
                data,
                size: indicated_size(command),
            },
            UPLOAD => Self::Upload { index, sub },
            ABORT => Self::Abort {
                index,
                sub,
                code: wire.abort_code(),
            },
            _ => Self::Unsupported {
                command,
                index,
                sub,
            },
        })
    }
}

impl Field for SdoResponse {
    const SIZE: usize = SdoWire::SIZE;
    fn put(&self, out: &mut [u8]) {
        let wire = match *self {
            Self::DownloadAck { index, sub } => {
                SdoWire::bare(SCS_DOWNLOAD << SPECIFIER_SHIFT, index, sub)
            }
            Self::Upload {
                index,
                sub,
                data,
                size,
            } => SdoWire::new(expedited_command(UPLOAD, size), index, sub, data),
            Self::Abort { index, sub, code } => SdoWire::abort(index, sub, code),
            Self::Unsupported {
                command,
                index,
                sub,
            } => SdoWire::bare(command, index, sub),
        };
        wire.put(out);
    }
    fn get(bytes: &[u8]) -> Result<Self, FrameErrorKind> {
        let wire = SdoWire::get(bytes)?;
        let SdoWire {
            command,
            index,
            sub,
            mut data,
        } = wire;
        Ok(match wire.specifier() {
            SCS_DOWNLOAD => Self::DownloadAck { index, sub },
            UPLOAD if command & EXPEDITED != 0 => {
                // Without a size indication all four bytes count.
                let size = indicated_size(command).unwrap_or(4);
                for byte in data.iter_mut().skip(usize::from(size)) {
                    *byte = 0;
                }
                Self::Upload {
                    index,
                    sub,
                    data,
                    size,
                }
            }
            ABORT => Self::Abort {
                index,
                sub,
                code: wire.abort_code(),
            },
            _ => Self::Unsupported {
                command,
                index,
                sub,
            },
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn nodes() -> impl Iterator<Item = NodeId> {
        [1, 0x40, 0x7F]
            .into_iter()
            .map(|raw| NodeId::new(raw).unwrap())
    }

    fn every_cob() -> impl Iterator<Item = Cob> {
        let node_cobs = nodes().flat_map(|node| {
            NodeObject::ALL
                .into_iter()
                .map(move |object| Cob::Node(object, node))
        });
        [Cob::Nmt, Cob::Sync].into_iter().chain(node_cobs)
    }

    #[test]
    fn a_kind_s_template_is_sent_to_that_kind_s_cob_id() {
        for cob in every_cob() {
            for dlc in [0, MAX_DATA_LEN as u8] {
                let template = cob.template(dlc);
                assert_eq!(template.cob(), cob, "{template:?}");
                assert_eq!(Cob::of_id(cob.id()), Ok(cob));
            }
        }
    }

    #[test]
    fn node_objects_have_distinct_bases_outside_the_broadcast_ids() {
        for (idx, object) in NodeObject::ALL.iter().enumerate() {
            let node = NodeId::new(1).unwrap();
            let (base, ..) = object.row(node);
            assert_eq!(base & 0x7F, 0, "{object:?}");
            for other in &NodeObject::ALL[idx + 1..] {
                assert_ne!(base, other.row(node).0, "{object:?} {other:?}");
            }
        }
    }

    #[test]
    fn every_layout_fits_in_a_frame() {
        for cob in every_cob() {
            let (min, max) = cob.dlc_range();
            assert!(min <= max && usize::from(max) <= MAX_DATA_LEN, "{cob:?}");
        }
        assert_eq!(SdoWire::SIZE, MAX_DATA_LEN);
    }

    /// Records the width of each field, in bits.
    struct Widths(Vec<u32>);

    impl Fields for Widths {
        fn field<T: Field>(&mut self, _value: &mut T) {
            self.0.push(8 * T::SIZE as u32);
        }
    }

    #[test]
    fn pdo_layouts_equal_the_object_dictionary_mapping() {
        use crate::od::{RPDO_MAPPING, TPDO_MAPPING};
        let node = NodeId::new(1).unwrap();
        let objects = [
            (NodeObject::Rpdo1, RPDO_MAPPING[0]),
            (NodeObject::Rpdo2, RPDO_MAPPING[1]),
            (NodeObject::Rpdo3, RPDO_MAPPING[2]),
            (NodeObject::Rpdo4, RPDO_MAPPING[3]),
            (NodeObject::Tpdo1, TPDO_MAPPING[0]),
            (NodeObject::Tpdo2, TPDO_MAPPING[1]),
            (NodeObject::Tpdo3, TPDO_MAPPING[2]),
        ];
        for (object, mapping) in objects {
            let mut widths = Widths(Vec::new());
            Cob::Node(object, node).template(0).fields(&mut widths);
            let mapped_bits: Vec<u32> = mapping.iter().map(|entry| entry & 0xFF).collect();
            assert_eq!(widths.0, mapped_bits, "{object:?}");
        }
        assert!(TPDO_MAPPING[3].is_empty(), "TPDO4 is decoded as not mapped");
    }

    #[test]
    fn expedited_sizes_round_trip_through_the_command_byte() {
        for size in 1..=4 {
            let command = expedited_command(UPLOAD, size);
            assert_eq!(command >> SPECIFIER_SHIFT, UPLOAD);
            assert_eq!(indicated_size(command), Some(size));
        }
        // Out-of-range sizes are clamped, not a panic.
        assert_eq!(indicated_size(expedited_command(UPLOAD, 0)), Some(1));
        assert_eq!(indicated_size(expedited_command(UPLOAD, 9)), Some(4));
    }
}
