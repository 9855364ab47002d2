"""gantry-hil controller SDK for Python: put your own controller in the loop.

The controller connects to a running instance as the controller `hil run` names in the
`GANTRY_HIL_*` environment variables, takes each Sample and sends the Command answering it;
the SDK fills in the sequence echo, the timestamps, the controller id and the drive mask.
It speaks the same wire types as the Rust and C SDKs through the iceoryx2 Python bindings
(PyPI `iceoryx2==0.10.0`, the version of the Rust crates).

    import gantry_hil

    controller = gantry_hil.Controller.from_env()
    resolution = controller.encoder_resolution_m
    for sample in controller.samples():
        y1 = sample.encoder_counts[0] * resolution
        controller.send(uq_v=[200.0 * (0.001 - y1), 0.0])
"""

from .controller import Controller, HilError, WireLayoutMismatch
from .wire import Command, Sample, layout

__all__ = ["Command", "Controller", "HilError", "Sample", "WireLayoutMismatch", "layout"]
