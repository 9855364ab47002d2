//! What the live view sends, without sockets or shared memory: the latest values of a
//! display period ([`Frame`]) and when to send them ([`Decimator`]).

use recording::format::{self, EventRecord};
use runtime::wire::{self, Command, Sample, Telemetry};

/// Most events kept between two frames; the rest are counted in one event of their own.
pub const MAX_EVENTS_PER_FRAME: usize = 32;

/// The latest of each channel since the last frame was sent.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct Frame {
    /// The newest sample (not the end-of-run one).
    pub sample: Option<Sample>,
    /// The newest command of each controller id.
    pub commands: Vec<Command>,
    /// The newest telemetry record.
    pub telemetry: Option<Telemetry>,
    /// Events (from telemetry flags and the end-of-run sample), at most
    /// [`MAX_EVENTS_PER_FRAME`], with their log time [ns].
    pub events: Vec<(u64, EventRecord)>,
    /// Events beyond [`MAX_EVENTS_PER_FRAME`] since the last frame.
    pub n_events_dropped: u64,
    /// The end-of-run sample arrived.
    pub end_of_run: bool,
}

impl Frame {
    /// Takes a sample into account.
    pub fn on_sample(&mut self, sample: &Sample) {
        if sample.status & wire::SAMPLE_END_OF_RUN != 0 {
            self.end_of_run = true;
            self.push_event(sample.sim_time_ns, format::end_of_run_event(sample));
        } else {
            self.sample = Some(*sample);
        }
    }

    /// Takes a command into account.
    pub fn on_command(&mut self, command: &Command) {
        match self
            .commands
            .iter_mut()
            .find(|c| c.controller_id == command.controller_id)
        {
            Some(latest) => *latest = *command,
            None => self.commands.push(*command),
        }
    }

    /// Takes a telemetry record into account.
    pub fn on_telemetry(&mut self, telemetry: &Telemetry) {
        self.telemetry = Some(*telemetry);
        for event in format::telemetry_events(telemetry) {
            self.push_event(telemetry.sim_time_ns, event);
        }
    }

    fn push_event(&mut self, log_time_ns: u64, event: EventRecord) {
        // Faults and the end of the run always get through.
        let important =
            event.kind == format::event_kind::FAULT || event.kind == format::event_kind::END_OF_RUN;
        if self.events.len() < MAX_EVENTS_PER_FRAME || important {
            self.events.push((log_time_ns, event));
        } else {
            self.n_events_dropped += 1;
        }
    }

    /// Whether there is anything to send.
    pub fn is_empty(&self) -> bool {
        self.sample.is_none()
            && self.commands.is_empty()
            && self.telemetry.is_none()
            && self.events.is_empty()
    }

    /// Empties the frame for the next display period (the end of the run is kept).
    pub fn take(&mut self) -> Frame {
        let end_of_run = self.end_of_run;
        let frame = std::mem::take(self);
        self.end_of_run = end_of_run;
        frame
    }
}

/// When the next frame is due: every `period_ns` of wall-clock time.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Decimator {
    period_ns: u64,
    next_ns: u64,
}

/// Highest display rate [Hz]: Foxglove draws at the screen's rate, far below.
pub const MAX_RATE_HZ: f64 = 1000.0;

impl Decimator {
    /// A decimator sending `rate_hz` frames per second from `now_ns` on.
    pub fn new(rate_hz: f64, now_ns: u64) -> Result<Self, String> {
        if !(rate_hz.is_finite() && rate_hz > 0.0 && rate_hz <= MAX_RATE_HZ) {
            return Err(format!(
                "--rate-hz must be in (0, {MAX_RATE_HZ}] (got {rate_hz})"
            ));
        }
        let period_ns = (1e9 / rate_hz).round() as u64;
        Ok(Self {
            period_ns,
            next_ns: now_ns + period_ns,
        })
    }

    /// Whether a frame is due at `now_ns`; if so, the next one is a period later (never in
    /// the past: a stalled view does not send a burst).
    pub fn due(&mut self, now_ns: u64) -> bool {
        if now_ns < self.next_ns {
            return false;
        }
        self.next_ns += self.period_ns;
        if self.next_ns <= now_ns {
            self.next_ns = now_ns + self.period_ns;
        }
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_frame_keeps_the_latest_of_each_channel_and_a_bounded_number_of_events() {
        let mut frame = Frame::default();
        assert!(frame.is_empty());
        for seq in 0..100u64 {
            frame.on_sample(&Sample {
                seq,
                ..Sample::default()
            });
            frame.on_telemetry(&Telemetry {
                seq,
                flags: wire::TELEMETRY_DEADLINE_MISS,
                ..Telemetry::default()
            });
            for controller_id in [1, 2] {
                frame.on_command(&Command {
                    sample_seq: seq,
                    controller_id,
                    ..Command::default()
                });
            }
        }
        frame.on_telemetry(&Telemetry {
            seq: 100,
            flags: wire::TELEMETRY_FAULT,
            ..Telemetry::default()
        });
        frame.on_sample(&Sample {
            seq: 101,
            status: wire::SAMPLE_END_OF_RUN,
            ..Sample::default()
        });
        assert_eq!(
            frame.sample.unwrap().seq,
            99,
            "the end-of-run sample is an event"
        );
        assert_eq!(frame.telemetry.unwrap().seq, 100);
        assert_eq!(frame.commands.len(), 2);
        assert!(frame.commands.iter().all(|c| c.sample_seq == 99));
        assert_eq!(frame.events.len(), MAX_EVENTS_PER_FRAME + 2);
        // 100 deadline misses: the first MAX_EVENTS_PER_FRAME are kept, the rest counted;
        // the fault and the end of the run get through beyond the bound.
        assert_eq!(frame.n_events_dropped, 100 - MAX_EVENTS_PER_FRAME as u64);
        let kinds: Vec<&str> = frame.events.iter().map(|(_, e)| e.kind.as_str()).collect();
        assert_eq!(&kinds[kinds.len() - 2..], ["fault", "end_of_run"]);
        let sent = frame.take();
        assert!(sent.end_of_run && frame.end_of_run && frame.is_empty());
    }

    #[test]
    fn the_decimator_sends_at_the_display_rate_and_never_in_a_burst() {
        let mut decimator = Decimator::new(50.0, 0).unwrap();
        assert!(!decimator.due(19_999_999));
        assert!(decimator.due(20_000_000));
        assert!(!decimator.due(30_000_000));
        assert!(decimator.due(40_000_000));
        // A view stalled for a second sends one frame, then the rate again.
        assert!(decimator.due(1_040_000_000));
        assert!(!decimator.due(1_050_000_000));
        assert!(Decimator::new(0.0, 0).is_err());
        assert!(Decimator::new(f64::NAN, 0).is_err());
    }
}
