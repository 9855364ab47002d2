//! A thin SocketCAN transport: opens a raw CAN socket, converts frames, names failures.
//!
//! The socket is non-blocking; [`SocketCanBus::recv`] returns `Ok(None)` when nothing is
//! waiting and [`SocketCanBus::recv_timeout`] waits at most the given time. Every error
//! names the interface and says what to do for the common cases: the interface does not
//! exist (ENODEV), is down (ENETDOWN, or IFF_UP clear in `/sys/class/net/IF/flags` at
//! open), the process lacks permission (EPERM/EACCES), or the kernel has no SocketCAN.
//! Received remote, extended and error frames are reported as
//! [`RecvError::Unsupported`] so the caller can count and drop them.

use std::io;
use std::os::fd::AsRawFd;
use std::time::Duration;

use socketcan::{
    CanFrame as SocketFrame, CanSocket, EmbeddedFrame, Id, ShouldRetry, Socket, StandardId,
};

use crate::bus::CanTransport;
use crate::frame::CanFrame;

/// ARPHRD_CAN, the link type of CAN interfaces in `/sys/class/net/IF/type`.
const ARPHRD_CAN: u32 = 280;
/// IFF_UP in `/sys/class/net/IF/flags`.
const IFF_UP: u32 = 0x1;

/// Why a CAN interface cannot be opened.
#[derive(Debug, thiserror::Error)]
pub enum OpenError {
    /// No such interface.
    #[error("CAN interface {iface} does not exist (for a virtual bus: `ip link add dev {iface} type vcan && ip link set {iface} up`)")]
    Missing {
        /// Interface name.
        iface: String,
    },
    /// The interface exists but is down.
    #[error("CAN interface {iface} is down (bring it up: `ip link set {iface} up`, with a bitrate for real hardware)")]
    Down {
        /// Interface name.
        iface: String,
    },
    /// The process may not open raw CAN sockets on it.
    #[error("no permission to open CAN interface {iface} (needs root or CAP_NET_RAW)")]
    Permission {
        /// Interface name.
        iface: String,
    },
    /// The interface is not a CAN interface.
    #[error("interface {iface} is not a CAN interface (link type {link_type}, CAN is 280)")]
    NotCan {
        /// Interface name.
        iface: String,
        /// Its link type.
        link_type: u32,
    },
    /// The kernel cannot create CAN sockets.
    #[error("cannot open CAN interface {iface}: this kernel has no SocketCAN support (load the can and can_raw modules)")]
    NoKernelSupport {
        /// Interface name.
        iface: String,
    },
    /// Anything else.
    #[error("cannot open CAN interface {iface}: {source}")]
    Other {
        /// Interface name.
        iface: String,
        /// Cause.
        source: io::Error,
    },
}

/// Why a frame could not be sent.
#[derive(Debug, thiserror::Error)]
pub enum SendError {
    /// The interface went down.
    #[error("CAN interface {iface} is down (bring it up: `ip link set {iface} up`)")]
    Down {
        /// Interface name.
        iface: String,
    },
    /// The interface disappeared.
    #[error("CAN interface {iface} disappeared")]
    Missing {
        /// Interface name.
        iface: String,
    },
    /// Transmit queue full (ENOBUFS/EAGAIN): the bus is overloaded or nobody ACKs; the
    /// frame was not sent and may be retried.
    #[error("CAN interface {iface}: transmit queue full (bus overloaded or no other node acknowledging)")]
    QueueFull {
        /// Interface name.
        iface: String,
    },
    /// Permission lost.
    #[error("no permission to send on CAN interface {iface}")]
    Permission {
        /// Interface name.
        iface: String,
    },
    /// Anything else.
    #[error("sending on CAN interface {iface} failed: {source}")]
    Other {
        /// Interface name.
        iface: String,
        /// Cause.
        source: io::Error,
    },
}

