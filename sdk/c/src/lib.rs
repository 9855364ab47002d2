//! The C API: an opaque handle with open/close, waiting for a sample with a timeout,
//! sending a command, status codes and the last error as a string. No global state: every
//! error after `open` is kept in the handle; `open`'s own error is written into a buffer the
//! caller passes. The header `sdk/include/gantry_hil.h` is generated from this file by
//! cbindgen (a test fails when it is stale); C++ includes it as it is.
//!
//! Every function returns a [`HilStatus`] (or a value that cannot fail) and never unwinds
//! into C: a panic becomes [`HilStatus::HilError`] with its message.

use std::ffi::{c_char, CStr, CString};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::time::Duration;

use hil_sdk::{Config, Controller, Next};

/// Drive slots of a sample and a command (`runtime::wire::MAX_DRIVES`).
pub const HIL_MAX_DRIVES: usize = 4;
/// Encoder slots of a sample and a command (`runtime::wire::MAX_ENCODERS`).
pub const HIL_MAX_ENCODERS: usize = 4;
const _: () = assert!(HIL_MAX_DRIVES == hil_sdk::MAX_DRIVES);
const _: () = assert!(HIL_MAX_ENCODERS == hil_sdk::MAX_ENCODERS);

/// The status of a call.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HilStatus {
    /// Done.
    HilOk = 0,
    /// The plant ended the run: the controller should close and exit.
    HilEndOfRun = 1,
    /// No sample within the timeout.
    HilTimeout = 2,
    /// Failed; `hil_controller_last_error` says why.
    HilError = -1,
    /// A null pointer or a value out of range was passed.
    HilInvalidArgument = -2,
}

/// A Sample as the plant published it (the fields of `runtime::wire::Sample`).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
pub struct HilSample {
    /// Cycle sequence number.
    pub seq: u64,
    /// Simulated time of the sample [ns].
    pub sim_time_ns: u64,
    /// CLOCK_MONOTONIC when it was published [ns].
    pub publish_ns: u64,
    /// Encoder counts, `n_encoders` valid.
    pub encoder_counts: [i64; HIL_MAX_ENCODERS],
    /// Measured d-axis current per drive [A].
    pub current_d_a: [f64; HIL_MAX_DRIVES],
    /// Measured q-axis current per drive [A].
    pub current_q_a: [f64; HIL_MAX_DRIVES],
    /// Status flags (bit 0 fault, 1 saturated, 2 previous deadline missed).
    pub status: u32,
    /// Valid encoder channels.
    pub n_encoders: u16,
    /// Valid drives.
    pub n_drives: u16,
}

/// What a command carries besides what the SDK fills in.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
pub struct HilCommandValues {
    /// d-axis voltage per drive [V] (only owned drives are applied).
    pub ud_v: [f64; HIL_MAX_DRIVES],
    /// q-axis voltage per drive [V].
    pub uq_v: [f64; HIL_MAX_DRIVES],
    /// Reference per encoder channel [m or rad], NaN where none.
    pub reference_m: [f64; HIL_MAX_ENCODERS],
}

/// An open controller (opaque to C).
pub struct HilController {
    controller: Controller,
    last_error: CString,
}

impl HilController {
    fn fail(&mut self, message: String) -> HilStatus {
        self.last_error = CString::new(message.replace('\0', " ")).unwrap_or_default();
        HilStatus::HilError
    }
}

fn write_error(error: *mut c_char, error_len: usize, message: &str) {
    if error.is_null() || error_len == 0 {
        return;
    }
    let bytes = message.as_bytes();
    let n = bytes.len().min(error_len - 1);
    // SAFETY: the caller passes a writable buffer of `error_len` bytes; we write at most
    // `error_len - 1` bytes and the terminating zero.
    unsafe {
        std::ptr::copy_nonoverlapping(bytes.as_ptr(), error.cast::<u8>(), n);
        *error.add(n) = 0;
    }
}

fn panic_text(panic: Box<dyn std::any::Any + Send>) -> String {
    panic
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| panic.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "panic".to_string())
}

/// Opens a controller from the `GANTRY_HIL_*` environment variables that `hil run` sets
/// (see the SDK docs), waiting up to the startup timeout for the plant. On success `*out`
/// holds the handle; on failure the reason is written into `error` (`error_len` bytes).
///
/// # Safety
/// `out` must be valid for a write; `error` null or valid for `error_len` bytes.
#[no_mangle]
pub unsafe extern "C" fn hil_controller_open_from_env(
    out: *mut *mut HilController,
    error: *mut c_char,
    error_len: usize,
) -> HilStatus {
    if out.is_null() {
        write_error(error, error_len, "out is null");
        return HilStatus::HilInvalidArgument;
    }
    let opened = catch_unwind(|| {
        let config = Config::from_env().map_err(|e| runtime::describe_error(&e))?;
        Controller::connect(config).map_err(|e| runtime::describe_error(&e))
    });
    match opened {
        Ok(Ok(controller)) => {
            let handle = Box::new(HilController {
                controller,
                last_error: CString::default(),
            });
            // SAFETY: `out` is valid for a write (checked non-null; the caller's contract).
            unsafe { *out = Box::into_raw(handle) };
            HilStatus::HilOk
        }
        Ok(Err(message)) => {
            write_error(error, error_len, &message);
            HilStatus::HilError
        }
        Err(panic) => {
            write_error(error, error_len, &panic_text(panic));
            HilStatus::HilError
        }
    }
}

