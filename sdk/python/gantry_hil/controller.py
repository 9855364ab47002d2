"""The controller side of a gantry-hil instance over the iceoryx2 Python bindings."""

import ctypes
import mmap
import os
import platform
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

# A lane (runtime::ipc::lane): the seqlock in /dev/shm that carries a board's value.
_LANE_MAGIC = int.from_bytes(b"GHILANE1", "little")
_LANE_SEQ_OFFSET = 64
_LANE_VALUE_OFFSET = 72
# How often a read retries a copy a write overlapped before it gives up for now.
_LANE_READ_ATTEMPTS = 64

# Beyond the plant's longest legitimate silence, what a controller allows before it calls
# the plant silent (runtime::scenario::PLANT_SILENCE_MARGIN).
PLANT_SILENCE_MARGIN_S = 1.0


class HilError(Exception):
    """A controller cannot go on; the message names the cause (a variable, a service)."""


class WireLayoutMismatch(HilError):
    """This package's Sample or Command does not have the layout of the running instance."""


def _check_machine():
    machine = platform.machine().lower()
    if machine not in ("x86_64", "amd64"):
        raise HilError(
            f"the Python SDK reads and writes the plant's lanes with plain loads and stores, "
            f"whose order only x86-64 keeps; this machine is {machine!r}: use the Rust or C SDK"
        )


class _Lane:
    """The value of a board: a seqlock of one ctypes struct in the instance's shared memory.

    Python has no atomics: the words are loaded and stored with plain 8-byte accesses, in
    program order, which x86-64 keeps (stores are not reordered with stores, loads not with
    loads), so the seqlock's check holds there; other machines would need fences Python
    cannot issue, and are refused.
    """

    def __init__(self, instance, board, payload, deadline, timeout_s):
        _check_machine()
        path = f"/dev/shm/iox2_hil_{instance}_{board.replace('/', '_')}.lane"
        size = ctypes.sizeof(payload)
        while True:
            mm = self._map(path, size)
            if mm is not None:
                break
            if time.monotonic() > deadline:
                raise HilError(
                    f"the lane of board {board!r} ({path}) did not appear within {timeout_s} s"
                )
            time.sleep(0.01)
        if ctypes.c_uint64.from_buffer(mm, 8).value != size:
            raise WireLayoutMismatch(
                f"wire layout mismatch on the lane {path}: it holds "
                f"{ctypes.c_uint64.from_buffer(mm, 8).value} bytes, this package's "
                f"{payload.type_name()} has {size}"
            )
        self._mm = mm
        self._payload = payload
        self._size = size
        self._seq = ctypes.c_uint64.from_buffer(mm, _LANE_SEQ_OFFSET)
        self._value_addr = ctypes.addressof(ctypes.c_char.from_buffer(mm, _LANE_VALUE_OFFSET))
        self._seen = 0
        # A writer continues the counter (a counter left odd by a dead writer turns even).
        current = self._seq.value
        self._next = current + (current & 1)

    @staticmethod
    def _map(path, size):
        try:
            fd = os.open(path, os.O_RDWR)
        except FileNotFoundError:
            return None
        try:
            length = os.fstat(fd).st_size
            if length < _LANE_VALUE_OFFSET + size:
                return None  # created, not yet sized
            mm = mmap.mmap(fd, length, mmap.MAP_SHARED, mmap.PROT_READ | mmap.PROT_WRITE)
        finally:
            os.close(fd)
        if ctypes.c_uint64.from_buffer(mm, 0).value != _LANE_MAGIC:
            return None  # its creator is still writing the header
        return mm

    def read_new(self):
        """The value if it was written since the last one read, else None."""
        for _ in range(_LANE_READ_ATTEMPTS):
            seq = self._seq.value
            if seq == self._seen:
                return None
            if seq & 1:
                continue  # a write is under way
            value = self._payload.from_buffer_copy(self._mm, _LANE_VALUE_OFFSET)
            if self._seq.value == seq:
                self._seen = seq
                return value
        return None

    def write(self, value):
        """Writes `value`: readers see it from now on (this process is the one writer)."""
        seq = self._next
        self._seq.value = seq + 1
        ctypes.memmove(self._value_addr, ctypes.byref(value), self._size)
        self._seq.value = seq + 2
        self._next = seq + 2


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
        _check_machine()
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
        # The entries are not read or written (the lanes carry the values): holding them
        # checks the layout, as the writer port holds the board's one writer slot.
        self._sample_entry = self._entry(self._reader, PostedSample, f"{base}/sample_board")
        self._sample_lane = _Lane(
            config.instance, "sample_board", PostedSample, deadline, config.startup_timeout_s
        )
        self._last_taken = None
        try:
            self._writer = command_board.writer_builder().create()
        except iox2.WriterCreateError as e:
            raise HilError(
                f"cannot write the command board {command_board_name}: {e} (its one writer "
                "slot is taken: is this controller id started twice?)"
            ) from None
        self._command_entry = self._entry(self._writer, PostedCommand, command_board_name)
        # Opened once the writer slot is ours: a lane has one writer.
        self._command_lane = _Lane(
            config.instance,
            f"command_board/{config.controller_id}",
            PostedCommand,
            deadline,
            config.startup_timeout_s,
        )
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
        """The newest sample if this controller has not taken it yet (its post count moved);
        counts the ones it never saw."""
        posted = self._sample_lane.read_new()
        if posted is None:
            return None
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
        self._command_lane.write(PostedCommand(command, self._n_posted))
        self._notifier.notify()
        self.n_answered += 1

    def samples(self) -> Iterator[Sample]:
        """Every sample until the end of the run; answer each with `send()`."""
        while True:
            sample = self.next()
            if sample is None:
                return
            yield sample
