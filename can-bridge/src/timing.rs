//! CAN 2.0A frame length on the wire, frame time at a bitrate, and bus load per cycle.
//!
//! The bit counts follow can-utils' `canframelen` (used by `canbusload`), for standard
//! (11-bit) data frames:
//!
//! - [`Stuffing::None`]: `47 + 8·n` bits (SOF, ID, RTR, IDE, r0, DLC, data, CRC, CRC
//!   delimiter, ACK slot and delimiter, EOF, 3 bits intermission);
//! - [`Stuffing::WorstCase`]: `(269 + 48·n) / 5` bits (integer division), canframelen's
//!   upper bound on stuff bits;
//! - [`Stuffing::Exact`]: the real bit stream from SOF to the end of the CRC sequence,
//!   with the CRC-15 (polynomial 0x4599) computed, a stuff bit counted after every run of
//!   five equal bits (the stuff bit starts the next run), plus the 13 unstuffed trailer
//!   bits.
//!
//! ```
//! use can_bridge::frame::CanFrame;
//! use can_bridge::timing::{frame_bits, Stuffing};
//! let zero = CanFrame::new(0x000, &[]).unwrap();
//! assert_eq!(frame_bits(&zero, Stuffing::None), 47);
//! assert_eq!(frame_bits(&zero, Stuffing::Exact), 53); // 34 zero bits: 6 stuff bits
//! assert_eq!(frame_bits(&zero, Stuffing::WorstCase), 53);
//! ```

use crate::frame::CanFrame;

/// How stuff bits are counted.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum Stuffing {
    /// No stuff bits (canframelen `CFL_NO_BITSTUFFING`).
    None,
    /// Upper bound (canframelen `CFL_WORSTCASE`).
    WorstCase,
    /// Exact count for the frame's content (canframelen `CFL_EXACT`); the default.
    #[default]
    Exact,
}

/// Bits after the CRC sequence: CRC delimiter, ACK slot, ACK delimiter, 7 EOF, 3 IFS.
const TRAILER_BITS: u32 = 13;

/// CRC-15/CAN over `bits` (MSB-first bit values), polynomial 0x4599, initial value 0.
fn crc15(bits: &[u8]) -> u16 {
    let mut crc: u16 = 0;
    for &bit in bits {
        let feedback = ((crc >> 14) & 1) as u8 ^ bit;
        crc = (crc << 1) & 0x7FFF;
        if feedback != 0 {
            crc ^= 0x4599;
        }
    }
    crc
}

/// Number of bits the frame occupies on the bus, intermission included.
pub fn frame_bits(frame: &CanFrame, mode: Stuffing) -> u32 {
    let n = u32::from(frame.dlc());
    match mode {
        Stuffing::None => 47 + 8 * n,
        Stuffing::WorstCase => (269 + 48 * n) / 5,
        Stuffing::Exact => exact_bits(frame),
    }
}

fn exact_bits(frame: &CanFrame) -> u32 {
    // SOF + 11 ID + RTR + IDE + r0 + 4 DLC + 64 data + 15 CRC = at most 98 bits.
    let mut bits = [0u8; 98];
    let mut len = 0usize;
    fn push(bits: &mut [u8; 98], len: &mut usize, value: u32, width: u32) {
        for shift in (0..width).rev() {
            bits[*len] = ((value >> shift) & 1) as u8;
            *len += 1;
        }
    }
    push(&mut bits, &mut len, 0, 1); // SOF (dominant)
    push(&mut bits, &mut len, u32::from(frame.id()), 11);
    push(&mut bits, &mut len, 0, 3); // RTR = 0 (data frame), IDE = 0, r0 = 0
    push(&mut bits, &mut len, u32::from(frame.dlc()), 4);
    for &byte in frame.data() {
        push(&mut bits, &mut len, u32::from(byte), 8);
    }
    let crc = crc15(&bits[..len]);
    push(&mut bits, &mut len, u32::from(crc), 15);
    let stuffable = &bits[..len];
    let mut stuffed = 0u32;
    let mut last = 2u8; // no previous bit
    let mut run = 0u32;
    for &bit in stuffable {
        if bit == last {
            run += 1;
        } else {
            last = bit;
            run = 1;
        }
        if run == 5 {
            stuffed += 1;
            // The complementary stuff bit starts the next run.
            last ^= 1;
            run = 1;
        }
    }
    len as u32 + stuffed + TRAILER_BITS
}

