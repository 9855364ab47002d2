//! A minimal shared-memory seqlock channel: the physical-limit baseline of
//! `hil bench transport`.
//!
//! Two cache-line-aligned slots (parent to peer, peer to parent) live in one file in
//! `/dev/shm` that both processes map. A writer makes the slot's sequence counter odd, stores
//! the payload, then makes the counter even again; a reader busy-polls the counter until it
//! becomes a new even value, loads the payload and checks that the counter did not move
//! meanwhile. Nothing else: no notification, no allocation, no system call per message.
//! A message is 16 words (128 bytes, the size of a Sample and of a Command), stored and
//! loaded one word at a time.
//!
//! # Why this is sound
//!
//! Every byte the two processes share is an atomic ([`Region`] holds only `AtomicU64`s),
//! and every access to it is an atomic load or store: there is no data race, so no
//! undefined behaviour, however the accesses interleave. The processes hold shared
//! references to the mapping; atomics have interior mutability, so that is allowed, and a
//! lock-free `AtomicU64` is address-free (it works through two mappings of the same memory,
//! as C++ [atomics.lockfree] intends). The scheme is the seqlock with atomics of H.-J. Boehm,
//! "Can Seqlocks Get Along with Programming Language Memory Models?" (MSPC 2012), as in
//! crossbeam's `AtomicCell` fallback:
//!
//! - writer: `seq = odd` (Relaxed); `fence(Release)`; payload words (Relaxed);
//!   `seq = even` (Release);
//! - reader: `s1 = seq` (Acquire); payload words (Relaxed); `fence(Acquire)`; `s2 = seq`
//!   (Relaxed); the copy counts only if `s1 == s2` and `s1` is even.
//!
//! # Why a torn copy is discarded
//!
//! Say the reader's `s1` is `2k` (the end of write `k`). Its Acquire load reads the Release
//! store of `2k`, so every word of write `k` happens-before the word loads: they return write
//! `k`'s words or later ones. If any word load returns a word of a later write `k + 1`, the
//! writer's `fence(Release)` (after storing `2k + 1`) synchronizes with the reader's
//! `fence(Acquire)` (after that load), so the store of `2k + 1` happens-before the load of
//! `s2`: `s2` is at least `2k + 1`, not `s1`, and the copy is dropped. So a copy that is kept
//! is exactly write `k`. Each slot has one writer (its process), which keeps the counter
//! values of one slot in one sequence.
//!
//! The in-process slot logic (the `slot_*` unit tests, one of them a writer thread racing a
//! reader) also passes under Miri, which checks for data races and explores weak-memory
//! outcomes: `MIRIFLAGS=-Zmiri-many-seeds=0..32 cargo +nightly miri test -p bench
//! seqlock::tests::slot`.

use std::fs::OpenOptions;
use std::marker::PhantomData;
use std::path::Path;
use std::ptr::NonNull;
use std::sync::atomic::{fence, AtomicU64, Ordering};

use anyhow::{bail, Context};
use bytemuck::Pod;

use crate::harness::endpoint::{poll_until, Endpoint};

/// Room for one message of up to 128 bytes (Sample and Command are 128 bytes).
pub(crate) const PAYLOAD_WORDS: usize = 16;

/// A message as the words a slot stores.
type Words = [u64; PAYLOAD_WORDS];

/// One direction: the sequence counter and the payload share the first cache lines, so a
/// reader that sees the new counter usually has the payload's first line as well.
#[derive(Debug)]
#[repr(C, align(64))]
pub(crate) struct Slot {
    /// Even: the payload holds message `seq / 2` (0: nothing written yet). Odd: a write is
    /// under way.
    seq: AtomicU64,
    payload: [AtomicU64; PAYLOAD_WORDS],
}

impl Slot {
    /// A slot with nothing written yet.
    pub(crate) fn new() -> Self {
        Self {
            seq: AtomicU64::new(0),
            payload: std::array::from_fn(|_| AtomicU64::new(0)),
        }
    }

    /// Stores the first `words.len()` payload words as the message after `seq` (even);
    /// returns the new counter value. Only one thread or process may write a slot.
    pub(crate) fn write(&self, seq: u64, words: &[u64]) -> u64 {
        self.seq.store(seq + 1, Ordering::Relaxed);
        fence(Ordering::Release);
        for (slot_word, &word) in self.payload.iter().zip(words) {
            slot_word.store(word, Ordering::Relaxed);
        }
        self.seq.store(seq + 2, Ordering::Release);
        seq + 2
    }