/// Why nothing usable was received.
#[derive(Debug, thiserror::Error)]
pub enum RecvError {
    /// The interface went down.
    #[error("CAN interface {iface} is down (bring it up: `ip link set {iface} up`)")]
    Down {
        /// Interface name.
        iface: String,
    },
    /// The interface disappeared.
    #[error("CAN interface {iface} disappeared")]
    Missing {
        /// Interface name.
        iface: String,
    },
    /// A frame of a kind the protocol does not use; count it
    /// ([`crate::diag::DropReason::UnsupportedFormat`]) and go on. Carries no interface
    /// name so that a flood of them does not allocate.
    #[error("dropped {kind} frame with id {raw_id:#x}")]
    Unsupported {
        /// `remote`, `extended` or `error`.
        kind: &'static str,
        /// Its identifier (11 or 29 bits; error class for error frames).
        raw_id: u32,
    },
    /// Anything else.
    #[error("receiving on CAN interface {iface} failed: {source}")]
    Other {
        /// Interface name.
        iface: String,
        /// Cause.
        source: io::Error,
    },
}

/// The errno classes the messages distinguish.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Errno {
    Missing,
    Down,
    Permission,
    NoKernelSupport,
    QueueFull,
    Other,
}

fn classify(err: &io::Error) -> Errno {
    match err.raw_os_error() {
        Some(libc::ENODEV | libc::ENXIO) => Errno::Missing,
        Some(libc::ENETDOWN) => Errno::Down,
        Some(libc::EPERM | libc::EACCES) => Errno::Permission,
        Some(libc::EAFNOSUPPORT | libc::EPROTONOSUPPORT) => Errno::NoKernelSupport,
        Some(libc::ENOBUFS) => Errno::QueueFull,
        _ if err.kind() == io::ErrorKind::WouldBlock => Errno::QueueFull,
        _ => Errno::Other,
    }
}

fn open_error(iface: &str, source: io::Error) -> OpenError {
    let iface = iface.to_owned();
    match classify(&source) {
        Errno::Missing => OpenError::Missing { iface },
        Errno::Down => OpenError::Down { iface },
        Errno::Permission => OpenError::Permission { iface },
        Errno::NoKernelSupport => OpenError::NoKernelSupport { iface },
        Errno::QueueFull | Errno::Other => OpenError::Other { iface, source },
    }
}

fn send_error(iface: &str, source: io::Error) -> SendError {
    let iface = iface.to_owned();
    match classify(&source) {
        Errno::Missing => SendError::Missing { iface },
        Errno::Down => SendError::Down { iface },
        Errno::Permission => SendError::Permission { iface },
        Errno::QueueFull => SendError::QueueFull { iface },
        Errno::NoKernelSupport | Errno::Other => SendError::Other { iface, source },
    }
}

fn recv_error(iface: &str, source: io::Error) -> RecvError {
    let iface = iface.to_owned();
    match classify(&source) {
        Errno::Missing => RecvError::Missing { iface },
        Errno::Down => RecvError::Down { iface },
        _ => RecvError::Other { iface, source },
    }
}

/// Reads a `/sys/class/net/IF/*` number (decimal or `0x` hex); `None` if unavailable.
fn sysfs_number(iface: &str, attribute: &str) -> Option<u32> {
    let text = std::fs::read_to_string(format!("/sys/class/net/{iface}/{attribute}")).ok()?;
    let text = text.trim();
    match text.strip_prefix("0x") {
        Some(hex) => u32::from_str_radix(hex, 16).ok(),
        None => text.parse().ok(),
    }
}

/// Converts a frame read from SocketCAN.
fn from_socket_frame(frame: &SocketFrame) -> Result<CanFrame, RecvError> {
    let unsupported = |kind, raw_id| RecvError::Unsupported { kind, raw_id };
    match frame {
        SocketFrame::Data(data) => match data.id() {
            Id::Standard(id) => CanFrame::new(id.as_raw(), data.data())
                .map_err(|_| unsupported("oversized", u32::from(id.as_raw()))),
            Id::Extended(id) => Err(unsupported("extended", id.as_raw())),
        },
        SocketFrame::Remote(remote) => Err(unsupported("remote", id_raw(remote.id()))),
        SocketFrame::Error(error) => Err(unsupported("error", id_raw(error.id()))),
    }
}

fn id_raw(id: Id) -> u32 {
    match id {
        Id::Standard(id) => u32::from(id.as_raw()),
        Id::Extended(id) => id.as_raw(),
    }
}

/// Converts a frame for SocketCAN. Cannot fail for a valid [`CanFrame`]; the `Option`s
/// of the socketcan API are mapped to an error instead of unwrapped.
fn to_socket_frame(frame: &CanFrame) -> Option<SocketFrame> {
    let id = StandardId::new(frame.id())?;
    SocketFrame::new(id, frame.data())
}