/// Closes a controller (null is ignored).
///
/// # Safety
/// `controller` must come from an open function and not be used afterwards.
#[no_mangle]
pub unsafe extern "C" fn hil_controller_close(controller: *mut HilController) {
    if !controller.is_null() {
        // SAFETY: the pointer came from `Box::into_raw` in an open function.
        drop(unsafe { Box::from_raw(controller) });
    }
}

/// Waits up to `timeout_ms` for the next sample and copies it into `*sample`: `HIL_OK`,
/// `HIL_END_OF_RUN` (then close and exit), `HIL_TIMEOUT`, or `HIL_ERROR`.
///
/// # Safety
/// `controller` must be an open handle, `sample` valid for a write.
#[no_mangle]
pub unsafe extern "C" fn hil_controller_wait_sample(
    controller: *mut HilController,
    timeout_ms: u32,
    sample: *mut HilSample,
) -> HilStatus {
    if controller.is_null() || sample.is_null() {
        return HilStatus::HilInvalidArgument;
    }
    // SAFETY: an open handle (the caller's contract), not aliased during the call.
    let handle = unsafe { &mut *controller };
    let timeout = Duration::from_millis(u64::from(timeout_ms));
    let result = catch_unwind(AssertUnwindSafe(|| {
        handle.controller.next_sample_timeout(timeout)
    }));
    match result {
        Ok(Ok(Some(Next::Sample(s)))) => {
            // SAFETY: valid for a write (checked non-null; the caller's contract).
            unsafe {
                *sample = HilSample {
                    seq: s.seq,
                    sim_time_ns: s.sim_time_ns,
                    publish_ns: s.publish_ns,
                    encoder_counts: s.encoder_counts,
                    current_d_a: s.current_d_a,
                    current_q_a: s.current_q_a,
                    status: s.status,
                    n_encoders: s.n_encoders,
                    n_drives: s.n_drives,
                }
            };
            HilStatus::HilOk
        }
        Ok(Ok(Some(Next::EndOfRun { .. }))) => HilStatus::HilEndOfRun,
        Ok(Ok(None)) => HilStatus::HilTimeout,
        Ok(Err(e)) => handle.fail(runtime::describe_error(&e)),
        Err(panic) => handle.fail(panic_text(panic)),
    }
}

/// Sends the command answering the last sample with these values (the SDK fills in the
/// sequence echo, timestamps, controller id and drive mask).
///
/// # Safety
/// `controller` must be an open handle, `values` valid for a read.
#[no_mangle]
pub unsafe extern "C" fn hil_controller_send(
    controller: *mut HilController,
    values: *const HilCommandValues,
) -> HilStatus {
    if controller.is_null() || values.is_null() {
        return HilStatus::HilInvalidArgument;
    }
    // SAFETY: an open handle and a readable value (the caller's contract).
    let (handle, values) = unsafe { (&mut *controller, *values) };
    let result = catch_unwind(AssertUnwindSafe(|| {
        handle.controller.send_with(|command| {
            *command.ud_v = values.ud_v;
            *command.uq_v = values.uq_v;
            *command.reference_m = values.reference_m;
        })
    }));
    match result {
        Ok(Ok(())) => HilStatus::HilOk,
        Ok(Err(e)) => handle.fail(runtime::describe_error(&e)),
        Err(panic) => handle.fail(panic_text(panic)),
    }
}

/// The last error of this handle ("" if none); valid until the next call on the handle.
///
/// # Safety
/// `controller` must be an open handle or null (then "" is returned).
#[no_mangle]
pub unsafe extern "C" fn hil_controller_last_error(
    controller: *const HilController,
) -> *const c_char {
    static EMPTY: &CStr = c"";
    if controller.is_null() {
        return EMPTY.as_ptr();
    }
    // SAFETY: an open handle (the caller's contract).
    unsafe { (*controller).last_error.as_ptr() }
}

/// Length of one encoder count [m], from the configuration.
///
/// # Safety
/// `controller` must be an open handle.
#[no_mangle]
pub unsafe extern "C" fn hil_controller_encoder_resolution_m(
    controller: *const HilController,
) -> f64 {
    if controller.is_null() {
        return f64::NAN;
    }
    // SAFETY: an open handle (the caller's contract).
    unsafe { (*controller).controller.config().encoder_resolution_m }
}

/// The cycle period [s], from the configuration.
///
/// # Safety
/// `controller` must be an open handle.
#[no_mangle]
pub unsafe extern "C" fn hil_controller_period_s(controller: *const HilController) -> f64 {
    if controller.is_null() {
        return f64::NAN;
    }
    // SAFETY: an open handle (the caller's contract).
    unsafe { (*controller).controller.config().period_ns() as f64 * 1e-9 }
}

// The C structs mirror the wire types field for field.
const _: () = assert!(size_of::<HilSample>() == size_of::<runtime::wire::Sample>());