    /// The counter, if it says a complete message newer than `newer_than` is there.
    fn begin_read(&self, newer_than: u64) -> Option<u64> {
        let seq = self.seq.load(Ordering::Acquire);
        (seq & 1 == 0 && seq > newer_than).then_some(seq)
    }

    /// Loads the first `words.len()` payload words; they may be torn until
    /// [`Slot::end_read`] says otherwise.
    fn load_words(&self, words: &mut [u64]) {
        for (word, slot_word) in words.iter_mut().zip(&self.payload) {
            *word = slot_word.load(Ordering::Relaxed);
        }
    }

    /// Whether the words loaded since [`Slot::begin_read`] returned `seq` are message `seq`
    /// (no write started meanwhile).
    fn end_read(&self, seq: u64) -> bool {
        fence(Ordering::Acquire);
        self.seq.load(Ordering::Relaxed) == seq
    }

    /// One attempt to read a message newer than `newer_than` into `words`: its counter, or
    /// `None` if there is none or a write overlapped the copy.
    pub(crate) fn try_read(&self, newer_than: u64, words: &mut [u64]) -> Option<u64> {
        let seq = self.begin_read(newer_than)?;
        self.load_words(words);
        self.end_read(seq).then_some(seq)
    }
}

/// The mapped file: slot 0 carries parent-to-peer messages, slot 1 peer-to-parent. Only
/// atomics: both processes hold shared references to it.
#[repr(C)]
struct Region {
    slots: [Slot; 2],
}

/// Which side of the channel an endpoint is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    /// The measuring process: writes slot 0, reads slot 1.
    Parent,
    /// The answering process: writes slot 1, reads slot 0.
    Peer,
}

/// The region mapped into this process; unmapped on drop.
struct Mapping {
    region: NonNull<Region>,
}

impl Mapping {
    fn open(path: &Path, create: bool) -> anyhow::Result<Self> {
        use std::os::fd::AsRawFd;
        let file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(create)
            .truncate(create)
            .open(path)
            .with_context(|| format!("cannot open {}", path.display()))?;
        let len = size_of::<Region>();
        if create {
            // A fresh file reads as zeros: both counters start at 0 (nothing written yet).
            file.set_len(len as u64)
                .with_context(|| format!("cannot size {}", path.display()))?;
        }
        // Touching a page beyond the end of the file would raise SIGBUS.
        let file_len = file
            .metadata()
            .with_context(|| format!("cannot stat {}", path.display()))?
            .len();
        if file_len < len as u64 {
            bail!(
                "{} has {file_len} bytes, a seqlock region needs {len}",
                path.display()
            );
        }
        // SAFETY: mapping `len` bytes of a file we opened read-write and that is at least
        // that long; the mapping stays valid after the descriptor is closed.
        let ptr = unsafe {
            libc::mmap(
                std::ptr::null_mut(),
                len,
                libc::PROT_READ | libc::PROT_WRITE,
                libc::MAP_SHARED,
                file.as_raw_fd(),
                0,
            )
        };
        if ptr == libc::MAP_FAILED {
            bail!(
                "cannot map {}: {}",
                path.display(),
                std::io::Error::last_os_error()
            );
        }
        // mmap returns page-aligned memory, so the 64-byte alignment of `Region` holds.
        let region = NonNull::new(ptr.cast::<Region>()).expect("mmap does not return null");
        Ok(Self { region })
    }

    fn region(&self) -> &Region {
        // SAFETY: the region is mapped for the lifetime of `self`, aligned, and its bytes form
        // a valid `Region` whatever they hold (all-zero when created, and every bit pattern
        // is a valid `AtomicU64`). The other process changes it only through atomics, which
        // a shared reference allows.
        unsafe { self.region.as_ref() }
    }
}

impl Drop for Mapping {
    fn drop(&mut self) {
        // SAFETY: unmapping exactly the region mapped in `open`; no reference to it outlives
        // `self`.
        unsafe { libc::munmap(self.region.as_ptr().cast(), size_of::<Region>()) };
    }
}

/// Words needed for a `T`.
const fn n_words<T>() -> usize {
    size_of::<T>().div_ceil(8)
}

