//! Counting of dropped frames per reason, and a rate limiter for the warnings about them.
//!
//! A flood of malformed frames must neither panic nor flood the log: every drop is counted
//! in [`DropCounters`], and [`WarnLimiter`] lets through at most one line per reason per
//! interval, reporting how many were suppressed in between.
//!
//! ```
//! use can_bridge::diag::{DropReason, WarnLimiter};
//! let mut limiter = WarnLimiter::new(1_000_000_000);
//! assert_eq!(limiter.check(DropReason::WrongDlc, 0), Some(0));
//! assert_eq!(limiter.check(DropReason::WrongDlc, 10), None); // suppressed
//! assert_eq!(limiter.check(DropReason::WrongDlc, 1_000_000_000), Some(1));
//! ```

use crate::frame::{FrameError, FrameErrorKind};

/// Why a frame was dropped, without the details: an index into the counters.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum DropReason {
    /// COB-ID outside the implemented subset.
    UnknownCobId,
    /// DLC does not match the object.
    WrongDlc,
    /// A value outside the accepted range.
    OutOfRange,
    /// A PDO that is not mapped.
    NotMapped,
    /// Valid, but not processed in the present NMT state.
    WrongNmtState,
    /// Remote, extended or error frame.
    UnsupportedFormat,
}

impl DropReason {
    /// Number of reasons.
    pub const COUNT: usize = 6;
    /// Every reason, in counter order.
    pub const ALL: [DropReason; Self::COUNT] = [
        Self::UnknownCobId,
        Self::WrongDlc,
        Self::OutOfRange,
        Self::NotMapped,
        Self::WrongNmtState,
        Self::UnsupportedFormat,
    ];

    /// Position in [`DropReason::ALL`].
    pub const fn index(self) -> usize {
        self as usize
    }

    /// Short name for reports, e.g. `wrong_dlc`.
    pub const fn name(self) -> &'static str {
        match self {
            Self::UnknownCobId => "unknown_cob_id",
            Self::WrongDlc => "wrong_dlc",
            Self::OutOfRange => "out_of_range",
            Self::NotMapped => "not_mapped",
            Self::WrongNmtState => "wrong_nmt_state",
            Self::UnsupportedFormat => "unsupported_format",
        }
    }
}

impl FrameErrorKind {
    /// The counter this error belongs to.
    pub const fn reason(&self) -> DropReason {
        match self {
            Self::UnknownCobId => DropReason::UnknownCobId,
            Self::WrongDlc { .. } => DropReason::WrongDlc,
            Self::OutOfRange { .. } => DropReason::OutOfRange,
            Self::NotMapped { .. } => DropReason::NotMapped,
            Self::WrongNmtState { .. } => DropReason::WrongNmtState,
            Self::UnsupportedFormat => DropReason::UnsupportedFormat,
        }
    }
}

impl FrameError {
    /// The counter this error belongs to.
    pub const fn reason(&self) -> DropReason {
        self.kind.reason()
    }
}

/// Dropped-frame counts per [`DropReason`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DropCounters {
    counts: [u64; DropReason::COUNT],
}

impl DropCounters {
    /// Counts one dropped frame.
    pub fn record(&mut self, reason: DropReason) {
        let slot = &mut self.counts[reason.index()];
        *slot = slot.saturating_add(1);
    }

    /// Frames dropped for `reason`.
    pub fn get(&self, reason: DropReason) -> u64 {
        self.counts[reason.index()]
    }

    /// Frames dropped for any reason.
    pub fn total(&self) -> u64 {
        self.counts
            .iter()
            .fold(0u64, |acc, n| acc.saturating_add(*n))
    }
}

/// At most one warning per reason per interval; counts what it suppresses.
#[derive(Debug, Clone, Copy)]
pub struct WarnLimiter {
    interval_ns: u64,
    last_ns: [Option<u64>; DropReason::COUNT],
    suppressed: [u64; DropReason::COUNT],
}

impl WarnLimiter {
    /// A limiter allowing one line per reason every `interval_ns`.
    pub const fn new(interval_ns: u64) -> Self {
        Self {
            interval_ns,
            last_ns: [None; DropReason::COUNT],
            suppressed: [0; DropReason::COUNT],
        }
    }

    /// Asks to print a warning for `reason` at `now_ns`. `Some(n)`: print it, mentioning
    /// the `n` warnings suppressed since the last one; `None`: stay silent (counted).
    pub fn check(&mut self, reason: DropReason, now_ns: u64) -> Option<u64> {
        let idx = reason.index();
        let due = match self.last_ns[idx] {
            None => true,
            Some(last) => now_ns.saturating_sub(last) >= self.interval_ns,
        };
        if due {
            self.last_ns[idx] = Some(now_ns);
            Some(core::mem::take(&mut self.suppressed[idx]))
        } else {
            self.suppressed[idx] = self.suppressed[idx].saturating_add(1);
            None
        }
    }
}

impl Default for WarnLimiter {
    /// One line per second per reason.
    fn default() -> Self {
        Self::new(1_000_000_000)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_flood_yields_one_line_per_second_per_reason_with_suppressed_count() {
        let mut limiter = WarnLimiter::default();
        let mut lines = 0;
        let mut reported_suppressed = 0;
        // 10 000 bad frames over 2.5 s, two reasons interleaved.
        for i in 0..10_000u64 {
            let now_ns = i * 250_000;
            let reason = if i % 2 == 0 {
                DropReason::WrongDlc
            } else {
                DropReason::UnknownCobId
            };
            if let Some(n) = limiter.check(reason, now_ns) {
                lines += 1;
                reported_suppressed += n;
            }
        }
        // t = 0, 1 s, 2 s for each reason.
        assert_eq!(lines, 6);
        assert!(reported_suppressed > 7_000);
    }

    #[test]
    fn counters_saturate_and_total() {
        let mut counters = DropCounters::default();
        counters.record(DropReason::OutOfRange);
        counters.record(DropReason::OutOfRange);
        counters.record(DropReason::NotMapped);
        assert_eq!(counters.get(DropReason::OutOfRange), 2);
        assert_eq!(counters.total(), 3);
        for (idx, reason) in DropReason::ALL.iter().enumerate() {
            assert_eq!(reason.index(), idx);
        }
    }
}
