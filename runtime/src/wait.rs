//! Wait strategies for "the next message arrived": spin, spin-then-block, block, and
//! predictive (sleep until shortly before the expected arrival, then spin, then block).
//!
//! Why several: on a 2-core machine two busy-polling processes give a fast median but
//! millisecond tails (each steals the other's core); blocking on an iceoryx2 event costs a
//! wake-up (about 20 us here). The predictive strategy uses the fact that samples arrive on a
//! known period: it sleeps through most of the period and spins only around the arrival.

use std::time::Duration;

use crate::clock::{monotonic_ns, sleep_until_ns};
use crate::ipc::{Inbox, IpcError, Origin};

/// Longest spin or guard time a wait strategy takes [us] (one second: beyond it a spin is a
/// mistake, and `us * 1000` stays far inside a nanosecond clock).
pub const MAX_WAIT_US: u64 = 1_000_000;

/// How a process waits for its next message. In scenario files and on the command line it is
/// written in the form [`WaitStrategy::parse`] reads (`"predictive:150:300"`), and parsed once,
/// when the scenario is loaded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum WaitStrategy {
    /// Busy-poll until the message or the deadline.
    Spin,
    /// Busy-poll for `spin_us`, then block on the event.
    SpinThenBlock {
        /// Spin budget [us].
        spin_us: u64,
    },
    /// Block on the event.
    Block,
    /// Sleep until `guard_us` before the expected arrival, spin up to `spin_us` past it,
    /// then block. Without an expected arrival it behaves as spin-then-block.
    Predictive {
        /// How long before the expected arrival to wake [us].
        guard_us: u64,
        /// Spin budget once awake [us].
        spin_us: u64,
    },
}

impl WaitStrategy {
    /// Parses the command-line form: `spin`, `block`, `spin-then-block[:SPIN_US]`,
    /// `predictive[:GUARD_US[:SPIN_US]]`.
    pub fn parse(text: &str) -> Result<Self, String> {
        let mut parts = text.split(':');
        let kind = parts.next().unwrap_or_default();
        let mut number = |name: &str, default: u64| -> Result<u64, String> {
            match parts.next() {
                None => Ok(default),
                Some(v) => match v.parse::<u64>() {
                Ok(us) if us <= MAX_WAIT_US => Ok(us),
                _ => Err(format!(
                    "wait strategy {text:?}: {name} must be a whole number of microseconds up to {MAX_WAIT_US}, got {v:?}"
                )),
            },
            }
        };
        let strategy = match kind {
            "spin" => Self::Spin,
            "block" => Self::Block,
            "spin-then-block" => Self::SpinThenBlock {
                spin_us: number("spin_us", 50)?,
            },
            "predictive" => Self::Predictive {
                guard_us: number("guard_us", 150)?,
                spin_us: number("spin_us", 300)?,
            },
            other => {
                return Err(format!(
                "unknown wait strategy {other:?}; expected spin, block, spin-then-block[:SPIN_US] or predictive[:GUARD_US[:SPIN_US]]"
            ))
            }
        };
        if parts.next().is_some() {
            return Err(format!("wait strategy {text:?} has too many ':' fields"));
        }
        Ok(strategy)
    }

    /// Whether the strategy may block on an event (then the receiver needs a listener).
    pub fn blocks(&self) -> bool {
        !matches!(self, Self::Spin)
    }
}

impl TryFrom<String> for WaitStrategy {
    type Error = String;
    fn try_from(text: String) -> Result<Self, String> {
        Self::parse(&text)
    }
}

impl From<WaitStrategy> for String {
    fn from(strategy: WaitStrategy) -> String {
        strategy.to_string()
    }
}

impl std::str::FromStr for WaitStrategy {
    type Err = String;
    fn from_str(text: &str) -> Result<Self, String> {
        Self::parse(text)
    }
}

impl std::fmt::Display for WaitStrategy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Spin => write!(f, "spin"),
            Self::Block => write!(f, "block"),
            Self::SpinThenBlock { spin_us } => write!(f, "spin-then-block:{spin_us}"),
            Self::Predictive { guard_us, spin_us } => {
                write!(f, "predictive:{guard_us}:{spin_us}")
            }
        }
    }
}

/// Longest single block; bounded so that a stop request is noticed promptly.
const MAX_BLOCK: Duration = Duration::from_millis(20);

