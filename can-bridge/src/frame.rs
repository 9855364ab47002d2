//! Transport-independent CAN 2.0A frames and the CANopen messages (CiA 301 subset) in them.
//!
//! [`CanFrame`] is an 11-bit identifier with up to 8 data bytes, stored inline (no
//! allocation). [`Message`] is the typed view of the subset this bridge speaks: NMT, SYNC,
//! EMCY, heartbeat/boot-up, expedited SDO and the fixed PDO mapping of `docs/can.md`.
//! [`Message::decode`] never panics; every rejection is a [`FrameError`] that names the
//! frame's COB-ID and DLC.
//!
//! ```
//! use can_bridge::frame::{Message, NodeId, RxPdo};
//! let node = NodeId::new(3).unwrap();
//! let frame = Message::Rpdo { node, pdo: RxPdo::Voltage { ud_mv: 1500, uq_mv: -200 } }.encode();
//! assert_eq!(frame.id(), 0x303);
//! assert_eq!(Message::decode(&frame).unwrap(), Message::Rpdo { node, pdo: RxPdo::Voltage { ud_mv: 1500, uq_mv: -200 } });
//! ```

use core::fmt;

mod codec;

/// Most data bytes in a classic CAN frame.
pub const MAX_DATA_LEN: usize = 8;
/// Largest 11-bit (CAN 2.0A) identifier.
pub const MAX_STANDARD_ID: u16 = 0x7FF;

/// COB-IDs of the CiA 301 predefined connection set (function code bases; add the node id).
pub mod cob {
    /// NMT node control (master to nodes).
    pub const NMT: u16 = 0x000;
    /// SYNC (master to nodes).
    pub const SYNC: u16 = 0x080;
    /// EMCY base: `0x080 + node`.
    pub const EMCY: u16 = 0x080;
    /// TPDO1..4 bases (node to master): `0x180`, `0x280`, `0x380`, `0x480`.
    pub const TPDO: [u16; 4] = [0x180, 0x280, 0x380, 0x480];
    /// RPDO1..4 bases (master to node): `0x200`, `0x300`, `0x400`, `0x500`.
    pub const RPDO: [u16; 4] = [0x200, 0x300, 0x400, 0x500];
    /// SDO server-to-client (responses) base.
    pub const SDO_TX: u16 = 0x580;
    /// SDO client-to-server (requests) base.
    pub const SDO_RX: u16 = 0x600;
    /// Heartbeat and boot-up base.
    pub const HEARTBEAT: u16 = 0x700;
}

/// A classic CAN 2.0A data frame: 11-bit identifier, 0..=8 data bytes.
///
/// Invariants: `id <= 0x7FF`, `dlc <= 8`, and data bytes past `dlc` are zero, so `==`
/// compares what is on the wire.
#[derive(Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct CanFrame {
    id: u16,
    dlc: u8,
    data: [u8; MAX_DATA_LEN],
}

/// Why a [`CanFrame`] cannot be built.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum FrameBuildError {
    /// The identifier needs more than 11 bits (extended frames are not supported).
    #[error("CAN identifier {id:#x} does not fit in 11 bits (only CAN 2.0A frames are supported)")]
    IdTooLarge {
        /// The identifier given.
        id: u32,
    },
    /// More than 8 data bytes.
    #[error("CAN 2.0 frame {id:#05x} cannot carry {len} data bytes (at most 8)")]
    TooLong {
        /// The identifier given.
        id: u16,
        /// The number of bytes given.
        len: usize,
    },
}

impl CanFrame {
    /// Builds a data frame from an 11-bit identifier and up to 8 bytes.
    pub fn new(id: u16, data: &[u8]) -> Result<Self, FrameBuildError> {
        if id > MAX_STANDARD_ID {
            return Err(FrameBuildError::IdTooLarge { id: u32::from(id) });
        }
        if data.len() > MAX_DATA_LEN {
            return Err(FrameBuildError::TooLong {
                id,
                len: data.len(),
            });
        }
        let mut bytes = [0u8; MAX_DATA_LEN];
        bytes[..data.len()].copy_from_slice(data);
        Ok(Self {
            id,
            dlc: data.len() as u8,
            data: bytes,
        })
    }

