"""Shared helpers of the independent CANopen peers (master.py, drives.py) the vcan suite runs.

Both scripts talk to can-bridge with the `canopen` package (https://pypi.org/project/canopen/)
over python-can's SocketCAN interface, reading can-bridge/drive.eds. They check what they
see against CiA 301 / CiA 402 and docs/can.md and report on stdout:

    PY-CHECK ok <name>                  a check that passed
    PY-CHECK FAIL <name>: <detail>      a check that failed (the script exits 1)
    PY-SUMMARY {"sdo_uploads": ..., ...} one JSON line with the counts, last

The Rust case (tests/vm/suite/python.rs) parses those lines.
"""

import json
import sys
import threading
import time

import can


class Checks:
    """Collects named checks; a failure does not stop the script, the summary counts it."""

    def __init__(self):
        self.n_ok = 0
        self.failures = []

    def check(self, name, ok, detail=""):
        if ok:
            self.n_ok += 1
            print(f"PY-CHECK ok {name}", flush=True)
        else:
            self.failures.append(f"{name}: {detail}")
            print(f"PY-CHECK FAIL {name}: {detail}", flush=True)
        return ok

    def equal(self, name, got, want):
        return self.check(name, got == want, f"got {fmt(got)}, want {fmt(want)}")


def fmt(value):
    """Integers in hex (CANopen values read better so), the rest as repr."""
    if isinstance(value, bool) or not isinstance(value, int):
        return repr(value)
    return f"{value:#x}" if value >= 0 else f"-{-value:#x}"


class Recorder(can.Listener):
    """Every frame received, with the kernel's receive time (`time.time()` clock), for waits
    that cannot miss a frame that came before the wait started (canopen's own waits reset
    their flag first). The kernel's time, not when python got to the frame: under TCG the
    notifier thread can be hundreds of milliseconds behind the bus."""

    def __init__(self):
        self.frames = []
        self.cond = threading.Condition()

    def on_message_received(self, msg):
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            return
        with self.cond:
            self.frames.append((msg.timestamp, msg.arbitration_id, bytes(msg.data)))
            self.cond.notify_all()

    def mark(self):
        """Index of the next frame: pass it to `wait` to see only frames after now."""
        with self.cond:
            return len(self.frames)

    def wait(self, pred, start, timeout, after=0.0):
        """The first frame at or after index `start`, received at or after time `after`,
        with pred(cob_id, data), as (time, cob_id, data, index of the next frame), or None
        after `timeout` s."""
        end = time.monotonic() + timeout
        with self.cond:
            idx = start
            while True:
                while idx < len(self.frames):
                    t, cob_id, data = self.frames[idx]
                    idx += 1
                    if t >= after and pred(cob_id, data):
                        return (t, cob_id, data, idx)
                left = end - time.monotonic()
                if left <= 0:
                    return None
                self.cond.wait(left)

    def since(self, start, pred=lambda cob_id, data: True):
        with self.cond:
            return [f for f in self.frames[start:] if pred(f[1], f[2])]


class Counter:
    """Frames sent, by kind, through canopen's Network.send_message (wrapped)."""

    KINDS = (
        (0x000, 0x000, "nmt"),
        (0x080, 0x080, "sync"),
        (0x081, 0x0FF, "emcy"),
        (0x180, 0x4FF, "pdo"),
        (0x500, 0x57F, "pdo"),
        (0x580, 0x5FF, "sdo"),
        (0x600, 0x67F, "sdo"),
        (0x700, 0x77F, "heartbeat"),
    )

    def __init__(self, network):
        self.sent = {}
        send = network.send_message

        def counted(can_id, data, remote=False):
            self.add(can_id)
            return send(can_id, data, remote)

        network.send_message = counted

    def add(self, can_id):
        kind = next((k for lo, hi, k in self.KINDS if lo <= can_id <= hi), "other")
        self.sent[kind] = self.sent.get(kind, 0) + 1


def mapped(pdo_map, index, sub=0):
    """The variable of object index:sub in a PDO map (canopen names record members
    "<object>.<sub-object>", so look them up by index instead)."""
    for var in pdo_map.map:
        if (var.index, var.subindex) == (index, sub):
            return var
    raise KeyError(f"{index:04X}:{sub} is not mapped in {pdo_map.name}")


def received_counts(recorder):
    counts = {}
    for _, cob_id, _ in recorder.since(0):
        kind = next((k for lo, hi, k in Counter.KINDS if lo <= cob_id <= hi), "other")
        counts[kind] = counts.get(kind, 0) + 1
    return counts


def finish(checks, summary):
    """Prints the summary line and exits: 0 when every check passed."""
    summary["checks_ok"] = checks.n_ok
    summary["checks_failed"] = len(checks.failures)
    summary["failures"] = checks.failures
    print("PY-SUMMARY " + json.dumps(summary, sort_keys=True), flush=True)
    sys.exit(0 if not checks.failures else 1)
