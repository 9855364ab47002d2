//! Boards, the control path: the latest value only. The plant writes the sample board,
//! each controller its own command board. A board is an iceoryx2 blackboard (its one writer
//! slot, its readers, the nodes of its ports, its entry's type) and a lane (`super::lane`, a
//! seqlock in the instance's shared memory) that carries the value itself. A value carries
//! how many its writer has posted ([`Posted`]), so a reader takes a value as new only when
//! that count moved and counts the values it never saw (the count jumped): nothing is lost
//! unnoticed, while a late reader always gets the newest.

use core::time::Duration;

use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::reader::{EntryHandle, Reader, ReaderCreateError};
use iceoryx2::port::writer::{EntryHandleMut, Writer, WriterCreateError};
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::blackboard;

use super::lane::{Lane, LaneReader, LaneWriter};
use super::stream::Sender;
use super::{
    board_writers, instance_of, live_nodes, HilService, Inbox, IpcError, Origin, BOARD_KEY,
};
use crate::names::InstanceNames;
use crate::wire::{Command, Posted, PostedCommand, PostedSample, Sample};

/// The writer of a board.
pub struct BoardWriter<S: HilService, P: Posted> {
    lane: LaneWriter<P>,
    // The entry handle borrows the writer's shared state: it drops first. The entry is not
    // written: holding it proves the layout; the writer port is the board's one writer slot.
    _entry: EntryHandleMut<S, u64, P>,
    _writer: Writer<S, u64>,
    service: String,
    /// Values posted so far.
    pub n_posted: u64,
}

impl<S: HilService, P: Posted> BoardWriter<S, P> {
    pub(super) fn new(
        board: &blackboard::PortFactory<S, u64>,
        service: &str,
    ) -> Result<Self, IpcError> {
        let writer = board.writer_builder().create().map_err(|e| match e {
            WriterCreateError::ExceedsMaxSupportedWriters => IpcError::PortsExhausted {
                port: "board writer",
                service: service.to_string(),
                max: 1,
                holders: live_nodes(instance_of(service)),
            },
            e => IpcError::Port {
                port: "board writer",
                service: service.to_string(),
                source: Box::new(e),
            },
        })?;
        // The entry exists with the owner's type; another layout (same name, other size or
        // alignment) is not found.
        let entry = writer
            .entry::<P>(&BOARD_KEY)
            .map_err(|_| IpcError::WireLayout {
                service: service.to_string(),
            })?;
        Ok(Self {
            // Opened after the writer slot is ours: the lane has one writer.
            lane: LaneWriter::new(port_lane::<P>(service, true)?),
            _entry: entry,
            _writer: writer,
            service: service.to_string(),
            n_posted: 0,
        })
    }

    /// Posts `value`: readers see it (and its post count) from now on.
    #[inline]
    pub fn post(&mut self, value: &P::Value) {
        self.n_posted += 1;
        self.lane.write(&P::new(*value, self.n_posted));
    }

    /// Service name.
    pub fn service(&self) -> &str {
        &self.service
    }
}

/// How a value a reader took was posted.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Posting {
    /// Values posted since the last one taken that this reader never saw.
    pub skipped: u64,
    /// The post count went back: another writer posts on the board now.
    pub new_writer: bool,
}

/// A reader of a board with the last value it took.
pub struct BoardReader<S: HilService, P: Posted> {
    lane: LaneReader<P>,
    // The entry handle borrows the reader's shared state: it drops first. Holding it proves
    // the layout; the value comes from the lane.
    _entry: EntryHandle<S, u64, P>,
    /// The post count of the last value taken; `None` before the first.
    last_taken: Option<u64>,
    listener: Option<Listener<S>>,
    _reader: Reader<S, u64>,
    service: String,
    /// Values posted that this reader never took: a newer one had replaced them (a late
    /// reader). Counted from the first value taken on.
    pub n_skipped: u64,
}

impl<S: HilService, P: Posted> BoardReader<S, P> {
    pub(super) fn new(
        board: &blackboard::PortFactory<S, u64>,
        service: &str,
        listener: Option<Listener<S>>,
    ) -> Result<Self, IpcError> {
        let reader = board.reader_builder().create().map_err(|e| match e {
            ReaderCreateError::ExceedsMaxSupportedReaders => IpcError::PortsExhausted {
                port: "board reader",
                service: service.to_string(),
                max: board.static_config().max_readers(),
                holders: live_nodes(instance_of(service)),
            },
            e => IpcError::Port {
                port: "board reader",
                service: service.to_string(),
                source: Box::new(e),
            },
        })?;
        let entry = reader
            .entry::<P>(&BOARD_KEY)
            .map_err(|_| IpcError::WireLayout {
                service: service.to_string(),
            })?;
        Ok(Self {
            lane: LaneReader::new(port_lane::<P>(service, false)?),
            _entry: entry,
            last_taken: None,
            listener,
            _reader: reader,
            service: service.to_string(),
            n_skipped: 0,
        })
    }

