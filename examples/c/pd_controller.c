/* A PD position controller of your own, in the loop through the C API of the SDK
 * (sdk/include/gantry_hil.h): both gantry drives follow a 1 mm step. The same law,
 * operation for operation, as examples/rust-pd and examples/python/pd_controller.py.
 *
 * Build: cargo build --release -p hil-sdk-c
 *        cc -O2 -ffp-contract=off -I sdk/include examples/c/pd_controller.c \
 *           -L target/release -lgantry_hil -Wl,-rpath,$PWD/target/release -o target/pd_controller_c
 * Run:   cargo run --release --bin hil -- run --scenario examples/pd-c.toml
 */
#include <math.h>
#include <stdio.h>

#include "gantry_hil.h"

static const double SETPOINT_M = 1e-3;
static const double KP_V_PER_M = 1500.0;
static const double KD_V_S_PER_M = 5.0;
static const double LIMIT_V = 300.0;

static double clamp(double u, double lo, double hi) {
    /* As Rust's f64::clamp: the bounds only when u is beyond them. */
    if (u < lo) return lo;
    if (u > hi) return hi;
    return u;
}

int main(void) {
    char error[512];
    HilController *controller = NULL;
    if (hil_controller_open_from_env(&controller, error, sizeof error) != HIL_OK) {
        fprintf(stderr, "pd_controller: error: %s\n", error);
        return 1;
    }
    const double resolution_m = hil_controller_encoder_resolution_m(controller);
    const double period_s = hil_controller_period_s(controller);
    double previous_m[2] = {0.0, 0.0};
    int have_previous = 0;
    unsigned long answered = 0;
    for (;;) {
        HilSample sample;
        HilStatus status = hil_controller_wait_sample(controller, 20000, &sample);
        if (status == HIL_END_OF_RUN) break;
        if (status != HIL_OK) {
            fprintf(stderr, "pd_controller: error: %s\n",
                    status == HIL_TIMEOUT ? "no sample for 20 s" : hil_controller_last_error(controller));
            hil_controller_close(controller);
            return 1;
        }
        double y_m[2] = {(double)sample.encoder_counts[0] * resolution_m,
                         (double)sample.encoder_counts[1] * resolution_m};
        if (!have_previous) {
            previous_m[0] = y_m[0];
            previous_m[1] = y_m[1];
            have_previous = 1;
        }
        HilCommandValues values = {0};
        for (int i = 0; i < HIL_MAX_ENCODERS; i++) values.reference_m[i] = NAN;
        for (int drive = 0; drive < 2; drive++) {
            double velocity_m_s = (y_m[drive] - previous_m[drive]) / period_s;
            double u_v = KP_V_PER_M * (SETPOINT_M - y_m[drive]) - KD_V_S_PER_M * velocity_m_s;
            values.uq_v[drive] = clamp(u_v, -LIMIT_V, LIMIT_V);
            values.ud_v[drive] = 0.0;
            values.reference_m[drive] = SETPOINT_M;
        }
        previous_m[0] = y_m[0];
        previous_m[1] = y_m[1];
        if (hil_controller_send(controller, &values) != HIL_OK) {
            fprintf(stderr, "pd_controller: error: %s\n", hil_controller_last_error(controller));
            hil_controller_close(controller);
            return 1;
        }
        answered++;
    }
    fprintf(stderr, "pd_controller: answered %lu samples\n", answered);
    hil_controller_close(controller);
    return 0;
}