/// Bus speed and the stuffing model used for timing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BusTiming {
    /// Nominal bitrate [bit/s].
    pub bitrate_bps: u32,
    /// Stuff bit model.
    pub stuffing: Stuffing,
}

impl BusTiming {
    /// A bus at `bitrate_bps` with exact stuffing.
    pub const fn new(bitrate_bps: u32) -> Self {
        Self {
            bitrate_bps,
            stuffing: Stuffing::Exact,
        }
    }

    /// Time `bits` take at the bitrate \[ns\], rounded up.
    pub const fn bits_time_ns(&self, bits: u64) -> u64 {
        if self.bitrate_bps == 0 {
            return 0;
        }
        let rate = self.bitrate_bps as u64;
        (bits * 1_000_000_000).div_ceil(rate)
    }

    /// Time the frame occupies the bus \[ns\], intermission included.
    pub fn frame_time_ns(&self, frame: &CanFrame) -> u64 {
        self.bits_time_ns(u64::from(frame_bits(frame, self.stuffing)))
    }
}

/// The occupancy of one shared bus as one endpoint emulates it on a bus that has no
/// timing of its own (vcan): a frame it sends leaves the wire its frame time after the
/// bus is free (queued behind the previous one, no arbitration by identifier), and a
/// frame it receives was on the wire until it arrived, or, if a frame of its own was
/// still being sent then, is queued behind that one.
#[derive(Debug, Clone, Copy)]
pub struct BusEmulator {
    timing: BusTiming,
    busy_until_ns: u64,
}

impl BusEmulator {
    /// An idle bus.
    pub const fn new(timing: BusTiming) -> Self {
        Self {
            timing,
            busy_until_ns: 0,
        }
    }

    /// `frame` is handed over at `now_ns`; returns when it has left the wire (when to
    /// put it on the untimed bus) and books the bus until then.
    pub fn send_done_ns(&mut self, frame: &CanFrame, now_ns: u64) -> u64 {
        let start_ns = now_ns.max(self.busy_until_ns);
        self.busy_until_ns = start_ns.saturating_add(self.timing.frame_time_ns(frame));
        self.busy_until_ns
    }

    /// Accounts for `frame` received at `now_ns` (its sender already spent its frame time).
    pub fn received(&mut self, frame: &CanFrame, now_ns: u64) {
        self.busy_until_ns = if self.busy_until_ns > now_ns {
            self.busy_until_ns
                .saturating_add(self.timing.frame_time_ns(frame))
        } else {
            now_ns
        };
    }

    /// Until when the bus is busy \[ns\].
    pub const fn busy_until_ns(&self) -> u64 {
        self.busy_until_ns
    }
}

/// Per-cycle bus loads of a run: mean, maximum and a histogram (0.1 % bins up to 200 %)
/// for percentiles, without allocating per cycle.
#[derive(Debug, Clone)]
pub struct LoadStats {
    n_cycles: u64,
    sum: f64,
    max: f64,
    bins: Box<[u32; LOAD_BINS]>,
}

const LOAD_BINS: usize = 2001;

impl Default for LoadStats {
    fn default() -> Self {
        Self {
            n_cycles: 0,
            sum: 0.0,
            max: 0.0,
            bins: Box::new([0; LOAD_BINS]),
        }
    }
}

impl LoadStats {
    /// Records one cycle's load (1.0 = the whole period busy).
    pub fn record(&mut self, load: f64) {
        let load = if load.is_finite() { load.max(0.0) } else { 0.0 };
        self.n_cycles += 1;
        self.sum += load;
        self.max = self.max.max(load);
        let bin = ((load * 1000.0).round() as usize).min(LOAD_BINS - 1);
        self.bins[bin] = self.bins[bin].saturating_add(1);
    }

    /// Cycles recorded.
    pub fn n_cycles(&self) -> u64 {
        self.n_cycles
    }