/// Writes `value` (at most [`PAYLOAD_WORDS`] words) into `slot` as the message after
/// counter `seq`; returns the new counter.
pub(crate) fn write_message<T: Pod>(slot: &Slot, seq: u64, value: &T) -> u64 {
    // A value of whole, aligned words (Sample, Command) is stored straight from itself.
    if let Ok(words) = bytemuck::try_cast_slice::<u8, u64>(runtime::wire::as_bytes(value)) {
        return slot.write(seq, words);
    }
    let mut words: Words = [0; PAYLOAD_WORDS];
    bytemuck::bytes_of_mut(&mut words)[..size_of::<T>()]
        .copy_from_slice(runtime::wire::as_bytes(value));
    slot.write(seq, &words[..n_words::<T>()])
}

/// One attempt to read a message newer than counter `newer_than` from `slot`: the value
/// and its counter, or `None` (nothing new, or a write overlapped the copy).
pub(crate) fn read_message<T: Pod>(slot: &Slot, newer_than: u64) -> Option<(T, u64)> {
    // Nothing new: one load, as a poll of our lanes costs (no buffer is zeroed for it).
    slot.begin_read(newer_than)?;
    let mut value = T::zeroed();
    if let Ok(words) = bytemuck::try_cast_slice_mut::<u8, u64>(bytemuck::bytes_of_mut(&mut value)) {
        // Whole, aligned words: loaded straight into the value, as a lane does.
        let seq = slot.try_read(newer_than, words)?;
        return Some((value, seq));
    }
    let mut words: Words = [0; PAYLOAD_WORDS];
    let seq = slot.try_read(newer_than, &mut words[..n_words::<T>()])?;
    Some((
        bytemuck::pod_read_unaligned(&bytemuck::bytes_of(&words)[..size_of::<T>()]),
        seq,
    ))
}

/// One side of the seqlock channel, sending `Tx` and receiving `Rx`.
pub struct SeqlockEndpoint<Tx, Rx> {
    mapping: Mapping,
    tx_idx: usize,
    tx_seq: u64,
    rx_seq: u64,
    _types: PhantomData<(Tx, Rx)>,
}

impl<Tx: Pod, Rx: Pod> SeqlockEndpoint<Tx, Rx> {
    /// Maps `path`; the parent creates (and zeroes) it, the peer opens the existing file.
    pub fn open(path: &Path, side: Side) -> anyhow::Result<Self> {
        const _: () = assert!(size_of::<runtime::wire::Sample>() == PAYLOAD_WORDS * 8);
        const _: () = assert!(size_of::<runtime::wire::Command>() == PAYLOAD_WORDS * 8);
        if size_of::<Tx>() > PAYLOAD_WORDS * 8 || size_of::<Rx>() > PAYLOAD_WORDS * 8 {
            bail!("seqlock slots hold at most {} bytes", PAYLOAD_WORDS * 8);
        }
        Ok(Self {
            mapping: Mapping::open(path, side == Side::Parent)?,
            tx_idx: match side {
                Side::Parent => 0,
                Side::Peer => 1,
            },
            tx_seq: 0,
            rx_seq: 0,
            _types: PhantomData,
        })
    }

    /// One attempt to receive: the next message if a complete one is there.
    fn try_receive(&mut self) -> Option<Rx> {
        let slot = &self.mapping.region().slots[1 - self.tx_idx];
        let (value, seq) = read_message(slot, self.rx_seq)?;
        self.rx_seq = seq;
        Some(value)
    }
}

impl<Tx: Pod, Rx: Pod> Endpoint<Tx, Rx> for SeqlockEndpoint<Tx, Rx> {
    fn send(&mut self, value: &Tx) -> anyhow::Result<()> {
        let slot = &self.mapping.region().slots[self.tx_idx];
        self.tx_seq = write_message(slot, self.tx_seq, value);
        Ok(())
    }

