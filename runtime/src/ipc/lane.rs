//! Lanes: where a board's value travels. A lane is a seqlock of one value in a POSIX
//! shared-memory object of the instance (created and mapped through iceoryx2's POSIX layer,
//! `iceoryx2-bb-posix`), next to the board's iceoryx2 blackboard, which stays what it was for
//! everything but the value: the one writer slot (authority), the readers, the node each
//! port belongs to (dead-node detection), the entry's type (the layout check). Per message
//! a lane costs the seqlock's plain stores and loads; the blackboard's update and read
//! (a generation counter that every reader takes with a read-modify-write) cost 1.9-2.5x
//! more per round trip here (docs/transport.md).
//!
//! The file is `/dev/shm/<instance prefix><board>.lane` (the instance prefix of every
//! iceoryx2 file of the run, so the checks for leftovers and permissions see lanes too):
//!
//! | offset | word |
//! | --- | --- |
//! | 0 | magic `LANE_MAGIC` (written last by the creator: a lane without it is not ready) |
//! | 8 | size of the value in bytes |
//! | 64 | seq: even, the value of write `seq / 2` is there (0: none yet); odd, a write is under way |
//! | 72.. | the value, as 64-bit words |
//!
//! # Why this is sound
//!
//! Every word the processes share is an `AtomicU64` and every access is an atomic load or
//! store, so there is no data race however they interleave (a lock-free `AtomicU64` works
//! through two mappings of the same memory). The protocol is the seqlock with atomics of
//! H.-J. Boehm ("Can Seqlocks Get Along with Programming Language Memory Models?", MSPC
//! 2012), the one `bench/src/seqlock.rs` proves and tests under Miri:
//!
//! - writer: `seq = odd` (Relaxed); `fence(Release)`; value words (Relaxed); `seq = even`
//!   (Release);
//! - reader: `s1 = seq` (Acquire); value words (Relaxed); `fence(Acquire)`; `s2 = seq`
//!   (Relaxed); the copy counts only if `s1 == s2` and `s1` is even.
//!
//! A lane has one writer at a time: the process that holds its board's one writer slot.
//! A new writer (a controller started again) continues the counter where the last one left
//! it, so readers never see it go back.

use core::marker::PhantomData;
use core::sync::atomic::{fence, AtomicU64, Ordering};

use iceoryx2::prelude::{FileName, SemanticString};
use iceoryx2_bb_posix::memory_mapping::MemoryMappingCreationError;
use iceoryx2_bb_posix::permission::Permission;
use iceoryx2_bb_posix::shared_memory::{
    AccessMode, CreationMode, SharedMemory, SharedMemoryBuilder, SharedMemoryCreationError,
};

use super::{instance_prefix, invalid, IpcError};
use crate::wire::Posted;

/// "GHILANE1": the first word of a ready lane.
pub const LANE_MAGIC: u64 = u64::from_le_bytes(*b"GHILANE1");
/// Byte offset of the seq word.
pub const LANE_SEQ_OFFSET: usize = 64;
/// Byte offset of the value.
pub const LANE_VALUE_OFFSET: usize = LANE_SEQ_OFFSET + 8;
/// The largest value a lane holds, in 64-bit words (it is copied word by word).
const MAX_WORDS: usize = 32;
/// How often a reader retries a copy a write overlapped before it gives up for now (a
/// write takes tens of nanoseconds; a writer that died in the middle of one leaves the
/// counter odd for good).
const READ_ATTEMPTS: usize = 64;

/// The file name of the lane of `board` (the part of its service name after
/// `hil/<instance>/`, with `/` as `_`).
pub fn lane_file_name(instance: &str, board: &str) -> String {
    format!(
        "{}{}.lane",
        instance_prefix(instance),
        board.replace('/', "_")
    )
}

/// The lane of a board's service `service` (`hil/<instance>/<board>`).
fn lane_name(service: &str) -> Result<FileName, IpcError> {
    let mut parts = service.splitn(3, '/');
    let (Some("hil"), Some(instance), Some(board)) = (parts.next(), parts.next(), parts.next())
    else {
        return Err(IpcError::Port {
            port: "lane",
            service: service.to_string(),
            source: invalid(format!("{service:?} is not a board of an instance")),
        });
    };
    let name = lane_file_name(instance, board);
    FileName::new(name.as_bytes()).map_err(|e| IpcError::Port {
        port: "lane",
        service: service.to_string(),
        source: invalid(format!("invalid lane file name {name:?}: {e:?}")),
    })
}