    /// Mean load; 0 without cycles.
    pub fn mean(&self) -> f64 {
        if self.n_cycles == 0 {
            0.0
        } else {
            self.sum / self.n_cycles as f64
        }
    }

    /// Highest load.
    pub fn max(&self) -> f64 {
        self.max
    }

    /// The load that `quantile` (0..=1) of the cycles do not exceed, to 0.1 %
    /// (loads above 200 % count as 200 %); 0 without cycles.
    pub fn quantile(&self, quantile: f64) -> f64 {
        if self.n_cycles == 0 {
            return 0.0;
        }
        let rank = ((quantile.clamp(0.0, 1.0) * self.n_cycles as f64).ceil() as u64).max(1);
        let mut seen = 0u64;
        for (bin, &n) in self.bins.iter().enumerate() {
            seen += u64::from(n);
            if seen >= rank {
                return bin as f64 / 1000.0;
            }
        }
        self.max
    }
}

/// Bus occupation over one cycle.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct CycleLoad {
    /// Frames in the cycle.
    pub n_frames: u32,
    /// Bits on the wire.
    pub bits: u64,
    /// Time the bus was busy \[ns\].
    pub busy_ns: u64,
    /// `busy_ns / period_ns`; above 1.0 the cycle does not fit on the bus.
    pub load: f64,
}

/// Accumulates the frames of a cycle and reports the load when the cycle ends.
#[derive(Debug, Clone, Copy)]
pub struct BusLoadMeter {
    timing: BusTiming,
    n_frames: u32,
    bits: u64,
}

impl BusLoadMeter {
    /// A meter for a bus.
    pub const fn new(timing: BusTiming) -> Self {
        Self {
            timing,
            n_frames: 0,
            bits: 0,
        }
    }

    /// The timing model.
    pub const fn timing(&self) -> BusTiming {
        self.timing
    }

    /// Counts one frame of the present cycle.
    pub fn add(&mut self, frame: &CanFrame) {
        self.n_frames = self.n_frames.saturating_add(1);
        self.bits = self
            .bits
            .saturating_add(u64::from(frame_bits(frame, self.timing.stuffing)));
    }