    /// The newest value, if it is one this reader has not taken yet, and how it was
    /// posted. One atomic load when nothing changed.
    #[inline]
    pub fn try_take_posted(&mut self) -> Option<(P::Value, Posting)> {
        let latest = self.lane.read_new()?;
        let n = latest.n_posted();
        if n == 0 || self.last_taken == Some(n) {
            // Nothing posted yet, or the same post written again.
            return None;
        }
        let posting = match self.last_taken {
            Some(last) if n > last => Posting {
                skipped: n - last - 1,
                new_writer: false,
            },
            // A new writer whose count started again.
            Some(_) => Posting {
                skipped: 0,
                new_writer: true,
            },
            // The first value.
            None => Posting::default(),
        };
        self.last_taken = Some(n);
        self.n_skipped += posting.skipped;
        Some((*latest.value(), posting))
    }

    /// The newest value, if not taken yet.
    #[inline]
    pub fn try_receive(&mut self) -> Option<P::Value> {
        self.try_take_posted().map(|(value, _)| value)
    }

    /// Service name.
    pub fn service(&self) -> &str {
        &self.service
    }
}

/// A port's own mapping of the lane of `service`. The lane is there: the owner creates it
/// with the board, and a participant opens a board only once its lane is ready.
fn port_lane<P: Posted>(service: &str, write: bool) -> Result<Lane, IpcError> {
    match Lane::open::<P>(service, write)? {
        Some(lane) => Ok(lane),
        None => Err(IpcError::Port {
            port: "lane",
            service: service.to_string(),
            source: super::invalid(format!(
                "the lane of {service:?} is gone: the owner of the instance has left"
            )),
        }),
    }
}

/// Blocks until `listener` has a notification or `timeout` passes (without a listener: sleeps
/// `timeout`), whichever comes first; a signal ends it early (a spurious wake-up: the
/// caller looks for a value and waits again).
///
/// Why not iceoryx2's `timed_wait`: it waits on its socket with `SO_RCVTIMEO`, which the
/// kernel counts in scheduler ticks. Measured here (HZ = 250): every wait shorter than 4 ms
/// took 8 ms and a 5 ms wait 12 ms, so a plant waiting for a command until its deadline
/// overslept by milliseconds whenever the command came late, and its next ticks woke late
/// (the `faults/late-controller` scenario showed 12 of 20 misses woken past the deadline).
/// `ppoll` on the same descriptor takes a high-resolution timeout; the notification is
/// then drained without blocking.
fn block_on<S: HilService>(
    listener: Option<&Listener<S>>,
    service: &str,
    timeout: Duration,
) -> Result<(), IpcError> {
    let Some(listener) = listener else {
        std::thread::sleep(timeout);
        return Ok(());
    };
    // The listener's descriptor is open while the listener, which the caller holds, lives.
    let mut poll = [libc::pollfd {
        fd: S::listener_fd(listener),
        events: libc::POLLIN,
        revents: 0,
    }];
    let ready = crate::clock::poll_fds(&mut poll, timeout).map_err(|error| IpcError::Transfer {
        op: "wait",
        service: service.to_string(),
        source: Box::new(error),
    })?;
    if ready > 0 {
        drain(Some(listener), service)?;
    }
    Ok(())
}

fn drain<S: HilService>(listener: Option<&Listener<S>>, service: &str) -> Result<(), IpcError> {
    if let Some(listener) = listener {
        match listener.try_wait(|_| {}) {
            Ok(_) | Err(ListenerWaitError::InterruptSignal) => {}
            Err(e) => {
                return Err(IpcError::Transfer {
                    op: "wait",
                    service: service.to_string(),
                    source: Box::new(e),
                })
            }
        }
    }
    Ok(())
}

impl<S: HilService, P: Posted> Inbox for BoardReader<S, P> {
    type Item = P::Value;

    /// The origin of a sample-board value is not looked up (one writer: the owner).
    #[inline]
    fn try_take(&mut self) -> Result<Option<(P::Value, Origin)>, IpcError> {
        Ok(self
            .try_receive()
            .map(|value| (value, Origin::unknown(None))))
    }