fn words_of<P: Posted>() -> usize {
    size_of::<P>() / 8
}

/// A lane copies its value as 64-bit words straight from and to the value: it must be made
/// of them (every wire type is: 8-byte aligned, no padding).
fn check_words<P: Posted>(service: &str) -> Result<(), IpcError> {
    if !size_of::<P>().is_multiple_of(8) || align_of::<P>() < 8 || size_of::<P>() > MAX_WORDS * 8 {
        return Err(IpcError::Port {
            port: "lane",
            service: service.to_string(),
            source: invalid(format!(
                "a lane holds a value of whole 8-byte-aligned words, at most {} bytes; {} has \
                 {} bytes, aligned to {}",
                MAX_WORDS * 8,
                core::any::type_name::<P>(),
                size_of::<P>(),
                align_of::<P>()
            )),
        });
    }
    Ok(())
}

fn size_for<P: Posted>() -> usize {
    LANE_VALUE_OFFSET + words_of::<P>() * 8
}

/// One mapping of a lane. The creator's mapping owns the file: it removes it when dropped.
pub struct Lane {
    /// The first word of the mapping (`shm.base_address()`, which is not inlined: a call per
    /// word cost more than the seqlock itself).
    base: core::ptr::NonNull<AtomicU64>,
    /// Size of the value it was created or opened for: its ends must be of that type.
    value_size: usize,
    shm: SharedMemory,
    service: String,
}

// SAFETY: a `SharedMemory` is a mapping of the process (and, unused here, a memory lock of
// the process) with a raw pointer to it; neither belongs to a thread, so moving one to
// another thread is sound. `Lane` is not `Sync`: its ends take `&mut self` to write or read.
unsafe impl Send for Lane {}

impl core::fmt::Debug for Lane {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Lane")
            .field("service", &self.service)
            .finish()
    }
}

impl Lane {
    /// Creates the lane of `service` for values of type `P` (the owner of the instance,
    /// which has just created the board, so a file of that name is a dead run's).
    pub(super) fn create<P: Posted>(service: &str) -> Result<Self, IpcError> {
        check_words::<P>(service)?;
        let name = lane_name(service)?;
        let shm = SharedMemoryBuilder::new(&name)
            .creation_mode(CreationMode::PurgeAndCreate)
            .size(size_for::<P>())
            .permission(Permission::OWNER_READ | Permission::OWNER_WRITE)
            .zero_memory(true)
            .create()
            .map_err(|e| lane_error(service, e))?;
        let lane = Self {
            base: shm.base_address().cast(),
            value_size: size_of::<P>(),
            shm,
            service: service.to_string(),
        };
        lane.word(1).store(size_of::<P>() as u64, Ordering::Relaxed);
        lane.word(0).store(LANE_MAGIC, Ordering::Release);
        Ok(lane)
    }

    /// Opens the lane of `service` (read-write for its writer, read-only for a reader);
    /// `None` while it is not there or not ready (its creator is still writing the header).
    pub(super) fn open<P: Posted>(service: &str, write: bool) -> Result<Option<Lane>, IpcError> {
        check_words::<P>(service)?;
        let name = lane_name(service)?;
        let access = if write {
            AccessMode::ReadWrite
        } else {
            AccessMode::Read
        };
        let shm = match SharedMemoryBuilder::new(&name).open_existing(access) {
            Ok(shm) => shm,
            Err(SharedMemoryCreationError::DoesNotExist) => return Ok(None),
            // Created, not yet sized (the creator opens the file, then sizes it): a mapping
            // of nothing fails.
            Err(SharedMemoryCreationError::MemoryMappingCreationError(
                MemoryMappingCreationError::MappingSizeIsZero,
            )) => return Ok(None),
            Err(e) => return Err(lane_error(service, e)),
        };
        if shm.size() < LANE_VALUE_OFFSET {
            // Created, not yet sized.
            return Ok(None);
        }
        let lane = Self {
            base: shm.base_address().cast(),
            value_size: size_of::<P>(),
            shm,
            service: service.to_string(),
        };
        if lane.word(0).load(Ordering::Acquire) != LANE_MAGIC {
            return Ok(None);
        }
        let size = lane.word(1).load(Ordering::Relaxed);
        if size != size_of::<P>() as u64 || lane.shm.size() < size_for::<P>() {
            return Err(IpcError::WireLayout {
                service: service.to_string(),
            });
        }
        Ok(Some(lane))
    }

