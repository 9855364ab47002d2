"""A PD position controller of your own, in the loop through the Python SDK: both gantry
drives follow a 1 mm step. The same law, operation for operation, as examples/rust-pd and
examples/c/pd_controller.c; in lockstep the three give bit-identical runs.

Run it: python3 -m venv .venv && .venv/bin/pip install ./sdk/python
        cargo run --release --bin hil -- run --scenario examples/pd-python.toml
"""

import sys

import gantry_hil

SETPOINT_M = 1e-3
KP_V_PER_M = 1500.0
KD_V_S_PER_M = 5.0
LIMIT_V = 300.0


def clamp(u, lo, hi):
    """As Rust's f64::clamp: the bounds only when u is beyond them."""
    if u < lo:
        return lo
    if u > hi:
        return hi
    return u


def main():
    try:
        controller = gantry_hil.Controller.from_env()
    except gantry_hil.HilError as e:
        print(f"pd_controller.py: error: {e}", file=sys.stderr)
        return 1
    resolution_m = controller.encoder_resolution_m
    period_s = controller.period_s
    previous_m = None
    for sample in controller.samples():
        y_m = [float(sample.encoder_counts[0]) * resolution_m, float(sample.encoder_counts[1]) * resolution_m]
        last_m = y_m if previous_m is None else previous_m
        uq_v = [0.0, 0.0]
        for drive in range(2):
            velocity_m_s = (y_m[drive] - last_m[drive]) / period_s
            u_v = KP_V_PER_M * (SETPOINT_M - y_m[drive]) - KD_V_S_PER_M * velocity_m_s
            uq_v[drive] = clamp(u_v, -LIMIT_V, LIMIT_V)
        controller.send(ud_v=[0.0, 0.0], uq_v=uq_v, reference_m=[SETPOINT_M, SETPOINT_M])
        previous_m = y_m
    print(
        f"pd_controller.py: answered {controller.n_answered} samples, "
        f"skipped {controller.n_skipped}",
        file=sys.stderr,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
