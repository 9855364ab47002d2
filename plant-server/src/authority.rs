//! Who may command the plant. Each planned controller id has a command board with one writer
//! slot, so a process the run did not plan cannot post while the planned one is connected.
//! At the start handshake (all planned board writers connected, before cycle 0) the plant
//! takes the set of connected writers (the command publishers); if
//! the launcher named the pids it started, every one of them must be such a pid. From then
//! on a Command counts only if its publisher was in that set, and each controller id is
//! bound to the publisher that first sent for it: a publisher that joined later, or one
//! claiming a controller id bound to another publisher, or a Command on one controller's
//! board that claims another's id, is foreign.
//!
//! This is no defence against a process of the same user that wants to do harm (it can map
//! the shared memory itself); it rules out silent cross-talk: a second run, a stale
//! controller, a tool sending on the wrong instance.

use runtime::ipc::{Origin, PublisherInfo};

/// A command the plant does not take, and who sent it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum Foreign {
    /// The publisher was not connected at the start handshake.
    #[error("a publisher that was not connected at the start (pid {}) sent a command as controller {controller_id}", pid_text(*.pid))]
    UnknownPublisher {
        /// Claimed controller id.
        controller_id: u32,
        /// Sender's pid, if known.
        pid: Option<u32>,
    },
    /// A publisher the run did not start was connected at the handshake.
    #[error("a command publisher of pid {} is connected, but the run started {expected}", pid_text(*.pid))]
    Unplanned {
        /// Its pid, if known.
        pid: Option<u32>,
        /// The pids the run started, as text.
        expected: &'static str,
    },
    /// A Command read from one controller's board claims another controller id.
    #[error("pid {} posted a command as controller {controller_id} on the command board of controller {board}", pid_text(*.pid))]
    WrongBoard {
        /// Claimed controller id.
        controller_id: u32,
        /// The board it was on.
        board: u32,
        /// Writer's pid, if known.
        pid: Option<u32>,
    },
    /// The controller id is bound to another publisher.
    #[error("pid {} sent a command as controller {controller_id}, which is pid {}'s", pid_text(*.pid), pid_text(*.bound_pid))]
    Impersonation {
        /// Claimed controller id.
        controller_id: u32,
        /// Sender's pid, if known.
        pid: Option<u32>,
        /// The pid the id is bound to, if known.
        bound_pid: Option<u32>,
    },
}

fn pid_text(pid: Option<u32>) -> String {
    pid.map_or_else(|| "?".to_string(), |p| p.to_string())
}

/// The publishers allowed to command, and the controller ids bound to them.
#[derive(Debug, Clone, Default)]
pub struct Authority {
    allowed: Vec<PublisherInfo>,
    /// (controller id, publisher id, pid).
    bindings: Vec<(u32, u128, Option<u32>)>,
}

impl Authority {
    /// The handshake: `connected` publishers are allowed, except, when `expected_pids` is not
    /// empty, those whose pid is not in it (returned as foreign).
    pub fn handshake(connected: Vec<PublisherInfo>, expected_pids: &[u32]) -> (Self, Vec<Foreign>) {
        let mut allowed = Vec::new();
        let mut unplanned = Vec::new();
        for p in connected {
            if expected_pids.is_empty() || p.pid.is_some_and(|pid| expected_pids.contains(&pid)) {
                allowed.push(p);
            } else {
                unplanned.push(Foreign::Unplanned {
                    pid: p.pid,
                    expected: "other processes (plant-server --expect-pids)",
                });
            }
        }
        (
            Self {
                allowed,
                bindings: Vec::new(),
            },
            unplanned,
        )
    }

    /// Whether a command of `controller_id` from `origin` counts; binds the id to its
    /// publisher the first time.
    pub fn check(&mut self, controller_id: u32, origin: &Origin) -> Result<(), Foreign> {
        if let Some(board) = origin.board.filter(|&board| board != controller_id) {
            return Err(Foreign::WrongBoard {
                controller_id,
                board,
                pid: origin.pid,
            });
        }
        if !self
            .allowed
            .iter()
            .any(|p| p.publisher_id == origin.publisher_id)
        {
            return Err(Foreign::UnknownPublisher {
                controller_id,
                pid: origin.pid,
            });
        }
        match self.bindings.iter().find(|(id, _, _)| *id == controller_id) {
            Some((_, publisher_id, _)) if *publisher_id == origin.publisher_id => Ok(()),
            Some((_, _, bound_pid)) => Err(Foreign::Impersonation {
                controller_id,
                pid: origin.pid,
                bound_pid: *bound_pid,
            }),
            None => {
                self.bindings
                    .push((controller_id, origin.publisher_id, origin.pid));
                Ok(())
            }
        }
    }

    /// The pids of the allowed publishers (to name a dead one).
    pub fn pids(&self) -> impl Iterator<Item = u32> + '_ {
        self.allowed.iter().filter_map(|p| p.pid)
    }

    /// How many publishers the handshake allowed.
    pub fn len(&self) -> usize {
        self.allowed.len()
    }

    /// Whether the handshake allowed none.
    pub fn is_empty(&self) -> bool {
        self.allowed.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn publisher(id: u128, pid: u32) -> PublisherInfo {
        PublisherInfo {
            publisher_id: id,
            pid: Some(pid),
            board: None,
        }
    }

    fn origin(id: u128, pid: u32) -> Origin {
        Origin {
            publisher_id: id,
            node_id: id,
            pid: Some(pid),
            board: None,
        }
    }

    #[test]
    fn a_command_claiming_another_id_than_its_board_is_foreign() {
        let (mut authority, _) = Authority::handshake(vec![publisher(10, 100)], &[]);
        let on_board = |board| Origin {
            board: Some(board),
            ..origin(10, 100)
        };
        assert_eq!(authority.check(1, &on_board(1)), Ok(()));
        assert_eq!(
            authority.check(2, &on_board(1)),
            Err(Foreign::WrongBoard {
                controller_id: 2,
                board: 1,
                pid: Some(100)
            })
        );
    }

    #[test]
    fn publishers_of_the_handshake_command_and_bind_their_ids_others_are_foreign() {
        let (mut authority, unplanned) =
            Authority::handshake(vec![publisher(10, 100), publisher(20, 200)], &[]);
        assert!(unplanned.is_empty());
        assert_eq!(authority.check(1, &origin(10, 100)), Ok(()));
        assert_eq!(authority.check(2, &origin(20, 200)), Ok(()));
        // One bridge may serve several ids.
        assert_eq!(authority.check(3, &origin(20, 200)), Ok(()));
        assert_eq!(
            authority.check(1, &origin(20, 200)),
            Err(Foreign::Impersonation {
                controller_id: 1,
                pid: Some(200),
                bound_pid: Some(100)
            })
        );
        let late = authority.check(1, &origin(30, 300)).unwrap_err();
        assert!(late.to_string().contains("pid 300"), "{late}");
    }

    #[test]
    fn a_connected_publisher_the_launcher_did_not_start_is_foreign_at_the_handshake() {
        let (authority, unplanned) =
            Authority::handshake(vec![publisher(10, 100), publisher(20, 666)], &[100]);
        assert_eq!(authority.len(), 1);
        assert_eq!(unplanned.len(), 1);
        assert!(unplanned[0].to_string().contains("pid 666"));
    }
}