    fn block(&self, timeout: Duration) -> Result<(), IpcError> {
        block_on(self.listener.as_ref(), &self.service, timeout)
    }

    fn drain_notifications(&self) -> Result<(), IpcError> {
        drain(self.listener.as_ref(), &self.service)
    }

    fn wake_fd(&self) -> Option<i32> {
        self.listener.as_ref().map(S::listener_fd)
    }
}

/// The plant's poster of Samples: the sample board for the controllers, an event that wakes
/// the blocked ones, and the sample stream for the recorders.
pub struct SamplePoster<S: HilService> {
    pub(super) board: BoardWriter<S, PostedSample>,
    pub(super) notifier: Notifier<S>,
    pub(super) stream: Sender<S, Sample>,
}

impl<S: HilService> SamplePoster<S> {
    /// Posts `sample` on the board, wakes the controllers that block, and streams it to
    /// `stream_subscribers` subscribers (fewer delivered is counted in
    /// [`SamplePoster::n_undelivered`]; with none, nothing is streamed).
    #[inline]
    pub fn post(&mut self, sample: &Sample, stream_subscribers: usize) -> Result<(), IpcError> {
        self.post_reaching(sample, stream_subscribers, stream_subscribers)
    }

    /// [`SamplePoster::post`] when not every stream subscriber must get the Sample: it is
    /// streamed if any of `stream_subscribers` are connected, and counted undelivered only if
    /// it reached fewer than `must_reach` (the plant's recorders, not its monitors).
    #[inline]
    pub fn post_reaching(
        &mut self,
        sample: &Sample,
        stream_subscribers: usize,
        must_reach: usize,
    ) -> Result<(), IpcError> {
        self.board.post(sample);
        self.notifier.notify().map_err(|e| IpcError::Transfer {
            op: "notify",
            service: self.board.service().to_string(),
            source: Box::new(e),
        })?;
        if stream_subscribers > 0 {
            self.stream.send(sample, must_reach)?;
        }
        Ok(())
    }

    /// Samples the stream did not deliver to every subscriber it had to reach.
    pub fn n_undelivered(&self) -> u64 {
        self.stream.n_undelivered
    }

    /// Samples posted so far.
    pub fn n_posted(&self) -> u64 {
        self.board.n_posted
    }
}

/// A controller's poster of Commands: the writer of its command board and the event that
/// wakes a blocked plant.
pub struct CommandPoster<S: HilService> {
    pub(super) writer: BoardWriter<S, PostedCommand>,
    pub(super) notifier: Notifier<S>,
    pub(super) controller_id: u32,
    pub(super) _board: blackboard::PortFactory<S, u64>,
}

impl<S: HilService> CommandPoster<S> {
    /// Posts `command` on this controller's board and wakes the plant. The command's
    /// `controller_id` should be the board's; the plant rejects it otherwise.
    #[inline]
    pub fn post(&mut self, command: &Command) -> Result<(), IpcError> {
        self.writer.post(command);
        self.notifier.notify().map_err(|e| IpcError::Transfer {
            op: "notify",
            service: self.writer.service().to_string(),
            source: Box::new(e),
        })?;
        Ok(())
    }

    /// Posts a Command written by `fill`, starting from `Command::default()` with this
    /// board's controller id.
    pub fn post_with(&mut self, fill: impl FnOnce(&mut Command)) -> Result<(), IpcError> {
        let mut command = Command {
            controller_id: self.controller_id,
            ..Command::default()
        };
        fill(&mut command);
        self.post(&command)
    }

    /// The controller id of the board.
    pub fn controller_id(&self) -> u32 {
        self.controller_id
    }

    /// Service name.
    pub fn service(&self) -> &str {
        self.writer.service()
    }
}

/// One command board as the plant reads it.
struct CommandBoard<S: HilService> {
    id: u32,
    reader: BoardReader<S, PostedCommand>,
    /// The board's writer when last looked up; refreshed on its first value and whenever
    /// the post count goes back (a new writer).
    origin: Option<Origin>,
    board: blackboard::PortFactory<S, u64>,
}

impl<S: HilService> CommandBoard<S> {
    /// Looks up the board's writer for the origin of its values (on its first value and
    /// after a new writer: out of the hot path, which it would otherwise bloat).
    #[cold]
    #[inline(never)]
    fn look_up_writer(&mut self) {
        self.origin = board_writers::<S>(&self.board)
            .first()
            .map(|&(publisher_id, pid)| Origin {
                publisher_id,
                node_id: 0,
                pid,
                board: Some(self.id),
            })
            // The writer left after posting: keep the one seen last.
            .or(self.origin);
    }
}

