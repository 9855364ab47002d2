"""The wire types of gantry-hil as ctypes structures: Sample and Command, and the two as they
lie on their boards (PostedSample, PostedCommand).

Their type names and layouts are those of `runtime::wire` in the Rust crates; iceoryx2
refuses to connect a process whose structure differs in size or alignment, and
`tests/tests/sdk.rs` compares every field offset with `hil wire-layout --json`.
"""

import ctypes

MAX_DRIVES = 4
MAX_ENCODERS = 4

SAMPLE_FAULT = 1 << 0
SAMPLE_SATURATED = 1 << 1
SAMPLE_PREV_DEADLINE_MISSED = 1 << 2
SAMPLE_END_OF_RUN = 1 << 3


class Sample(ctypes.Structure):
    """What the plant-server publishes every cycle."""

    _fields_ = [
        ("seq", ctypes.c_uint64),
        ("sim_time_ns", ctypes.c_uint64),
        ("publish_ns", ctypes.c_uint64),
        ("encoder_counts", ctypes.c_int64 * MAX_ENCODERS),
        ("current_d_a", ctypes.c_double * MAX_DRIVES),
        ("current_q_a", ctypes.c_double * MAX_DRIVES),
        ("status", ctypes.c_uint32),
        ("n_encoders", ctypes.c_uint16),
        ("n_drives", ctypes.c_uint16),
    ]

    @staticmethod
    def type_name() -> str:
        """The type name both sides register with iceoryx2."""
        return "gantry_hil::Sample"


class Command(ctypes.Structure):
    """What a controller returns for one Sample."""

    _fields_ = [
        ("sample_seq", ctypes.c_uint64),
        ("rx_ns", ctypes.c_uint64),
        ("tx_ns", ctypes.c_uint64),
        ("ud_v", ctypes.c_double * MAX_DRIVES),
        ("uq_v", ctypes.c_double * MAX_DRIVES),
        ("reference_m", ctypes.c_double * MAX_ENCODERS),
        ("controller_id", ctypes.c_uint32),
        ("drive_mask", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        """The type name both sides register with iceoryx2."""
        return "gantry_hil::Command"


class PostedSample(ctypes.Structure):
    """A Sample as it lies on the plant's sample board, with how many the plant posted."""

    _fields_ = [
        ("sample", Sample),
        ("n_posted", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        """The type name both sides register with iceoryx2."""
        return "gantry_hil::PostedSample"


class PostedCommand(ctypes.Structure):
    """A Command as it lies on its controller's command board, with how many were posted."""

    _fields_ = [
        ("command", Command),
        ("n_posted", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        """The type name both sides register with iceoryx2."""
        return "gantry_hil::PostedCommand"


def layout() -> dict:
    """Sizes, alignments and field offsets, in the form of `hil wire-layout --json`."""
    out = {}
    for cls in (Sample, Command, PostedSample, PostedCommand):
        out[cls.type_name()] = {
            "size": ctypes.sizeof(cls),
            "align": ctypes.alignment(cls),
            "fields": {name: getattr(cls, name).offset for name, _ in cls._fields_},
        }
    return out