    /// Internal constructor for encoders whose id and length are correct by construction.
    /// Masks instead of failing, so it can never panic.
    pub(crate) const fn from_parts(id: u16, dlc: u8, data: [u8; MAX_DATA_LEN]) -> Self {
        let dlc = if dlc as usize > MAX_DATA_LEN {
            MAX_DATA_LEN as u8
        } else {
            dlc
        };
        let mut bytes = [0u8; MAX_DATA_LEN];
        let mut i = 0;
        while i < dlc as usize {
            bytes[i] = data[i];
            i += 1;
        }
        Self {
            id: id & MAX_STANDARD_ID,
            dlc,
            data: bytes,
        }
    }

    /// The 11-bit identifier (COB-ID).
    pub const fn id(&self) -> u16 {
        self.id
    }

    /// Data length code (number of data bytes, 0..=8).
    pub const fn dlc(&self) -> u8 {
        self.dlc
    }

    /// The data bytes (`dlc` of them).
    pub fn data(&self) -> &[u8] {
        &self.data[..self.dlc as usize]
    }
}

impl fmt::Display for CanFrame {
    /// candump's compact form, `123#DEADBEEF`.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:03X}#", self.id)?;
        for byte in self.data() {
            write!(f, "{byte:02X}")?;
        }
        Ok(())
    }
}

impl fmt::Debug for CanFrame {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "CanFrame({self})")
    }
}

/// A CANopen node id, 1..=127.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct NodeId(u8);

/// A node id outside 1..=127.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("CANopen node id {0} is outside 1..=127")]
pub struct InvalidNodeId(pub u8);

impl NodeId {
    /// The conventional id of a CANopen master's own heartbeat, 127.
    pub const MASTER_DEFAULT: NodeId = NodeId(0x7F);

    /// Checks that `raw` is a valid node id (1..=127).
    pub const fn new(raw: u8) -> Result<Self, InvalidNodeId> {
        if raw >= 1 && raw <= 0x7F {
            Ok(Self(raw))
        } else {
            Err(InvalidNodeId(raw))
        }
    }

    /// The raw id, 1..=127.
    pub const fn get(self) -> u8 {
        self.0
    }
}

impl fmt::Display for NodeId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.0)
    }
}

/// A received frame that is dropped: which frame, and why.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("dropped frame COB-ID {cob_id:#05x} DLC {dlc}: {kind}")]
pub struct FrameError {
    /// The frame's 11-bit identifier.
    pub cob_id: u16,
    /// The frame's data length code.
    pub dlc: u8,
    /// Why it is dropped.
    pub kind: FrameErrorKind,
}

/// Why a frame is dropped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum FrameErrorKind {
    /// The COB-ID is not part of the implemented subset (e.g. TIME, LSS, node id 0).
    #[error("unknown COB-ID (not in the implemented CANopen subset)")]
    UnknownCobId,
    /// The data length does not match the object.
    #[error("{object} needs DLC {min}..={max}")]
    WrongDlc {
        /// The object the COB-ID names.
        object: &'static str,
        /// Smallest accepted DLC.
        min: u8,
        /// Largest accepted DLC.
        max: u8,
    },
    /// A field holds a value the protocol or the drive does not accept.
    #[error("{field} = {value} is out of range")]
    OutOfRange {
        /// The field.
        field: &'static str,
        /// The value received.
        value: i64,
    },
    /// The PDO exists in CiA 301 but this drive maps nothing to it.
    #[error("{object} is not mapped by this drive")]
    NotMapped {
        /// The PDO.
        object: &'static str,
    },
    /// The frame is valid but not accepted in the receiver's present NMT state.
    #[error("{object} is not processed in NMT state {state}")]
    WrongNmtState {
        /// The object.
        object: &'static str,
        /// The receiver's NMT state.
        state: NmtState,
    },
    /// A remote, extended (29-bit) or error frame; the bridge uses CAN 2.0A data frames only.
    #[error("remote, extended or error frames are not used by this protocol")]
    UnsupportedFormat,
}