    /// An end of type `P` stays inside the mapping only if the lane was made for `P`: every
    /// lane is opened for its board's type (`Posted` of the board), so another is a bug here.
    fn assert_holds<P: Posted>(&self) {
        assert_eq!(
            self.value_size,
            size_of::<P>(),
            "lane {} opened for another type than {}",
            self.service,
            core::any::type_name::<P>()
        );
    }

    /// Word `i` of the file.
    #[inline]
    fn word(&self, i: usize) -> &AtomicU64 {
        debug_assert!(i * 8 + 8 <= self.shm.size());
        // SAFETY: the mapping is page-aligned, at least `LANE_VALUE_OFFSET + value_size`
        // bytes (checked on open, set on create), the ends index no word beyond that (their
        // type's size is `value_size`: `assert_holds`), and it lives as long as `self`; every word of it is only ever
        // accessed as an atomic, which has interior mutability, so a shared reference is
        // allowed while other processes store to it. A read-only mapping is only loaded from.
        unsafe { &*self.base.as_ptr().add(i) }
    }

    #[inline]
    fn seq(&self) -> &AtomicU64 {
        self.word(LANE_SEQ_OFFSET / 8)
    }

    #[inline]
    fn value_word(&self, i: usize) -> &AtomicU64 {
        self.word(LANE_VALUE_OFFSET / 8 + i)
    }

    /// The counter now (for a writer that takes over).
    fn current_seq(&self) -> u64 {
        self.seq().load(Ordering::Acquire)
    }

    /// Writes `value` after the counter `seq` (even); returns the new counter.
    #[inline]
    fn write<P: Posted>(&self, seq: u64, value: &P) -> u64 {
        let words: &[u64] = bytemuck::cast_slice(bytemuck::bytes_of(value));
        self.seq().store(seq + 1, Ordering::Relaxed);
        fence(Ordering::Release);
        for (i, &word) in words.iter().enumerate() {
            self.value_word(i).store(word, Ordering::Relaxed);
        }
        self.seq().store(seq + 2, Ordering::Release);
        seq + 2
    }

    /// The value with its counter, if the counter is no longer `seen`; `None` when it is
    /// (one load: what a poll costs while nothing moves), or when writes overlapped every
    /// copy attempt.
    #[inline]
    fn read<P: Posted>(&self, seen: u64) -> Option<(P, u64)> {
        let mut seq = self.seq().load(Ordering::Acquire);
        if seq == seen {
            return None;
        }
        let mut value = P::zeroed();
        let words: &mut [u64] = bytemuck::cast_slice_mut(bytemuck::bytes_of_mut(&mut value));
        for _ in 0..READ_ATTEMPTS {
            if seq & 1 == 0 {
                for (i, word) in words.iter_mut().enumerate() {
                    *word = self.value_word(i).load(Ordering::Relaxed);
                }
                fence(Ordering::Acquire);
                if self.seq().load(Ordering::Relaxed) == seq {
                    return Some((value, seq));
                }
            }
            core::hint::spin_loop();
            seq = self.seq().load(Ordering::Acquire);
            if seq == seen {
                return None;
            }
        }
        None
    }
}

fn lane_error(service: &str, e: SharedMemoryCreationError) -> IpcError {
    IpcError::Port {
        port: "lane",
        service: service.to_string(),
        source: invalid(format!("shared memory: {e:?}")),
    }
}

/// The writing end of a lane: the one writer of its board.
pub struct LaneWriter<P: Posted> {
    lane: Lane,
    seq: u64,
    _value: PhantomData<P>,
}

