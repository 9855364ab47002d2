"""The controller side of a gantry-hil instance over the iceoryx2 Python bindings."""

import ctypes
import os
import time
from dataclasses import dataclass, field
from typing import Iterator, Optional, Sequence

import iceoryx2 as iox2

from .wire import (
    MAX_DRIVES,
    MAX_ENCODERS,
    SAMPLE_END_OF_RUN,
    SAMPLE_FAULT,
    Command,
    PostedCommand,
    PostedSample,
    Sample,
)

# The key of the one entry of a board (runtime::ipc's BOARD_KEY).
_BOARD_KEY = ctypes.c_uint64(0)

# Beyond the plant's longest legitimate silence, what a controller allows before it calls
# the plant silent (runtime::scenario::PLANT_SILENCE_MARGIN).
PLANT_SILENCE_MARGIN_S = 1.0


class HilError(Exception):
    """A controller cannot go on; the message names the cause (a variable, a service)."""


class WireLayoutMismatch(HilError):
    """This package's Sample or Command does not have the layout of the running instance."""


def monotonic_ns() -> int:
    """CLOCK_MONOTONIC [ns], the clock of every timestamp of a run."""
    return time.clock_gettime_ns(time.CLOCK_MONOTONIC)


@dataclass
class Config:
    """How a controller joins a run: what `hil run` puts in the GANTRY_HIL_* variables."""

    instance: str
    controller_id: int
    drives: Sequence[int]
    wait: str = "block"
    mode: str = "lockstep"
    rate_hz: float = 10000.0
    period_ns: int = 100000
    startup_timeout_s: float = 20.0
    encoder_resolution_m: float = 1e-7
    scenario: Optional[str] = None
    extra: dict = field(default_factory=dict)

    @staticmethod
    def from_env(env=None) -> "Config":
        """Reads the GANTRY_HIL_* variables; an error names the variable."""
        env = os.environ if env is None else env

        def required(name):
            value = env.get(name)
            if value is None:
                raise HilError(
                    f"{name}: is not set (hil run sets it for the controllers it starts, "
                    "and prints it for attached ones)"
                )
            return value

        def number(name, cast, default):
            text = env.get(name)
            if text is None:
                return default
            try:
                return cast(text)
            except ValueError:
                raise HilError(f"{name}: {text!r} is not a valid value") from None

        try:
            drives = [int(d) for d in required("GANTRY_HIL_DRIVES").split(",")]
        except ValueError:
            raise HilError(
                f"GANTRY_HIL_DRIVES: {env.get('GANTRY_HIL_DRIVES')!r} is not a valid value"
            ) from None
        rate_hz = number("GANTRY_HIL_RATE_HZ", float, 10000.0)
        return Config(
            instance=required("GANTRY_HIL_INSTANCE"),
            controller_id=number("GANTRY_HIL_CONTROLLER_ID", int, None)
            if "GANTRY_HIL_CONTROLLER_ID" in env
            else int(required("GANTRY_HIL_CONTROLLER_ID")),
            drives=drives,
            wait=env.get("GANTRY_HIL_WAIT", "block"),
            mode=env.get("GANTRY_HIL_MODE", "lockstep"),
            rate_hz=rate_hz,
            period_ns=number("GANTRY_HIL_PERIOD_NS", int, int(1e9 / rate_hz + 0.5)),
            startup_timeout_s=number("GANTRY_HIL_STARTUP_TIMEOUT_S", float, 20.0),
            encoder_resolution_m=number("GANTRY_HIL_ENCODER_RESOLUTION_M", float, 1e-7),
            scenario=env.get("GANTRY_HIL_SCENARIO"),
        )

    def plant_silence_limit_s(self) -> float:
        """How long without a sample before the plant counts as silent [s]: twice the
        startup timeout (the plant may wait that long for the commands of a cycle and then
        for its recorders, and ends the run itself when a wait runs out) plus a margin.
        The rule of runtime::scenario::plant_silence_limit."""
        return 2.0 * self.startup_timeout_s + PLANT_SILENCE_MARGIN_S

    @property
    def drive_mask(self) -> int:
        """Bit mask of the owned drives."""
        mask = 0
        for d in self.drives:
            mask |= 1 << d
        return mask