impl FrameError {
    pub(crate) const fn new(frame: &CanFrame, kind: FrameErrorKind) -> Self {
        Self {
            cob_id: frame.id,
            dlc: frame.dlc,
            kind,
        }
    }
}

/// NMT node control command specifiers (CiA 301 §7.2.8.3.1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum NmtCommand {
    /// Start remote node: to Operational.
    Start,
    /// Stop remote node: to Stopped.
    Stop,
    /// Enter pre-operational.
    EnterPreOperational,
    /// Reset node (application and communication parameters).
    ResetNode,
    /// Reset communication (communication parameters only).
    ResetCommunication,
}

impl NmtCommand {
    /// The command specifier byte.
    pub const fn to_u8(self) -> u8 {
        match self {
            Self::Start => 0x01,
            Self::Stop => 0x02,
            Self::EnterPreOperational => 0x80,
            Self::ResetNode => 0x81,
            Self::ResetCommunication => 0x82,
        }
    }

    /// Parses a command specifier byte.
    pub const fn from_u8(raw: u8) -> Option<Self> {
        match raw {
            0x01 => Some(Self::Start),
            0x02 => Some(Self::Stop),
            0x80 => Some(Self::EnterPreOperational),
            0x81 => Some(Self::ResetNode),
            0x82 => Some(Self::ResetCommunication),
            _ => None,
        }
    }
}

/// NMT state as reported in heartbeat frames (CiA 301 §7.2.8.3.2.1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum NmtState {
    /// Initialising; a heartbeat with this state is the boot-up message.
    BootUp,
    /// Stopped: only NMT and heartbeat.
    Stopped,
    /// Operational: PDOs are exchanged.
    Operational,
    /// Pre-operational: SDO, SYNC, EMCY, heartbeat; no PDOs.
    PreOperational,
}

impl NmtState {
    /// The heartbeat state byte.
    pub const fn to_u8(self) -> u8 {
        match self {
            Self::BootUp => 0x00,
            Self::Stopped => 0x04,
            Self::Operational => 0x05,
            Self::PreOperational => 0x7F,
        }
    }

    /// Parses a heartbeat state byte.
    pub const fn from_u8(raw: u8) -> Option<Self> {
        match raw {
            0x00 => Some(Self::BootUp),
            0x04 => Some(Self::Stopped),
            0x05 => Some(Self::Operational),
            0x7F => Some(Self::PreOperational),
            _ => None,
        }
    }
}

impl fmt::Display for NmtState {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::BootUp => "boot-up",
            Self::Stopped => "stopped",
            Self::Operational => "operational",
            Self::PreOperational => "pre-operational",
        })
    }
}

/// An EMCY message's payload (CiA 301 §7.2.7.3.1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Emergency {
    /// Emergency error code; `0x0000` means "error reset or no error".
    pub error_code: u16,
    /// Copy of the error register 0x1001.
    pub error_register: u8,
    /// Manufacturer-specific bytes (see `docs/can.md`).
    pub manufacturer: [u8; 5],
}

/// Emergency error codes used by the simulated drive.
pub mod emcy_code {
    /// Error reset or no error.
    pub const NO_ERROR: u16 = 0x0000;
    /// Generic error.
    pub const GENERIC: u16 = 0x1000;
    /// Life guard or heartbeat error (the master's heartbeat was lost).
    pub const HEARTBEAT: u16 = 0x8130;
    /// RPDO timeout.
    pub const RPDO_TIMEOUT: u16 = 0x8250;
    /// Sync controller error (CiA 402): the SYNC stopped arriving.
    pub const SYNC_LOSS: u16 = 0x8700;
}

/// An SDO abort code (CiA 301 §7.2.4.3.17). Unknown codes are kept as received.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct AbortCode(pub u32);

