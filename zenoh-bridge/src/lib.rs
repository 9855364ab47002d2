//! gantry-hil across hosts: the Zenoh bridge of an instance's Samples and Commands.
//!
//! Two sides, one process each, talking over one Zenoh session pair:
//!
//! - the **plant side** ([`plant_side`], `hil-zenoh plant`) runs on the plant's host and
//!   joins the plant's instance as the remote controllers, like an SDK controller: one
//!   sample-board reader and the writer of the command board of each remote controller id,
//!   so the plant's board limits, start handshake and id binding apply to it as to local
//!   controllers. It puts every Sample on Zenoh and posts each Command that comes back on
//!   the board of its controller id;
//! - the **controller side** ([`controller_side`], `hil-zenoh controller`) runs on the
//!   controller's host. It fetches the run's scenario from the plant side, creates an
//!   iceoryx2 instance of its own (as the CAN master role does) and starts the remote
//!   controllers on it: ours (`hil controller`) or the user's SDK programs. It is the plant
//!   there: Samples from Zenoh are posted on its sample board; the Commands the controllers
//!   post on their command boards go back.
//!
//! The payloads are the wire types' bytes (`runtime::wire::as_bytes`/`from_bytes`) on the
//! key expressions of [`keys`]. Liveliness tokens tell each side that the other is there:
//! the plant side lets the plant start only when every remote controller is connected on
//! the far side, and it leaves with an error when one disappears, which the plant then
//! sees as it sees a local controller that dies.
#![deny(missing_docs)]

pub mod cli;
pub mod controller_side;
pub mod keys;
pub mod plant_side;
pub mod session;
pub mod shm;

/// Why a bridge side cannot go on.
#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    /// Zenoh failed (opening the session, declaring, putting).
    #[error("zenoh: {what}: {message}")]
    Zenoh {
        /// What was being done.
        what: String,
        /// Zenoh's error.
        message: String,
    },
    /// Shared memory failed.
    #[error(transparent)]
    Ipc(#[from] runtime::ipc::IpcError),
    /// The scenario is unusable for a bridge.
    #[error("{0}")]
    Scenario(String),
    /// The other side or the plant did not show up or went away.
    #[error("{0}")]
    Peer(String),
    /// A controller process could not be started or failed.
    #[error("{0}")]
    Child(String),
}

/// A Zenoh error as a [`BridgeError`], saying what was being done.
pub(crate) fn zenoh_error(what: impl Into<String>) -> impl FnOnce(zenoh::Error) -> BridgeError {
    let what = what.into();
    move |e| BridgeError::Zenoh {
        what,
        message: e.to_string(),
    }
}