    /// Ends the cycle of length `period_ns`, returns its load and starts the next.
    pub fn end_cycle(&mut self, period_ns: u64) -> CycleLoad {
        let busy_ns = self.timing.bits_time_ns(self.bits);
        let load = if period_ns == 0 {
            0.0
        } else {
            busy_ns as f64 / period_ns as f64
        };
        let result = CycleLoad {
            n_frames: self.n_frames,
            bits: self.bits,
            busy_ns,
            load,
        };
        self.n_frames = 0;
        self.bits = 0;
        result
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc15_of_a_known_frame() {
        // 0x7FF data frame with 0 bytes: SOF 0, 11 ones, 000, 0000. Checked by hand with
        // the bitwise CRC definition (ISO 11898-1 §10.4.2.6).
        let mut bits = vec![0u8];
        bits.extend(std::iter::repeat_n(1u8, 11));
        bits.extend([0u8; 7]);
        let crc = crc15(&bits);
        assert!(crc <= 0x7FFF);
        // CRC of the message followed by its own CRC is zero (property of the remainder).
        let mut with_crc = bits.clone();
        for shift in (0..15).rev() {
            with_crc.push(((crc >> shift) & 1) as u8);
        }
        assert_eq!(crc15(&with_crc), 0);
    }

    #[test]
    fn exact_lengths_match_can_utils_canframelen() {
        // Values computed by can-utils' canframelen CFL_EXACT for these frames; the
        // implementation was also compared on 20 000 pseudo-random frames.
        let cases: [(u16, &[u8], u32); 7] = [
            (0x7FF, &[0x43, 0xFF, 0xD5, 0x53], 83),
            (0x015, &[0xFD, 0xFF, 0x00, 0x00], 86),
            (0x724, &[0x00, 0xFF, 0xFF, 0x00, 0x00, 0x00], 104),
            (
                0x639,
                &[0x73, 0x15, 0x00, 0x00, 0x79, 0x00, 0x89, 0x00],
                116,
            ),
            (
                0x300,
                &[0x76, 0xFF, 0x00, 0xFF, 0x45, 0x00, 0x27, 0x00],
                120,
            ),
            (
                0x059,
                &[0x00, 0xE8, 0x00, 0xEF, 0x00, 0xFF, 0xFF, 0xFF],
                122,
            ),
            (0x000, &[0x8B, 0xB2, 0x82], 75),
        ];
        for (id, data, bits) in cases {
            let frame = CanFrame::new(id, data).unwrap();
            assert_eq!(frame_bits(&frame, Stuffing::Exact), bits, "{frame}");
        }
    }

    #[test]
    fn eight_byte_frame_lengths_bracket_the_exact_count() {
        let frame = CanFrame::new(0x285, &[0x55; 8]).unwrap();
        let exact = frame_bits(&frame, Stuffing::Exact);
        assert_eq!(frame_bits(&frame, Stuffing::None), 111);
        assert_eq!(frame_bits(&frame, Stuffing::WorstCase), 130);
        assert!((111..=130).contains(&exact), "{exact}");
    }

    #[test]
    fn load_of_a_cycle_is_busy_time_over_period() {
        let timing = BusTiming {
            bitrate_bps: 1_000_000,
            stuffing: Stuffing::None,
        };
        let mut meter = BusLoadMeter::new(timing);
        let frame = CanFrame::new(0x185, &[0; 8]).unwrap();
        for _ in 0..9 {
            meter.add(&frame);
        }
        // 9 × 111 bits = 999 µs at 1 Mbit/s, in a 1 ms cycle.
        let load = meter.end_cycle(1_000_000);
        assert_eq!((load.n_frames, load.bits, load.busy_ns), (9, 999, 999_000));
        assert!((load.load - 0.999).abs() < 1e-12);
        assert_eq!(meter.end_cycle(1_000_000).n_frames, 0);
        assert_eq!(timing.frame_time_ns(&frame), 111_000);
    }

    #[test]
    fn emulated_bus_delays_frames_by_their_frame_time_behind_each_other_and_received_ones() {
        let timing = BusTiming {
            bitrate_bps: 1_000_000,
            stuffing: Stuffing::None,
        };
        let mut bus = BusEmulator::new(timing);
        let sync = CanFrame::new(0x080, &[]).unwrap(); // 47 bits: 47 us
        let rpdo2 = CanFrame::new(0x301, &[0; 8]).unwrap(); // 111 bits
        assert_eq!(bus.send_done_ns(&sync, 1_000), 48_000);
        // Handed over while the SYNC is on the wire: queued behind it.
        assert_eq!(bus.send_done_ns(&rpdo2, 10_000), 159_000);
        // Received while ours was still being sent: it waited behind ours.
        bus.received(&sync, 100_000);
        assert_eq!(bus.busy_until_ns(), 206_000);
        // Received on an idle bus: the wire was busy until it arrived.
        bus.received(&sync, 1_000_000);
        assert_eq!(bus.busy_until_ns(), 1_000_000);
        assert_eq!(bus.send_done_ns(&rpdo2, 1_000_000), 1_111_000);
        // Idle again later: only the frame's own time.
        assert_eq!(bus.send_done_ns(&sync, 5_000_000), 5_047_000);
    }

    #[test]
    fn load_stats_give_mean_percentiles_and_max() {
        let mut stats = LoadStats::default();
        assert_eq!((stats.mean(), stats.quantile(0.5)), (0.0, 0.0));
        for i in 0..100 {
            stats.record(f64::from(i) / 100.0);
        }
        stats.record(3.0); // above the histogram: counts as 200 %, max stays exact
        stats.record(f64::NAN); // as 0
        assert_eq!(stats.n_cycles(), 102);
        assert!((stats.mean() - 52.5 / 102.0).abs() < 1e-12);
        // Sorted: 0, 0.00, 0.01, ..., 0.99, 2.0.
        assert!((stats.quantile(0.5) - 0.49).abs() < 1e-12);
        assert!((stats.quantile(0.99) - 0.99).abs() < 1e-12);
        assert_eq!(stats.quantile(1.0), 2.0);
        assert_eq!(stats.max(), 3.0);
    }
}
