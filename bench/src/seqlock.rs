//! A minimal shared-memory seqlock channel: the physical-limit baseline of
//! `hil bench transport`.
//!
//! Two cache-line-aligned slots (parent to peer, peer to parent) live in one file in
//! `/dev/shm` that both processes map. A writer makes the slot's sequence counter odd, copies
//! the payload, then makes it even again; a reader busy-polls the counter until it becomes a
//! new even value, copies the payload and checks that the counter did not move meanwhile.
//! Nothing else: no notification, no allocation, no system call per message.

use std::fs::OpenOptions;
use std::marker::PhantomData;
use std::path::Path;
use std::sync::atomic::{fence, AtomicU64, Ordering};

use anyhow::{bail, Context};
use bytemuck::Pod;

use crate::harness::endpoint::{Endpoint, RECEIVE_TIMEOUT_NS};

/// Room for one message of up to 128 bytes (Sample and Command are 128 bytes).
const PAYLOAD_WORDS: usize = 16;

/// One direction: the sequence counter and the payload share the first cache lines, so a
/// reader that sees the new counter usually has the payload's first line as well.
#[repr(C, align(64))]
struct Slot {
    seq: AtomicU64,
    payload: [u64; PAYLOAD_WORDS],
}

/// The mapped file: slot 0 carries parent-to-peer messages, slot 1 peer-to-parent.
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
    region: *mut Region,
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
        let len = core::mem::size_of::<Region>();
        if create {
            // A fresh file reads as zeros: both counters start at 0 (nothing written yet).
            file.set_len(len as u64)
                .with_context(|| format!("cannot size {}", path.display()))?;
        }
        // SAFETY: mapping a file we opened read-write with its full length; the mapping stays
        // valid after the descriptor is closed.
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
        Ok(Self {
            region: ptr.cast::<Region>(),
        })
    }

    fn slot(&self, idx: usize) -> &Slot {
        // SAFETY: the region is mapped and initialised (zeros are a valid `Region`) for the
        // lifetime of `self`; `Slot` is only accessed through atomics and volatile copies.
        unsafe { &(*self.region).slots[idx] }
    }
}

impl Drop for Mapping {
    fn drop(&mut self) {
        // SAFETY: unmapping exactly the region mapped in `open`, which nothing uses any more.
        unsafe { libc::munmap(self.region.cast(), core::mem::size_of::<Region>()) };
    }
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
        const _: () = assert!(core::mem::size_of::<runtime::wire::Sample>() <= PAYLOAD_WORDS * 8);
        const _: () = assert!(core::mem::size_of::<runtime::wire::Command>() <= PAYLOAD_WORDS * 8);
        if core::mem::size_of::<Tx>() > PAYLOAD_WORDS * 8
            || core::mem::size_of::<Rx>() > PAYLOAD_WORDS * 8
        {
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
}

impl<Tx: Pod, Rx: Pod> Endpoint<Tx, Rx> for SeqlockEndpoint<Tx, Rx> {
    fn send(&mut self, value: &Tx) -> anyhow::Result<()> {
        let slot = self.mapping.slot(self.tx_idx);
        slot.seq.store(self.tx_seq + 1, Ordering::Relaxed);
        fence(Ordering::Release);
        // SAFETY: the payload area is large enough (checked in `open`) and 8-byte aligned;
        // `Tx` is plain old data. Only this process writes this slot.
        unsafe { std::ptr::write_volatile(slot.payload.as_ptr() as *mut Tx, *value) };
        self.tx_seq += 2;
        slot.seq.store(self.tx_seq, Ordering::Release);
        Ok(())
    }

    fn receive(&mut self) -> anyhow::Result<Rx> {
        let slot = self.mapping.slot(1 - self.tx_idx);
        let mut n_polls = 0u32;
        let mut give_up_ns = None;
        loop {
            let before = slot.seq.load(Ordering::Acquire);
            if before & 1 == 0 && before > self.rx_seq {
                // SAFETY: as in `send`; `Rx` is plain old data, so any bytes read form a
                // value, and a copy torn by a concurrent write is discarded below.
                let value = unsafe { std::ptr::read_volatile(slot.payload.as_ptr() as *const Rx) };
                fence(Ordering::Acquire);
                if slot.seq.load(Ordering::Relaxed) == before {
                    self.rx_seq = before;
                    return Ok(value);
                }
            }
            n_polls = n_polls.wrapping_add(1);
            if n_polls & 4095 == 0 {
                let now = runtime::clock::monotonic_ns();
                let give_up = *give_up_ns.get_or_insert(now + RECEIVE_TIMEOUT_NS);
                if now > give_up {
                    bail!(
                        "seqlock: no message within {} s",
                        RECEIVE_TIMEOUT_NS / 1_000_000_000
                    );
                }
            }
            std::hint::spin_loop();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use runtime::wire::{Command, Sample};

    #[test]
    fn seqlock_carries_messages_both_ways_between_two_mappings() {
        let instance = runtime::names::unique_instance("seqlock-test");
        let path = std::path::PathBuf::from(format!("/dev/shm/gantry-hil-{instance}.seqlock"));
        let mut parent = SeqlockEndpoint::<Sample, Command>::open(&path, Side::Parent).unwrap();
        let mut peer = SeqlockEndpoint::<Command, Sample>::open(&path, Side::Peer).unwrap();
        for seq in 0..3 {
            parent
                .send(&Sample {
                    seq,
                    ..Sample::default()
                })
                .unwrap();
            assert_eq!(peer.receive().unwrap().seq, seq);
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
}