/// Receives the next message with `strategy`, giving up at `deadline_ns` (CLOCK_MONOTONIC;
/// `u64::MAX` waits forever). `expected_ns` is when the message is expected (predictive only).
#[inline]
pub fn receive_next<I: Inbox>(
    rx: &mut I,
    strategy: WaitStrategy,
    expected_ns: Option<u64>,
    deadline_ns: u64,
) -> Result<Option<I::Item>, IpcError> {
    Ok(receive_next_from(rx, strategy, expected_ns, deadline_ns)?.map(|(value, _)| value))
}

/// [`receive_next`], with where the message came from.
#[inline]
pub fn receive_next_from<I: Inbox>(
    rx: &mut I,
    strategy: WaitStrategy,
    expected_ns: Option<u64>,
    deadline_ns: u64,
) -> Result<Option<(I::Item, Origin)>, IpcError> {
    if let Some(msg) = rx.try_take()? {
        return Ok(Some(msg));
    }
    let spin_until = match strategy {
        WaitStrategy::Spin => deadline_ns,
        WaitStrategy::Block => 0,
        WaitStrategy::SpinThenBlock { spin_us } => monotonic_ns().saturating_add(spin_us * 1000),
        WaitStrategy::Predictive { guard_us, spin_us } => {
            let now = monotonic_ns();
            match expected_ns {
                Some(expected) if expected > now + guard_us * 1000 => {
                    let wake = (expected - guard_us * 1000).min(deadline_ns);
                    rx.drain_notifications()?;
                    sleep_until_ns(wake);
                    if let Some(msg) = rx.try_take()? {
                        return Ok(Some(msg));
                    }
                    expected.saturating_add(spin_us * 1000)
                }
                _ => now.saturating_add(spin_us * 1000),
            }
        }
    }
    .min(deadline_ns);
    if let Some(msg) = spin(rx, spin_until)? {
        return Ok(Some(msg));
    }
    if matches!(strategy, WaitStrategy::Spin) || !rx.has_listener() {
        // Spin to the deadline (a receiver without listener cannot block).
        return spin(rx, deadline_ns);
    }
    loop {
        if let Some(msg) = rx.try_take()? {
            return Ok(Some(msg));
        }
        let now = monotonic_ns();
        if now >= deadline_ns {
            return Ok(None);
        }
        let remaining = Duration::from_nanos(deadline_ns - now).min(MAX_BLOCK);
        rx.block(remaining)?;
    }
}

/// Polls between two clock reads while spinning: a poll is one atomic load when nothing
/// moved (a few nanoseconds on a lane), a clock read costs tens of them in a VM (13 % of a
/// spinning round trip's samples with 32 polls per read), so reading it often delays
/// noticing a message; 128 polls overshoot a spin end by well under a microsecond.
const POLLS_PER_CLOCK_READ: u32 = 128;

/// Busy-polls `rx` until a message arrives or `until_ns` passes (then `None`).
///
/// The clock is first read after a round of polls, not before: a read at the start (33 ns
/// in the development VM) delayed the first poll after a post, just when an answer may
/// come. A spin that had already ended so polls one round (about half a microsecond) more.
#[inline]
fn spin<I: Inbox>(rx: &mut I, until_ns: u64) -> Result<Option<(I::Item, Origin)>, IpcError> {
    if until_ns == 0 {
        // `block`: no spin; the caller has just looked.
        return Ok(None);
    }
    loop {
        for _ in 0..POLLS_PER_CLOCK_READ {
            if let Some(msg) = rx.try_take()? {
                return Ok(Some(msg));
            }
            std::hint::spin_loop();
        }
        if monotonic_ns() >= until_ns {
            // A last look: the message may have come during the clock read.
            return rx.try_take();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wait_strategies_parse_from_the_command_line_form() {
        assert_eq!(WaitStrategy::parse("spin"), Ok(WaitStrategy::Spin));
        assert_eq!(
            WaitStrategy::parse("spin-then-block:80"),
            Ok(WaitStrategy::SpinThenBlock { spin_us: 80 })
        );
        assert_eq!(
            WaitStrategy::parse("predictive:20:40"),
            Ok(WaitStrategy::Predictive {
                guard_us: 20,
                spin_us: 40
            })
        );
        for strategy in ["spin", "block", "spin-then-block:5", "predictive:1:2"] {
            let parsed = WaitStrategy::parse(strategy).unwrap();
            assert_eq!(parsed.to_string(), strategy);
        }
        assert!(WaitStrategy::parse("poll").unwrap_err().contains("poll"));
        assert!(WaitStrategy::parse("spin-then-block:x")
            .unwrap_err()
            .contains("spin_us"));
    }
}