impl AbortCode {
    /// Client/server command specifier not valid or unknown (also: segmented/block transfer).
    pub const UNKNOWN_COMMAND: Self = Self(0x0504_0001);
    /// Unsupported access to an object.
    pub const UNSUPPORTED_ACCESS: Self = Self(0x0601_0000);
    /// Attempt to read a write-only object.
    pub const WRITE_ONLY: Self = Self(0x0601_0001);
    /// Attempt to write a read-only object.
    pub const READ_ONLY: Self = Self(0x0601_0002);
    /// Object does not exist in the object dictionary.
    pub const NO_OBJECT: Self = Self(0x0602_0000);
    /// Data type does not match, length of service parameter does not match.
    pub const LENGTH_MISMATCH: Self = Self(0x0607_0010);
    /// Data type does not match, length of service parameter too high.
    pub const LENGTH_TOO_HIGH: Self = Self(0x0607_0012);
    /// Data type does not match, length of service parameter too low.
    pub const LENGTH_TOO_LOW: Self = Self(0x0607_0013);
    /// Sub-index does not exist.
    pub const NO_SUB_INDEX: Self = Self(0x0609_0011);
    /// Invalid value for parameter (download only).
    pub const INVALID_VALUE: Self = Self(0x0609_0030);
    /// Value of parameter written too high (download only).
    pub const VALUE_TOO_HIGH: Self = Self(0x0609_0031);
    /// Value of parameter written too low (download only).
    pub const VALUE_TOO_LOW: Self = Self(0x0609_0032);
    /// General error.
    pub const GENERAL: Self = Self(0x0800_0000);
    /// Data cannot be transferred or stored because of the present device state.
    pub const DEVICE_STATE: Self = Self(0x0800_0022);

    /// CiA 301's description of the code, or "unknown abort code".
    pub const fn describe(self) -> &'static str {
        match self.0 {
            0x0503_0000 => "toggle bit not alternated",
            0x0504_0000 => "SDO protocol timed out",
            0x0504_0001 => "client/server command specifier not valid or unknown",
            0x0601_0000 => "unsupported access to an object",
            0x0601_0001 => "attempt to read a write only object",
            0x0601_0002 => "attempt to write a read only object",
            0x0602_0000 => "object does not exist in the object dictionary",
            0x0607_0010 => "data type does not match, length of service parameter does not match",
            0x0607_0012 => "data type does not match, length of service parameter too high",
            0x0607_0013 => "data type does not match, length of service parameter too low",
            0x0609_0011 => "sub-index does not exist",
            0x0609_0030 => "invalid value for parameter",
            0x0609_0031 => "value of parameter written too high",
            0x0609_0032 => "value of parameter written too low",
            0x0800_0000 => "general error",
            0x0800_0020 => "data cannot be transferred or stored to the application",
            0x0800_0022 => {
                "data cannot be transferred or stored because of the present device state"
            }
            _ => "unknown abort code",
        }
    }
}

impl fmt::Display for AbortCode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:#010x} ({})", self.0, self.describe())
    }
}

/// An SDO request, client (master) to server (drive), COB-ID `0x600 + node`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum SdoRequest {
    /// Expedited initiate download (write up to 4 bytes).
    Download {
        /// Object index.
        index: u16,
        /// Sub-index.
        sub: u8,
        /// Data, little-endian; bytes past `size` are ignored.
        data: [u8; 4],
        /// Number of valid bytes (1..=4), `None` if the client did not indicate it.
        size: Option<u8>,
    },
    /// Initiate upload (read).
    Upload {
        /// Object index.
        index: u16,
        /// Sub-index.
        sub: u8,
    },
    /// Abort transfer.
    Abort {
        /// Object index.
        index: u16,
        /// Sub-index.
        sub: u8,
        /// Why.
        code: AbortCode,
    },
    /// A segmented, block or unknown transfer this server does not implement; it answers
    /// with [`AbortCode::UNKNOWN_COMMAND`].
    Unsupported {
        /// The command byte received.
        command: u8,
        /// Object index.
        index: u16,
        /// Sub-index.
        sub: u8,
    },
}

/// An SDO response, server (drive) to client (master), COB-ID `0x580 + node`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum SdoResponse {
    /// Initiate download response (write acknowledged).
    DownloadAck {
        /// Object index.
        index: u16,
        /// Sub-index.
        sub: u8,
    },
    /// Expedited initiate upload response.
    Upload {
        /// Object index.
        index: u16,
        /// Sub-index.
        sub: u8,
        /// Data, little-endian; bytes past `size` are zero.
        data: [u8; 4],
        /// Number of valid bytes (1..=4).
        size: u8,
    },
    /// Abort transfer.
    Abort {
        /// Object index.
        index: u16,
        /// Sub-index.
        sub: u8,
        /// Why.
        code: AbortCode,
    },
    /// A segmented or block response this client does not implement.
    Unsupported {
        /// The command byte received.
        command: u8,
        /// Object index.
        index: u16,
        /// Sub-index.
        sub: u8,
    },
}