class Controller:
    """A controller connected to an instance.

    `next()` waits for the newest Sample on the plant's sample board (the ones it never saw
    are counted as skipped), `send()` posts the Command answering it on this controller's
    command board. `samples()` iterates until the end of the run.
    """

    def __init__(self, config: Config):
        self.config = config
        for d in config.drives:
            if not 0 <= d < MAX_DRIVES:
                raise HilError(f"GANTRY_HIL_DRIVES: names drive {d}; drives are 0..{MAX_DRIVES}")
        iox2.set_log_level(iox2.LogLevel.Error)
        iox_config = iox2.config.default()
        iox_config.global_cfg.prefix = iox2.FileName.new(f"iox2_hil_{config.instance}_")
        self._node = (
            iox2.NodeBuilder.new()
            .config(iox_config)
            .name(iox2.NodeName.new(f"controller-{config.controller_id}"))
            .signal_handling_mode(iox2.SignalHandlingMode.Disabled)
            .create(iox2.ServiceType.Ipc)
        )
        base = f"hil/{config.instance}"
        deadline = time.monotonic() + config.startup_timeout_s
        # The event services last: the plant creates them after the boards.
        sample_ready = self._open_event(f"{base}/sample_ready", deadline)
        command_ready = self._open_event(f"{base}/command_ready", deadline)
        sample_board = self._open_board(f"{base}/sample_board", deadline)
        command_board_name = f"{base}/command_board/{config.controller_id}"
        command_board = self._open_board(command_board_name, deadline, planned=True)
        self._reader = sample_board.reader_builder().create()
        self._sample_entry = self._entry(self._reader, PostedSample, f"{base}/sample_board")
        self._latest = self._sample_entry.get()
        self._last_taken = None
        try:
            self._writer = command_board.writer_builder().create()
        except iox2.WriterCreateError as e:
            raise HilError(
                f"cannot write the command board {command_board_name}: {e} (its one writer "
                "slot is taken: is this controller id started twice?)"
            ) from None
        self._command_entry = self._entry(self._writer, PostedCommand, command_board_name)
        self._n_posted = 0
        self._listener = sample_ready.listener_builder().create()
        self._notifier = command_ready.notifier_builder().create()
        self._current = None
        self._expected_ns = None
        self.n_answered = 0
        self.n_skipped = 0
        self.fault = False

    @staticmethod
    def from_env() -> "Controller":
        """Connects as `hil run` says in the GANTRY_HIL_* variables."""
        return Controller(Config.from_env())

    @property
    def encoder_resolution_m(self) -> float:
        """Length of one encoder count [m]."""
        return self.config.encoder_resolution_m

    @property
    def period_s(self) -> float:
        """The cycle period [s], as the plant steps it."""
        return self.config.period_ns * 1e-9

    def _open_board(self, name, deadline, planned=False):
        while True:
            try:
                return (
                    self._node.service_builder(iox2.ServiceName.new(name))
                    .blackboard_opener(ctypes.c_uint64)
                    .open()
                )
            except iox2.BlackboardOpenError as e:
                text = str(e)
                if "IncompatibleKeys" in text:
                    raise WireLayoutMismatch(
                        f"wire layout mismatch on service {name!r}: its key is not a u64"
                    ) from None
                if time.monotonic() > deadline:
                    if planned:
                        raise HilError(
                            f"instance {self.config.instance!r} has no command board for "
                            f"controller {self.config.controller_id} within "
                            f"{self.config.startup_timeout_s} s: the run did not plan that "
                            f"controller id, or no plant-server serves it ({text})"
                        ) from None
                    raise HilError(
                        f"no plant-server serves instance {self.config.instance!r}: its services "
                        f"did not appear within {self.config.startup_timeout_s} s ({text})"
                    ) from None
                time.sleep(0.01)

    @staticmethod
    def _entry(port, payload, name):
        try:
            return port.entry(_BOARD_KEY, payload)
        except (iox2.EntryHandleError, iox2.EntryHandleMutError) as e:
            if "EntryDoesNotExist" in str(e):
                raise WireLayoutMismatch(
                    f"wire layout mismatch on service {name!r}: the instance's "
                    f"{payload.type_name()} is not this package's ({ctypes.sizeof(payload)} "
                    "bytes); `hil wire-layout --json` lists the instance's"
                ) from None
            raise HilError(f"cannot use the entry of {name!r}: {e}") from None

    def _open_event(self, name, deadline):
        while True:
            try:
                return self._node.service_builder(iox2.ServiceName.new(name)).event().open()
            except iox2.EventOpenError as e:
                if time.monotonic() > deadline:
                    raise HilError(f"cannot open event service {name!r}: {e}") from None
                time.sleep(0.01)

    def _take(self):
        """The newest sample if this controller has not taken it yet (its post count moved;
        a generation change alone can be spurious); counts the ones it never saw."""
        if self._sample_entry.is_up_to_date(self._latest):
            return None
        self._latest = self._sample_entry.get()
        posted = self._latest.decode_as(PostedSample)
        n = posted.n_posted
        if n == 0 or n == self._last_taken:
            return None
        if self._last_taken is not None and n > self._last_taken:
            self.n_skipped += n - self._last_taken - 1
        self._last_taken = n
        return posted.sample

    def next(self, timeout_s: Optional[float] = None) -> Optional[Sample]:
        """The next sample (the newest waiting), or None at the end of the run. Raises
        HilError when no sample came for `timeout_s` (default: the config's
        plant_silence_limit_s())."""
        timeout_s = self.config.plant_silence_limit_s() if timeout_s is None else timeout_s
        deadline = time.monotonic() + timeout_s
        spin = self.config.wait == "spin"
        while True:
            sample = self._take()
            if sample is not None:
                break
            if time.monotonic() > deadline:
                raise HilError(
                    f"no sample from the plant-server of instance {self.config.instance!r} "
                    f"for {timeout_s} s"
                )
            if not spin:
                # Blocks until the plant notifies (or 20 ms, to notice a silent plant).
                try:
                    self._listener.timed_wait(iox2.Duration.from_millis(20))
                except iox2.ListenerWaitError:
                    pass  # a signal interrupted the wait: look again
        rx_ns = monotonic_ns()
        if sample.status & SAMPLE_END_OF_RUN:
            self._current = None
            self.fault = bool(sample.status & SAMPLE_FAULT)
            return None
        self._current = (sample, rx_ns)
        return sample

    def send(
        self,
        ud_v: Optional[Sequence[float]] = None,
        uq_v: Optional[Sequence[float]] = None,
        reference_m: Optional[Sequence[float]] = None,
    ) -> None:
        """Posts the Command answering the last sample (voltages per drive [V]; the
        reference per encoder channel [m], NaN where none). Unset drives get 0 V."""
        if self._current is None:
            raise HilError("no sample to answer: call next() first (each sample is answered once)")
        sample, rx_ns = self._current
        self._current = None
        command = Command()
        for i, v in enumerate(ud_v or ()):
            command.ud_v[i] = v
        for i, v in enumerate(uq_v or ()):
            command.uq_v[i] = v
        for i in range(MAX_ENCODERS):
            command.reference_m[i] = float("nan")
        for i, v in enumerate(reference_m or ()):
            command.reference_m[i] = v
        command.sample_seq = sample.seq
        command.controller_id = self.config.controller_id
        command.drive_mask = self.config.drive_mask
        command.rx_ns = rx_ns
        command.tx_ns = monotonic_ns()
        self._n_posted += 1
        self._command_entry.update_with_copy(PostedCommand(command, self._n_posted))
        self._notifier.notify()
        self.n_answered += 1

    def samples(self) -> Iterator[Sample]:
        """Every sample until the end of the run; answer each with `send()`."""
        while True:
            sample = self.next()
            if sample is None:
                return
            yield sample