impl<P: Posted> LaneWriter<P> {
    pub(super) fn new(lane: Lane) -> Self {
        lane.assert_holds::<P>();
        // Continue the counter: readers take a change as new; a counter left odd by a
        // writer that died mid-write becomes even with our first write.
        let current = lane.current_seq();
        Self {
            seq: current + (current & 1),
            lane,
            _value: PhantomData,
        }
    }

    /// Writes `value`: readers see it from now on.
    #[inline]
    pub fn write(&mut self, value: &P) {
        self.seq = self.lane.write(self.seq, value);
    }
}

/// The reading end of a lane.
pub struct LaneReader<P: Posted> {
    lane: Lane,
    seen: u64,
    _value: PhantomData<P>,
}

impl<P: Posted> LaneReader<P> {
    pub(super) fn new(lane: Lane) -> Self {
        lane.assert_holds::<P>();
        Self {
            lane,
            seen: 0,
            _value: PhantomData,
        }
    }

    /// The value, if it was written since the last one this reader got (one atomic load
    /// when nothing changed).
    #[inline]
    pub fn read_new(&mut self) -> Option<P> {
        let (value, seq) = self.lane.read::<P>(self.seen)?;
        self.seen = seq;
        Some(value)
    }
}

/// Removes the lanes of `instance` a run left (its owner died before removing them); call
/// once no process of the instance is alive. Returns how many it removed.
pub fn remove_lanes(instance: &str) -> usize {
    let prefix = instance_prefix(instance);
    let Ok(entries) = std::fs::read_dir("/dev/shm") else {
        return 0;
    };
    let mut n = 0;
    for entry in entries.flatten() {
        let name = entry.file_name();
        let name = name.to_string_lossy();
        if name.starts_with(&prefix) && name.ends_with(".lane") {
            if let Ok(file) = FileName::new(name.as_bytes()) {
                if matches!(SharedMemory::remove(&file), Ok(true)) {
                    n += 1;
                }
            }
        }
    }
    n
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::wire::{PostedSample, Sample};

    fn service(case: &str) -> String {
        format!("hil/lane-{case}-{}/sample_board", std::process::id())
    }

    fn ready(open: Option<Lane>) -> Lane {
        open.expect("lane missing")
    }

    fn posted(seq: u64, n: u64) -> PostedSample {
        PostedSample::new(
            Sample {
                seq,
                ..Sample::default()
            },
            n,
        )
    }

    #[test]
    fn a_value_written_is_read_once_and_a_missing_lane_is_missing() {
        let name = service("once");
        assert!(Lane::open::<PostedSample>(&name, false).unwrap().is_none());
        let owner = Lane::create::<PostedSample>(&name).unwrap();
        let mut writer = LaneWriter::<PostedSample>::new(ready(
            Lane::open::<PostedSample>(&name, true).unwrap(),
        ));
        let mut reader = LaneReader::<PostedSample>::new(ready(
            Lane::open::<PostedSample>(&name, false).unwrap(),
        ));
        assert_eq!(reader.read_new(), None, "nothing written yet");
        writer.write(&posted(7, 1));
        assert_eq!(reader.read_new().map(|p| p.sample.seq), Some(7));
        assert_eq!(reader.read_new(), None, "each value once");
        writer.write(&posted(8, 2));
        writer.write(&posted(9, 3));
        assert_eq!(
            reader.read_new().map(|p| (p.sample.seq, p.n_posted)),
            Some((9, 3))
        );
        drop(owner);
        assert!(
            Lane::open::<PostedSample>(&name, false).unwrap().is_none(),
            "the owner removes the file"
        );
    }

    #[test]
    fn a_new_writer_continues_the_counter_so_readers_see_its_first_value() {
        let name = service("takeover");
        let _owner = Lane::create::<PostedSample>(&name).unwrap();
        let open = |write| ready(Lane::open::<PostedSample>(&name, write).unwrap());
        let mut reader = LaneReader::<PostedSample>::new(open(false));
        let mut first = LaneWriter::<PostedSample>::new(open(true));
        first.write(&posted(1, 1));
        first.write(&posted(2, 2));
        assert_eq!(reader.read_new().map(|p| p.sample.seq), Some(2));
        drop(first);
        // The restarted writer's post count starts again; its counter does not.
        let mut second = LaneWriter::<PostedSample>::new(open(true));
        second.write(&posted(3, 1));
        assert_eq!(
            reader.read_new().map(|p| (p.sample.seq, p.n_posted)),
            Some((3, 1))
        );
    }

    #[test]
    fn a_write_left_half_done_is_never_read_and_the_next_writer_recovers() {
        let name = service("torn");
        let owner = Lane::create::<PostedSample>(&name).unwrap();
        let mut reader = LaneReader::<PostedSample>::new(ready(
            Lane::open::<PostedSample>(&name, false).unwrap(),
        ));
        let mut writer = LaneWriter::<PostedSample>::new(ready(
            Lane::open::<PostedSample>(&name, true).unwrap(),
        ));
        writer.write(&posted(1, 1));
        assert!(reader.read_new().is_some());
        // A writer that died between its odd store and its even one.
        owner.seq().store(3, Ordering::Relaxed);
        owner.value_word(0).store(99, Ordering::Relaxed);
        assert_eq!(reader.read_new(), None, "a write under way is not a value");
        let mut next = LaneWriter::<PostedSample>::new(ready(
            Lane::open::<PostedSample>(&name, true).unwrap(),
        ));
        next.write(&posted(2, 1));
        assert_eq!(reader.read_new().map(|p| p.sample.seq), Some(2));
    }

    #[test]
    fn the_lanes_a_dead_owner_left_are_removed_once_no_node_of_the_instance_lives() {
        let instance = format!("lane-left-{}", std::process::id());
        let name = format!("hil/{instance}/command_board/1");
        // An owner that died: its mapping never dropped, the file stays.
        std::mem::forget(Lane::create::<crate::wire::PostedCommand>(&name).unwrap());
        let path = format!("/dev/shm/{}", lane_file_name(&instance, "command_board/1"));
        assert!(std::path::Path::new(&path).exists(), "{path}");
        assert_eq!(crate::ipc::cleanup_instance(&instance).unwrap(), 0);
        assert!(!std::path::Path::new(&path).exists(), "{path} left");
    }

    #[test]
    fn a_lane_created_but_not_yet_sized_is_not_ready_rather_than_an_error() {
        let instance = format!("lane-unsized-{}", std::process::id());
        let name = format!("hil/{instance}/sample_board");
        // What a participant sees between the creator's open and its sizing of the file.
        let path = format!("/dev/shm/{}", lane_file_name(&instance, "sample_board"));
        std::fs::File::create(&path).unwrap();
        let opened = Lane::open::<PostedSample>(&name, false);
        std::fs::remove_file(&path).unwrap();
        assert!(matches!(opened, Ok(None)), "{opened:?}");
    }

    #[test]
    fn a_lane_of_another_size_is_a_layout_mismatch() {
        let name = service("layout");
        let _owner = Lane::create::<PostedSample>(&name).unwrap();
        let err = Lane::open::<crate::wire::PostedProgress>(&name, false)
            .err()
            .unwrap();
        assert!(matches!(err, IpcError::WireLayout { .. }), "{err}");
    }

    #[test]
    fn a_reader_racing_a_writer_gets_whole_values_in_order() {
        let name = service("race");
        let _owner = Lane::create::<PostedSample>(&name).unwrap();
        let writer_lane = ready(Lane::open::<PostedSample>(&name, true).unwrap());
        let mut reader = LaneReader::<PostedSample>::new(ready(
            Lane::open::<PostedSample>(&name, false).unwrap(),
        ));
        const N: u64 = 200_000;
        let writer = std::thread::spawn(move || {
            let mut writer = LaneWriter::<PostedSample>::new(writer_lane);
            for n in 1..=N {
                // Every field carries n: a torn copy mixes two.
                let mut value = posted(n, n);
                value.sample.sim_time_ns = n;
                value.sample.publish_ns = n;
                writer.write(&value);
            }
        });
        let mut last = 0;
        while last < N {
            if let Some(p) = reader.read_new() {
                assert_eq!(
                    (p.sample.seq, p.sample.sim_time_ns, p.sample.publish_ns),
                    (p.n_posted, p.n_posted, p.n_posted)
                );
                assert!(p.n_posted > last, "went back from {last} to {}", p.n_posted);
                last = p.n_posted;
            }
        }
        writer.join().unwrap();
    }
}