    fn receive(&mut self) -> anyhow::Result<Rx> {
        poll_until(|| "seqlock".to_string(), || Ok(self.try_receive()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use runtime::wire::{Command, Sample};

    fn zeroed_slot() -> Box<Slot> {
        Box::new(Slot::new())
    }

    #[test]
    fn slot_returns_each_written_message_once() {
        let slot = zeroed_slot();
        let mut words = [0u64; PAYLOAD_WORDS];
        assert_eq!(slot.try_read(0, &mut words), None, "nothing written yet");
        let seq = slot.write(0, &[7; PAYLOAD_WORDS]);
        assert_eq!(slot.try_read(0, &mut words), Some(seq));
        assert_eq!(words, [7; PAYLOAD_WORDS]);
        assert_eq!(slot.try_read(seq, &mut words), None, "already read");
    }

    #[test]
    fn slot_does_not_return_a_message_being_written() {
        let slot = zeroed_slot();
        let seq = slot.write(0, &[1; PAYLOAD_WORDS]);
        // A writer stopped half-way through the next message: odd counter, half the words.
        slot.seq.store(seq + 1, Ordering::Relaxed);
        for word in &slot.payload[..PAYLOAD_WORDS / 2] {
            word.store(2, Ordering::Relaxed);
        }
        let mut words = [0u64; PAYLOAD_WORDS];
        assert_eq!(slot.try_read(seq, &mut words), None);
        assert_eq!(
            slot.try_read(0, &mut words),
            None,
            "not even as an older message"
        );
    }

    #[test]
    fn slot_discards_a_copy_overlapped_by_a_write() {
        let slot = zeroed_slot();
        let first = slot.write(0, &[1; PAYLOAD_WORDS]);
        let mut words = [0u64; PAYLOAD_WORDS];
        let seq = slot.begin_read(0).expect("a complete message");
        slot.load_words(&mut words[..PAYLOAD_WORDS / 2]);
        // The writer replaces the message while the reader is half-way through its copy.
        let second = slot.write(first, &[2; PAYLOAD_WORDS]);
        slot.load_words(&mut words[PAYLOAD_WORDS / 2..]);
        assert!(
            !slot.end_read(seq),
            "a torn copy (1s and 2s) must not count"
        );
        assert_eq!(slot.try_read(0, &mut words), Some(second));
        assert_eq!(words, [2; PAYLOAD_WORDS]);
    }

    #[test]
    fn slot_never_returns_a_torn_message_to_a_concurrent_reader() {
        // Each message is one value in every word; a torn copy would mix two values.
        let n_messages: u64 = if cfg!(miri) { 50 } else { 20_000 };
        let slot = zeroed_slot();
        std::thread::scope(|scope| {
            scope.spawn(|| {
                let mut seq = 0;
                for value in 1..=n_messages {
                    seq = slot.write(seq, &[value; PAYLOAD_WORDS]);
                }
            });
            let (mut last_seq, mut last_value) = (0, 0);
            let mut words = [0u64; PAYLOAD_WORDS];
            while last_value < n_messages {
                if let Some(seq) = slot.try_read(last_seq, &mut words) {
                    assert!(words.iter().all(|&w| w == words[0]), "torn: {words:?}");
                    assert!(words[0] > last_value, "old message {} again", words[0]);
                    assert_eq!(seq, 2 * words[0], "counter and message disagree");
                    (last_seq, last_value) = (seq, words[0]);
                }
                std::hint::spin_loop();
            }
        });
    }

    #[test]
    fn seqlock_carries_messages_both_ways_between_two_mappings() {
        let instance = runtime::names::unique_instance("seqlock-test");
        let path = std::path::PathBuf::from(format!("/dev/shm/gantry-hil-{instance}.seqlock"));
        let mut parent = SeqlockEndpoint::<Sample, Command>::open(&path, Side::Parent).unwrap();
        let mut peer = SeqlockEndpoint::<Command, Sample>::open(&path, Side::Peer).unwrap();
        for seq in 0..3 {
            let sample = Sample {
                seq,
                publish_ns: 11 + seq,
                encoder_counts: [1, -2, 3, -4],
                current_q_a: [0.5, -0.25, f64::MAX, 0.0],
                n_encoders: 2,
                n_drives: 2,
                ..Sample::default()
            };
            parent.send(&sample).unwrap();
            assert_eq!(peer.receive().unwrap(), sample, "every byte arrives");
            assert!(peer.try_receive().is_none(), "each message once");
            peer.send(&Command {
                sample_seq: seq,
                ..Command::default()
            })
            .unwrap();
            assert_eq!(parent.receive().unwrap().sample_seq, seq);
        }
        drop((parent, peer));
        std::fs::remove_file(&path).unwrap();
    }

    #[test]
    fn a_peer_refuses_a_file_too_short_for_the_region() {
        let instance = runtime::names::unique_instance("seqlock-test");
        let path = std::path::PathBuf::from(format!("/dev/shm/gantry-hil-{instance}.seqlock"));
        std::fs::write(&path, [0u8; 64]).unwrap();
        let err = SeqlockEndpoint::<Command, Sample>::open(&path, Side::Peer)
            .err()
            .expect("too short")
            .to_string();
        std::fs::remove_file(&path).unwrap();
        assert!(err.contains("has 64 bytes"), "{err}");
    }
}