/// The plant's reader of every command board, round robin, with the event that wakes it.
pub struct CommandBoards<S: HilService> {
    boards: Vec<CommandBoard<S>>,
    next: usize,
    listener: Listener<S>,
    service: String,
}

impl<S: HilService> CommandBoards<S> {
    pub(super) fn new(
        boards: Vec<(u32, blackboard::PortFactory<S, u64>)>,
        names: &InstanceNames,
        listener: Listener<S>,
    ) -> Result<Self, IpcError> {
        let boards = boards
            .into_iter()
            .map(|(id, board)| {
                Ok(CommandBoard {
                    id,
                    reader: BoardReader::new(&board, &names.command_board(id), None)?,
                    origin: None,
                    board,
                })
            })
            .collect::<Result<Vec<_>, IpcError>>()?;
        Ok(Self {
            boards,
            next: 0,
            listener,
            service: names.command_ready.clone(),
        })
    }

    /// Commands posted that the plant never read: a newer one from the same controller had
    /// replaced them, over all boards.
    pub fn n_overwritten(&self) -> u64 {
        self.boards.iter().map(|b| b.reader.n_skipped).sum()
    }
}

impl<S: HilService> Inbox for CommandBoards<S> {
    type Item = Command;

    /// The next new Command of any board, taking the boards in turn so that none starves;
    /// its origin names the board and its writer.
    #[inline(always)]
    fn try_take(&mut self) -> Result<Option<(Command, Origin)>, IpcError> {
        let n = self.boards.len();
        // Counted up and wrapped: no division per take.
        let mut i = self.next;
        for _ in 0..n {
            let board = &mut self.boards[i];
            i += 1;
            if i == n {
                i = 0;
            }
            let Some((command, posting)) = board.reader.try_take_posted() else {
                continue;
            };
            if board.origin.is_none() || posting.new_writer {
                board.look_up_writer();
            }
            self.next = i;
            let origin = board.origin.unwrap_or(Origin::unknown(Some(board.id)));
            return Ok(Some((command, origin)));
        }
        Ok(None)
    }

    fn block(&self, timeout: Duration) -> Result<(), IpcError> {
        block_on(Some(&self.listener), &self.service, timeout)
    }

    fn drain_notifications(&self) -> Result<(), IpcError> {
        drain(Some(&self.listener), &self.service)
    }