/// What [`SocketCanBus::wait_readable`] found readable.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Ready {
    /// A frame can be read.
    pub bus: bool,
    /// The other descriptor.
    pub other: bool,
}

/// A raw CAN socket bound to one interface.
#[derive(Debug)]
pub struct SocketCanBus {
    socket: CanSocket,
    iface: String,
}

impl SocketCanBus {
    /// Opens `iface` (e.g. `vcan0`, `can0`) non-blocking. Fails with a message naming the
    /// interface if it is missing, down, not CAN, or not permitted.
    pub fn open(iface: &str) -> Result<Self, OpenError> {
        // An interface name is at most 15 bytes and never a path.
        if iface.is_empty() || iface.len() > 15 || iface.contains(['/', '\0']) {
            return Err(OpenError::Missing {
                iface: iface.to_owned(),
            });
        }
        let socket = CanSocket::open(iface).map_err(|e| open_error(iface, e))?;
        socket
            .set_nonblocking(true)
            .map_err(|e| open_error(iface, e))?;
        // Opening succeeds on a down interface; sysfs tells us now rather than at the
        // first write. Without sysfs (unusual sandboxes) the checks are skipped.
        if let Some(link_type) = sysfs_number(iface, "type") {
            if link_type != ARPHRD_CAN {
                return Err(OpenError::NotCan {
                    iface: iface.to_owned(),
                    link_type,
                });
            }
        }
        if let Some(flags) = sysfs_number(iface, "flags") {
            if flags & IFF_UP == 0 {
                return Err(OpenError::Down {
                    iface: iface.to_owned(),
                });
            }
        }
        Ok(Self {
            socket,
            iface: iface.to_owned(),
        })
    }

    /// The interface name.
    pub fn iface(&self) -> &str {
        &self.iface
    }

    /// Waits up to `timeout` for a frame; `Ok(None)` if none came.
    ///
    /// Waits with `ppoll`, to the nanosecond: socketcan's `read_frame_timeout` polls with
    /// millisecond resolution, so a sub-millisecond wait there would not wait at all and a
    /// bridge loop would spin a core.
    pub fn recv_timeout(&mut self, timeout: Duration) -> Result<Option<CanFrame>, RecvError> {
        if !self.wait_readable(None, timeout)?.bus {
            return Ok(None);
        }
        self.read_ready()
    }

    /// Waits up to `timeout` until a frame can be read or `also` (another descriptor, such
    /// as an iceoryx2 listener's) is readable, whichever comes first; reads nothing. A
    /// signal ends the wait early with neither ready.
    ///
    /// Waits with `ppoll`, to the nanosecond (see [`recv_timeout`](Self::recv_timeout)).
    pub fn wait_readable(&self, also: Option<i32>, timeout: Duration) -> Result<Ready, RecvError> {
        let mut fds = [
            libc::pollfd {
                fd: self.socket.as_raw_fd(),
                events: libc::POLLIN,
                revents: 0,
            },
            libc::pollfd {
                fd: also.unwrap_or(-1),
                events: libc::POLLIN,
                revents: 0,
            },
        ];
        let n_fds = if also.is_some() { 2 } else { 1 };
        // This socket's fd and the caller's are open while it waits.
        let ready = runtime::clock::poll_fds(&mut fds[..n_fds], timeout)
            .map_err(|err| recv_error(&self.iface, err))?;
        let readable =
            |fd: &libc::pollfd| fd.revents & (libc::POLLIN | libc::POLLERR | libc::POLLHUP) != 0;
        Ok(Ready {
            bus: ready > 0 && readable(&fds[0]),
            other: ready > 0 && also.is_some() && readable(&fds[1]),
        })
    }

    /// Reads the frame [`wait_readable`](Self::wait_readable) found; `Ok(None)` if it was
    /// gone.
    fn read_ready(&mut self) -> Result<Option<CanFrame>, RecvError> {
        match self.socket.read_frame() {
            Ok(frame) => from_socket_frame(&frame).map(Some),
            Err(e) if e.kind() == io::ErrorKind::TimedOut || e.should_retry() => Ok(None),
            Err(e) => Err(recv_error(&self.iface, e)),
        }
    }