/// Receive PDOs (master to drive) of the fixed mapping in `docs/can.md`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum RxPdo {
    /// RPDO1 `0x200 + node`, DLC 2: controlword 0x6040.
    Controlword {
        /// CiA 402 controlword.
        controlword: u16,
    },
    /// RPDO2 `0x300 + node`, DLC 8: direct voltage command 0x2000:1/2.
    Voltage {
        /// d-axis voltage \[mV\].
        ud_mv: i32,
        /// q-axis voltage \[mV\].
        uq_mv: i32,
    },
    /// RPDO3 `0x400 + node`, DLC 3: target torque 0x6071 and mode of operation 0x6060.
    TorqueMode {
        /// Target torque [per-mille of rated torque/force].
        target_torque_permille: i16,
        /// Mode of operation.
        mode: i8,
    },
    /// RPDO4 `0x500 + node`, DLC 4: target position 0x607A (the controller's reference).
    TargetPosition {
        /// Target position \[counts\], scaled like 0x6064 (low 32 bits).
        target_position_counts: i32,
    },
}

/// Transmit PDOs (drive to master) of the fixed mapping in `docs/can.md`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum TxPdo {
    /// TPDO1 `0x180 + node`, DLC 6: statusword 0x6041, position actual 0x6064.
    StatusPosition {
        /// CiA 402 statusword.
        statusword: u16,
        /// Position actual value \[counts\].
        position_counts: i32,
    },
    /// TPDO2 `0x280 + node`, DLC 8: velocity 0x606C, currents 0x2001:1/2.
    VelocityCurrent {
        /// Velocity actual value [counts/s].
        velocity_counts_per_s: i32,
        /// d-axis current [per-mille of rated current].
        current_d_permille: i16,
        /// q-axis current [per-mille of rated current].
        current_q_permille: i16,
    },
    /// TPDO3 `0x380 + node`, DLC 3: modes of operation display 0x6061, error code 0x603F.
    ModeError {
        /// Mode of operation the drive runs.
        mode_display: i8,
        /// Last error code (0 = none).
        error_code: u16,
    },
}

/// Who an NMT command addresses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum NmtTarget {
    /// Node id 0: every node.
    All,
    /// One node.
    Node(NodeId),
}

impl NmtTarget {
    /// Whether a node with id `node` must act on the command.
    pub fn addresses(self, node: NodeId) -> bool {
        match self {
            Self::All => true,
            Self::Node(target) => target == node,
        }
    }
}

/// One CANopen message of the implemented subset.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Message {
    /// NMT node control, COB-ID 0x000, DLC 2.
    Nmt {
        /// Command.
        command: NmtCommand,
        /// Addressed node(s).
        target: NmtTarget,
    },
    /// SYNC, COB-ID 0x080, DLC 0 (no counter) or 1 (counter 1..=240).
    Sync {
        /// SYNC counter, if the producer sends one.
        counter: Option<u8>,
    },
    /// EMCY, COB-ID `0x080 + node`, DLC 8.
    Emcy {
        /// Producer.
        node: NodeId,
        /// Payload.
        emcy: Emergency,
    },
    /// Heartbeat (or boot-up, state [`NmtState::BootUp`]), COB-ID `0x700 + node`, DLC 1.
    Heartbeat {
        /// Producer.
        node: NodeId,
        /// Producer's NMT state.
        state: NmtState,
    },
    /// SDO request to a node's server, COB-ID `0x600 + node`, DLC 8.
    SdoRequest {
        /// Server node.
        node: NodeId,
        /// Request.
        request: SdoRequest,
    },
    /// SDO response from a node's server, COB-ID `0x580 + node`, DLC 8.
    SdoResponse {
        /// Server node.
        node: NodeId,
        /// Response.
        response: SdoResponse,
    },
    /// Receive PDO (to the drive).
    Rpdo {
        /// Receiving drive.
        node: NodeId,
        /// Content.
        pdo: RxPdo,
    },
    /// Transmit PDO (from the drive).
    Tpdo {
        /// Sending drive.
        node: NodeId,
        /// Content.
        pdo: TxPdo,
    },
}