    fn wake_fd(&self) -> Option<i32> {
        Some(S::listener_fd(&self.listener))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ipc::{create_node, HilServices};
    use iceoryx2::prelude::local;

    const STARTUP: Duration = Duration::from_secs(5);

    fn sample(seq: u64) -> Sample {
        Sample {
            seq,
            ..Sample::default()
        }
    }

    #[test]
    fn a_reader_takes_the_newest_sample_once_and_counts_the_ones_it_never_saw() {
        let inst = format!("board-take-{}", std::process::id());
        let node = create_node::<local::Service>(&inst, "plant").unwrap();
        let services = HilServices::create(&node, &inst, &[1]).unwrap();
        let mut poster = services.sample_poster().unwrap();
        let mut reader = services.sample_reader().unwrap();
        assert_eq!(reader.try_receive(), None, "nothing posted yet");
        poster.post(&sample(0), 0).unwrap();
        assert_eq!(reader.try_receive().map(|s| s.seq), Some(0));
        assert_eq!(reader.try_receive(), None, "each value once");
        for seq in 1..=3 {
            poster.post(&sample(seq), 0).unwrap();
        }
        assert_eq!(
            reader
                .try_take_posted()
                .map(|(s, p)| (s.seq, p.skipped, p.new_writer)),
            Some((3, 2, false))
        );
        assert_eq!(reader.n_skipped, 2);
        assert_eq!(reader.try_receive(), None);
        assert_eq!(poster.n_posted(), 4);
    }

    #[test]
    fn a_monitor_gets_the_stream_but_a_full_monitor_is_not_undelivered() {
        // MAX_SUBSCRIBER_BUFFER + 1 Samples into one subscriber that reads none: posted
        // for the recorders (must reach all), the last is undelivered; posted for a monitor
        // only (must reach none), nothing is.
        let inst = format!("board-monitor-{}", std::process::id());
        let node = create_node::<local::Service>(&inst, "plant").unwrap();
        let services = HilServices::create(&node, &inst, &[1]).unwrap();
        let mut poster = services.sample_poster().unwrap();
        let (monitor, _commands) = services.stream_monitors().unwrap();
        let n = crate::ipc::MAX_SUBSCRIBER_BUFFER as u64 + 1;
        for seq in 0..n {
            poster.post_reaching(&sample(seq), 1, 0).unwrap();
        }
        assert_eq!(
            poster.n_undelivered(),
            0,
            "a monitor is not a recipient that must get it"
        );
        assert_eq!(
            monitor.try_receive().unwrap().map(|s| s.seq),
            Some(0),
            "but it is streamed"
        );
        while monitor.try_receive().unwrap().is_some() {}
        for seq in n..2 * n {
            poster.post(&sample(seq), 1).unwrap();
        }
        assert_eq!(poster.n_undelivered(), 1);
    }

    #[test]
    fn a_block_shorter_than_a_microsecond_returns_instead_of_waiting_forever() {
        let inst = format!("board-short-block-{}", std::process::id());
        let (done_tx, done_rx) = std::sync::mpsc::channel();
        let inst_in = inst.clone();
        std::thread::spawn(move || {
            let node = create_node::<iceoryx2::prelude::ipc::Service>(&inst_in, "plant").unwrap();
            let services = HilServices::create(&node, &inst_in, &[1]).unwrap();
            let commands = services.command_reader(&node).unwrap();
            let samples = services.sample_reader().unwrap();
            // The socket-based event of the ipc service, as between processes. Nothing is
            // ever posted: both must come back after (about) their timeout.
            for nanos in [1, 500, 999] {
                commands.block(Duration::from_nanos(nanos)).unwrap();
                samples.block(Duration::from_nanos(nanos)).unwrap();
            }
            let _ = done_tx.send(());
        });
        assert!(
            done_rx.recv_timeout(STARTUP).is_ok(),
            "a block of under 1 us did not return ({inst})"
        );
    }

    #[test]
    fn a_block_ends_at_its_timeout_not_at_a_later_scheduler_tick() {
        // iceoryx2's own timed wait took 8 ms for every wait under 4 ms here (its socket
        // timeout counts scheduler ticks): ten 1 ms blocks took 80 ms. With nothing posted,
        // ten must come back in well under that, even on a loaded machine.
        let inst = format!("board-block-timeout-{}", std::process::id());
        let node = create_node::<iceoryx2::prelude::ipc::Service>(&inst, "plant").unwrap();
        let services = HilServices::create(&node, &inst, &[1]).unwrap();
        let commands = services.command_reader(&node).unwrap();
        let samples = services.sample_reader().unwrap();
        let start = std::time::Instant::now();
        for _ in 0..10 {
            commands.block(Duration::from_millis(1)).unwrap();
            samples.block(Duration::from_millis(1)).unwrap();
        }
        let took = start.elapsed();
        assert!(
            took >= Duration::from_millis(20) && took < Duration::from_millis(60),
            "twenty 1 ms blocks took {took:?}"
        );
    }

    #[test]
    fn a_block_ends_when_a_command_is_posted() {
        let inst = format!("board-block-wake-{}", std::process::id());
        let node = create_node::<iceoryx2::prelude::ipc::Service>(&inst, "plant").unwrap();
        let services = HilServices::create(&node, &inst, &[1]).unwrap();
        let mut boards = services.command_reader(&node).unwrap();
        let inst_in = inst.clone();
        let poster = std::thread::spawn(move || {
            let peer = create_node::<iceoryx2::prelude::ipc::Service>(&inst_in, "ctl").unwrap();
            let opened = HilServices::open(&peer, &inst_in, STARTUP).unwrap();
            let mut poster = opened.command_poster(&peer, 1).unwrap();
            std::thread::sleep(Duration::from_millis(50));
            poster.post_with(|c| c.sample_seq = 7).unwrap();
            // Keep the writer until the plant has read the command.
            std::thread::sleep(Duration::from_millis(500));
        });
        let start = std::time::Instant::now();
        boards.block(Duration::from_secs(10)).unwrap();
        let took = start.elapsed();
        // The post comes 50 ms after the poster opened its board (a sleep is never short).
        assert!(
            took >= Duration::from_millis(50) && took < Duration::from_secs(5),
            "a 10 s block woke after {took:?}, the post came after 50 ms"
        );
        let (command, _) = boards.try_take().unwrap().expect("the posted command");
        assert_eq!(command.sample_seq, 7);
        poster.join().unwrap();
    }

    #[test]
    fn a_rewrite_of_the_same_post_is_not_a_new_value() {
        // The same post written again (the lane's counter moved, the post count did not;
        // what a spurious generation change was on the blackboard): nothing is taken.
        let inst = format!("board-spurious-{}", std::process::id());
        let node = create_node::<local::Service>(&inst, "plant").unwrap();
        let services = HilServices::create(&node, &inst, &[1]).unwrap();
        let mut writer = BoardWriter::<local::Service, PostedSample>::new(
            &services.sample_board,
            &services.names.sample_board,
        )
        .unwrap();
        let mut reader = services.sample_reader().unwrap();
        writer.post(&sample(7));
        assert_eq!(reader.try_receive().map(|s| s.seq), Some(7));
        writer
            .lane
            .write(&PostedSample::new(sample(7), writer.n_posted));
        assert_eq!(reader.try_receive(), None);
        assert_eq!(reader.n_skipped, 0);
    }

    #[test]
    fn one_writer_per_command_board_and_no_board_for_an_unplanned_id() {
        let inst = format!("board-writers-{}", std::process::id());
        let node = create_node::<local::Service>(&inst, "plant").unwrap();
        let services = HilServices::create(&node, &inst, &[1, 2]).unwrap();
        let peer = create_node::<local::Service>(&inst, "controller").unwrap();
        let opened = HilServices::open(&peer, &inst, STARTUP).unwrap();
        let _first = opened.command_poster(&peer, 1).unwrap();
        let second = opened.command_poster(&peer, 1).err().unwrap();
        assert!(
            matches!(second, IpcError::PortsExhausted { .. }),
            "{second}"
        );
        assert!(second
            .to_string()
            .contains("slots the run planned are taken"));
        let unplanned = opened.command_poster(&peer, 3).err().unwrap();
        assert!(
            unplanned
                .to_string()
                .contains("no command board for controller 3"),
            "{unplanned}"
        );
        assert_eq!(services.command_writer_count(), 1);
        let writers = services.command_writers();
        assert_eq!(writers.len(), 1);
        assert_eq!(writers[0].board, Some(1));
        assert_eq!(writers[0].pid, Some(std::process::id()));
    }

    #[test]
    fn the_plant_reads_every_board_in_turn_and_counts_overwritten_commands() {
        let inst = format!("board-commands-{}", std::process::id());
        let node = create_node::<local::Service>(&inst, "plant").unwrap();
        let services = HilServices::create(&node, &inst, &[1, 2]).unwrap();
        let mut boards = services.command_reader(&node).unwrap();
        let mut one = services.command_poster(&node, 1).unwrap();
        let mut two = services.command_poster(&node, 2).unwrap();
        let command = |seq, id| Command {
            sample_seq: seq,
            controller_id: id,
            ..Command::default()
        };
        one.post(&command(0, 1)).unwrap();
        two.post(&command(0, 2)).unwrap();
        let mut taken = Vec::new();
        while let Some((c, origin)) = boards.try_take().unwrap() {
            assert_eq!(origin.board, Some(c.controller_id));
            assert_eq!(origin.pid, Some(std::process::id()));
            taken.push((c.sample_seq, c.controller_id));
        }
        taken.sort();
        assert_eq!(taken, vec![(0, 1), (0, 2)]);
        // Controller 1 posts twice before the plant looks: the first is overwritten, and
        // counted.
        one.post(&command(1, 1)).unwrap();
        one.post(&command(2, 1)).unwrap();
        let (c, _) = boards.try_take().unwrap().unwrap();
        assert_eq!((c.sample_seq, c.controller_id), (2, 1));
        assert!(boards.try_take().unwrap().is_none());
        assert_eq!(boards.n_overwritten(), 1);
    }

    #[test]
    fn a_board_entry_of_another_layout_is_refused() {
        let inst = format!("board-layout-{}", std::process::id());
        let node = create_node::<local::Service>(&inst, "plant").unwrap();
        let services = HilServices::create(&node, &inst, &[1]).unwrap();
        // The sample board's entry is a PostedSample; a writer asking for a PostedCommand
        // there (same size, another type name) does not find it.
        let wrong = BoardWriter::<local::Service, PostedCommand>::new(
            &services.sample_board,
            &services.names.sample_board,
        )
        .err()
        .unwrap();
        assert!(matches!(wrong, IpcError::WireLayout { .. }), "{wrong}");
    }
}