    /// Sends `frame`; a full transmit queue (a bus busier than the socket buffer) is
    /// retried every 20 us for up to 10 ms before it is an error.
    pub fn send_retrying(&mut self, frame: &CanFrame) -> Result<(), SendOrRecvError> {
        let mut tries = 0u32;
        loop {
            match self.send(frame) {
                Err(SendOrRecvError::Send(SendError::QueueFull { .. })) if tries < 500 => {
                    tries += 1;
                    std::thread::sleep(Duration::from_micros(20));
                }
                result => return result,
            }
        }
    }
}

impl CanTransport for SocketCanBus {
    type Error = SendOrRecvError;

    fn send(&mut self, frame: &CanFrame) -> Result<(), SendOrRecvError> {
        let Some(socket_frame) = to_socket_frame(frame) else {
            return Err(SendOrRecvError::Send(SendError::Other {
                iface: self.iface.clone(),
                source: io::Error::new(io::ErrorKind::InvalidInput, "frame not representable"),
            }));
        };
        self.socket
            .write_frame(&socket_frame)
            .map_err(|e| SendOrRecvError::Send(send_error(&self.iface, e)))
    }

    fn recv(&mut self) -> Result<Option<CanFrame>, SendOrRecvError> {
        match self.socket.read_frame() {
            Ok(frame) => from_socket_frame(&frame)
                .map(Some)
                .map_err(SendOrRecvError::Recv),
            Err(e) if e.should_retry() => Ok(None),
            Err(e) => Err(SendOrRecvError::Recv(recv_error(&self.iface, e))),
        }
    }
}

/// A send or receive failure of [`SocketCanBus`] through [`CanTransport`].
#[derive(Debug, thiserror::Error)]
pub enum SendOrRecvError {
    /// Sending failed.
    #[error(transparent)]
    Send(SendError),
    /// Receiving failed.
    #[error(transparent)]
    Recv(RecvError),
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn missing_interface_is_named_in_the_error() {
        let err = SocketCanBus::open("ghnocan9").unwrap_err();
        // Without CAN in the kernel the name lookup still fails first with ENODEV.
        assert!(matches!(err, OpenError::Missing { .. }), "{err:?}");
        assert!(err.to_string().contains("ghnocan9"));
        assert!(matches!(
            SocketCanBus::open("../etc").unwrap_err(),
            OpenError::Missing { .. }
        ));
    }

    #[test]
    fn errno_values_map_to_messages_that_name_the_interface() {
        let cases = [
            (libc::ENODEV, "does not exist"),
            (libc::ENETDOWN, "is down"),
            (libc::EPERM, "no permission"),
            (libc::EACCES, "no permission"),
            (libc::EAFNOSUPPORT, "no SocketCAN support"),
        ];
        for (errno, text) in cases {
            let message = open_error("can7", io::Error::from_raw_os_error(errno)).to_string();
            assert!(
                message.contains("can7") && message.contains(text),
                "{message}"
            );
        }
        let full = send_error("can7", io::Error::from_raw_os_error(libc::ENOBUFS));
        assert!(matches!(full, SendError::QueueFull { .. }));
        let down = recv_error("can7", io::Error::from_raw_os_error(libc::ENETDOWN));
        assert!(down.to_string().contains("can7 is down"));
    }

    #[test]
    fn frames_convert_to_and_from_socketcan() {
        let frame = CanFrame::new(0x7FF, &[1, 2, 3, 4, 5, 6, 7, 8]).unwrap();
        let socket_frame = to_socket_frame(&frame).unwrap();
        assert_eq!(from_socket_frame(&socket_frame).unwrap(), frame);
        let remote = SocketFrame::new_remote(StandardId::new(0x701).unwrap(), 1).unwrap();
        assert!(matches!(
            from_socket_frame(&remote),
            Err(RecvError::Unsupported {
                kind: "remote",
                raw_id: 0x701,
                ..
            })
        ));
        let extended =
            SocketFrame::new(socketcan::ExtendedId::new(0x1234_5678).unwrap(), &[]).unwrap();
        assert!(matches!(
            from_socket_frame(&extended),
            Err(RecvError::Unsupported {
                kind: "extended",
                ..
            })
        ));
    }
}