/// Highest SYNC counter value (CiA 301: 1..=240).
pub const MAX_SYNC_COUNTER: u8 = 240;

#[cfg(test)]
mod tests {
    use super::*;

    fn node(raw: u8) -> NodeId {
        NodeId::new(raw).unwrap()
    }

    #[test]
    fn frames_of_the_predefined_connection_set_have_cia301_cob_ids() {
        let n = node(5);
        let cases = [
            (Message::Sync { counter: None }.encode(), 0x080, 0),
            (
                Message::Heartbeat {
                    node: n,
                    state: NmtState::BootUp,
                }
                .encode(),
                0x705,
                1,
            ),
            (
                Message::SdoRequest {
                    node: n,
                    request: SdoRequest::Upload {
                        index: 0x6041,
                        sub: 0,
                    },
                }
                .encode(),
                0x605,
                8,
            ),
            (
                Message::Tpdo {
                    node: n,
                    pdo: TxPdo::StatusPosition {
                        statusword: 0x0237,
                        position_counts: -1,
                    },
                }
                .encode(),
                0x185,
                6,
            ),
        ];
        for (frame, id, dlc) in cases {
            assert_eq!((frame.id(), frame.dlc()), (id, dlc), "{frame}");
        }
    }

    #[test]
    fn expedited_sdo_command_bytes_match_cia301() {
        let n = node(1);
        let write_u16 = Message::SdoRequest {
            node: n,
            request: SdoRequest::Download {
                index: 0x1017,
                sub: 0,
                data: [0xE8, 0x03, 0, 0],
                size: Some(2),
            },
        }
        .encode();
        assert_eq!(
            write_u16.data(),
            &[0x2B, 0x17, 0x10, 0x00, 0xE8, 0x03, 0, 0]
        );
        let read_u32 = Message::SdoResponse {
            node: n,
            response: SdoResponse::Upload {
                index: 0x1000,
                sub: 0,
                data: [0x92, 0x01, 0x02, 0x00],
                size: 4,
            },
        }
        .encode();
        assert_eq!(read_u32.data()[0], 0x43);
        let read_u8 = Message::SdoResponse {
            node: n,
            response: SdoResponse::Upload {
                index: 0x1001,
                sub: 0,
                data: [0x11, 0, 0, 0],
                size: 1,
            },
        }
        .encode();
        assert_eq!(read_u8.data()[0], 0x4F);
    }

    #[test]
    fn decode_errors_name_cob_id_and_dlc() {
        let short_rpdo = CanFrame::new(0x305, &[1, 2, 3]).unwrap();
        let err = Message::decode(&short_rpdo).unwrap_err();
        assert_eq!((err.cob_id, err.dlc), (0x305, 3));
        let text = err.to_string();
        assert!(text.contains("0x305") && text.contains("DLC 3") && text.contains("RPDO2"));
        let time = CanFrame::new(0x100, &[0; 6]).unwrap();
        assert_eq!(
            Message::decode(&time).unwrap_err().kind,
            FrameErrorKind::UnknownCobId
        );
        let bad_sync = CanFrame::new(0x080, &[0]).unwrap();
        assert!(matches!(
            Message::decode(&bad_sync).unwrap_err().kind,
            FrameErrorKind::OutOfRange { .. }
        ));
    }

    #[test]
    fn frame_constructor_rejects_extended_ids_and_long_payloads() {
        assert!(matches!(
            CanFrame::new(0x800, &[]),
            Err(FrameBuildError::IdTooLarge { id: 0x800 })
        ));
        assert!(matches!(
            CanFrame::new(0x1, &[0; 9]),
            Err(FrameBuildError::TooLong { len: 9, .. })
        ));
        assert_eq!(
            CanFrame::new(0x123, &[0xDE, 0xAD]).unwrap().to_string(),
            "123#DEAD"
        );
    }
}
