//! The C boundary under hostile input (issue 14), one regression test per reproducer: absurd
//! sizes are errors (never an abort or a "capacity overflow" panic), a callback calling back into
//! a busy handle gets an error (never a hang, whichever thread runs it), no call returns OK with a
//! non-finite output, the options structs accept every released layout, and the custom-term
//! callback receives the lengths the header promises.
//!
//! Tests that could hang run under a watchdog, so a regression fails instead of stalling CI.

use std::ffi::{c_int, c_void, CString};
use std::ptr::{null, null_mut};
use std::sync::mpsc;
use std::time::Duration;

use diffmpc::ffi::boundary::last_error;
use diffmpc::ffi::estimator::*;
use diffmpc::ffi::mpc::*;
use diffmpc::ffi::plant::*;
use diffmpc::ffi::status::*;

use DmpcStatus::*;

fn create(config: &str) -> (DmpcStatus, *mut DmpcPlant) {
    let config = CString::new(config).unwrap();
    let mut p = null_mut();
    let status = unsafe { dmpc_plant_create(config.as_ptr(), &mut p) };
    (status, p)
}

fn plant(config: &str) -> *mut DmpcPlant {
    let (status, p) = create(config);
    assert_eq!(status, DMPC_OK, "{}", last_error());
    p
}

fn expect_error(status: DmpcStatus, expected: DmpcStatus, needle: &str) {
    let message = last_error();
    assert_eq!(status, expected, "message: {message}");
    assert!(
        message.contains(needle),
        "message {message:?} does not name {needle:?}"
    );
}

/// Runs `body` on its own thread and fails if it does not finish within `seconds`.
fn within<T: Send + 'static>(seconds: u64, body: impl FnOnce() -> T + Send + 'static) -> T {
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(body());
    });
    rx.recv_timeout(Duration::from_secs(seconds))
        .unwrap_or_else(|_| panic!("no answer within {seconds} s: the call hangs (deadlock?)"))
}

/// A tiny swimmer (32², 500 solver steps per control step, no warm-up) for callback tests.
fn tiny_swimmer(body: &str, grid: &str, gait: &str) -> String {
    format!(
        r#"{{"kind": "swimmer", "grid": {grid}, "dt": 2e-3,
        "rheology": {{"model": "newtonian", "viscosity": 2e-3}},
        "body": {body}, "gait": {gait},
        "periods_per_step": 2, "measure_periods": 1, "warmup_periods": 0}}"#
    )
}

const GRID: &str = r#"{"nx": 32, "ny": 32, "lx": 3.2, "ly": 3.2}"#;
const BODY: &str =
    r#"{"semi_major": 0.5, "semi_minor": 0.06, "center": [1.2, 1.6], "markers": 32}"#;
const GAIT: &str =
    r#"{"frequency": 2.0, "modes": 2, "initial": {"pitch_sin": [0.1], "heave_sin": [0.08]}}"#;

// ---------------------------------------------------------------------------------------------
// Defect 1: absurd sizes.

#[test]
fn absurd_marker_counts_are_config_errors() {
    for markers in ["9007199254740993", "9223372036854775808", "100001"] {
        let body = format!(
            r#"{{"semi_major": 0.5, "semi_minor": 0.06, "center": [1.2, 1.6], "markers": {markers}}}"#
        );
        let (status, p) = create(&tiny_swimmer(&body, GRID, GAIT));
        expect_error(
            status,
            DMPC_ERROR_CONFIG,
            "body.markers: must be between 3 and 100000",
        );
        assert!(p.is_null());
    }
}

#[test]
fn absurd_mode_counts_are_config_errors() {
    let gait = r#"{"frequency": 2.0, "modes": 1099511627776}"#;
    let (status, p) = create(&tiny_swimmer(BODY, GRID, gait));
    expect_error(
        status,
        DMPC_ERROR_CONFIG,
        "gait.modes: must be between 1 and 1000",
    );
    assert!(p.is_null());
}

#[test]
fn absurd_grids_are_config_errors() {
    let huge = r#"{"nx": 4294967296, "ny": 4294967296, "lx": 3.2, "ly": 3.2}"#;
    let (status, _) = create(&tiny_swimmer(BODY, huge, GAIT));
    expect_error(status, DMPC_ERROR_CONFIG, "grid.nx: must be between");
    // Each side within its limit, the product not.
    let wide = r#"{"nx": 8192, "ny": 8192, "lx": 3.2, "ly": 3.2}"#;
    let (status, _) = create(&tiny_swimmer(BODY, wide, GAIT));
    expect_error(
        status,
        DMPC_ERROR_CONFIG,
        "exceeds the limit of 16777216 cells",
    );
}

#[test]
fn absurd_step_counts_and_threads_are_config_errors() {
    // dt so small that one period is 1e300 solver steps.
    let config = tiny_swimmer(BODY, GRID, GAIT).replace("\"dt\": 2e-3", "\"dt\": 1e-300");
    let (status, _) = create(&config);
    expect_error(status, DMPC_ERROR_CONFIG, "solver steps exceeds the limit");
    let config = tiny_swimmer(BODY, GRID, GAIT).replace(
        "\"periods_per_step\": 2",
        "\"periods_per_step\": 18446744073709551615",
    );
    let (status, _) = create(&config);
    expect_error(
        status,
        DMPC_ERROR_CONFIG,
        "periods_per_step: must be between 1 and",
    );
    let config =
        tiny_swimmer(BODY, GRID, GAIT).replace("\"warmup_periods\": 0", "\"warmup_periods\": 1e30");
    let (status, _) = create(&config);
    expect_error(status, DMPC_ERROR_CONFIG, "warmup_periods");
    let config = tiny_swimmer(BODY, GRID, GAIT).replace(
        "\"warmup_periods\": 0",
        "\"warmup_periods\": 0, \"threads\": 1099511627776",
    );
    let (status, _) = create(&config);
    expect_error(
        status,
        DMPC_ERROR_CONFIG,
        "threads: must be between 0 and 1024",
    );
}

const LINEAR: &str = r#"{"kind": "linear", "A": [[0.9]], "B": [[1.0]], "C": [[1.0]],
  "x0": [0.0], "parameters": ["A.0.0"]}"#;
const OBJECTIVE: &str =
    r#"{"terms": [{"type": "track", "outputs": [0], "reference": [1.0], "weight": 1.0}]}"#;

fn mpc_with(p: *const DmpcPlant, options: &DmpcMpcOptions) -> (DmpcStatus, *mut DmpcMpc) {
    let objective = CString::new(OBJECTIVE).unwrap();
    let mut m = null_mut();
    let status = unsafe { dmpc_mpc_create(p, options, objective.as_ptr(), &mut m) };
    (status, m)
}

fn mpc_options() -> DmpcMpcOptions {
    let mut o = std::mem::MaybeUninit::<DmpcMpcOptions>::uninit();
    assert_eq!(unsafe { dmpc_mpc_options_default(o.as_mut_ptr()) }, DMPC_OK);
    unsafe { o.assume_init() }
}

fn estimator_options() -> DmpcEstimatorOptions {
    let mut o = std::mem::MaybeUninit::<DmpcEstimatorOptions>::uninit();
    assert_eq!(
        unsafe { dmpc_estimator_options_default(o.as_mut_ptr()) },
        DMPC_OK
    );
    unsafe { o.assume_init() }
}

#[test]
fn absurd_horizons_are_invalid_arguments() {
    let p = plant(LINEAR);
    for horizon in [1usize << 40, usize::MAX, 1_000_001] {
        let mut o = mpc_options();
        o.horizon = horizon;
        let (status, m) = mpc_with(p, &o);
        expect_error(
            status,
            DMPC_ERROR_INVALID_ARGUMENT,
            "horizon must be ≤ 1000000",
        );
        assert!(m.is_null());
    }
    unsafe { dmpc_plant_free(p) };
}

#[test]
fn a_horizon_within_the_limit_that_overflows_memory_is_out_of_memory_not_an_abort() {
    // 1e6 stages × 1e6... cannot be reached with a small plant; a wide linear plant (nu = 2^13
    // inputs) and the longest horizon ask for 8.2e9 doubles per plan buffer.
    let nu = 1 << 13;
    let b_row = vec!["1e-3"; nu].join(",");
    let config = format!(
        r#"{{"kind": "linear", "A": [[0.5]], "B": [[{b_row}]], "C": [[1.0]], "x0": [0.0],
        "parameters": ["A.0.0"]}}"#
    );
    let p = plant(&config);
    let mut o = mpc_options();
    o.horizon = 1_000_000;
    let (status, m) = mpc_with(p, &o);
    // Either the allocator refuses (OUT_OF_MEMORY) or, with overcommit, the zeroed buffers are
    // mapped lazily and the create succeeds: both are answers; an abort is not.
    if status == DMPC_OK {
        unsafe { dmpc_mpc_free(m) };
    } else {
        expect_error(status, DMPC_ERROR_OUT_OF_MEMORY, "mpc: plan (horizon × nu)");
    }
    unsafe { dmpc_plant_free(p) };
}

#[test]
fn absurd_estimator_capacities_are_invalid_arguments() {
    let p = plant(LINEAR);
    let mut o = estimator_options();
    o.capacity = usize::MAX;
    o.window = 10;
    let mut e = null_mut();
    let status = unsafe { dmpc_estimator_create(p, &o, &mut e) };
    expect_error(
        status,
        DMPC_ERROR_INVALID_ARGUMENT,
        "capacity must be between 1 and 10000000",
    );
    assert!(e.is_null());
    unsafe { dmpc_plant_free(p) };
}

#[test]
fn the_new_status_has_a_name() {
    let name = unsafe { std::ffi::CStr::from_ptr(dmpc_status_string(11)) };
    assert_eq!(name.to_str().unwrap(), "DMPC_ERROR_OUT_OF_MEMORY");
    let name = unsafe { std::ffi::CStr::from_ptr(dmpc_status_string(12)) };
    assert_eq!(name.to_str().unwrap(), "DMPC_ERROR_CALLBACK");
    assert_eq!(DmpcStatus::ALL.len(), 13);
}

// ---------------------------------------------------------------------------------------------
// Defect 3: never OK with a non-finite output.

const DOUBLING: &str = r#"{"kind": "linear", "A": [[2.0]], "B": [[1.0]], "C": [[1.0]],
  "x0": [1.0], "parameters": ["A.0.0"]}"#;

fn rollout(p: *const DmpcPlant, u: &[f64], theta: &[f64], y: &mut [f64]) -> DmpcStatus {
    unsafe {
        dmpc_rollout(
            p,
            null(),
            0,
            u.as_ptr(),
            u.len(),
            theta.as_ptr(),
            theta.len(),
            y.as_mut_ptr(),
            y.len(),
            null_mut(),
            0,
        )
    }
}

fn gradient(p: *const DmpcPlant, u: &[f64], theta: &[f64], u_bar: &mut [f64]) -> DmpcStatus {
    // The doubling plant has ny = nu = 1: one cotangent per step.
    let y_bar = vec![1.0; u_bar.len()];
    let mut theta_bar = vec![0.0; theta.len()];
    unsafe {
        dmpc_gradient(
            p,
            null(),
            0,
            u.as_ptr(),
            u.len(),
            theta.as_ptr(),
            theta.len(),
            y_bar.as_ptr(),
            y_bar.len(),
            null(),
            0,
            u_bar.as_mut_ptr(),
            u_bar.len(),
            theta_bar.as_mut_ptr(),
            theta_bar.len(),
            null_mut(),
            0,
        )
    }
}

#[test]
fn an_overflowing_linear_rollout_is_a_numerical_error_naming_the_step() {
    let p = plant(DOUBLING);
    let u = vec![0.0; 1100];
    let mut y = vec![7.0; 1100];
    // 2^1024 overflows: x_1024 = inf is the state after step 1023.
    let status = rollout(p, &u, &[2.0], &mut y);
    expect_error(
        status,
        DMPC_ERROR_NUMERICAL,
        "rollout step 1023: x_next[0] is inf",
    );
    assert!(y.iter().all(|&v| v == 7.0), "outputs untouched on failure");
    let mut u_bar = vec![5.0; 1100];
    let status = gradient(p, &u, &[2.0], &mut u_bar);
    expect_error(
        status,
        DMPC_ERROR_NUMERICAL,
        "rollout step 1023: x_next[0] is inf",
    );
    assert!(u_bar.iter().all(|&v| v == 5.0));
    // A shorter rollout of the same plant is fine, and its gradient too (θ̄ ~ 2^100, finite).
    let mut y = vec![0.0; 100];
    assert_eq!(rollout(p, &u[..100], &[2.0], &mut y), DMPC_OK);
    assert!(y.iter().all(|v| v.is_finite()));
    unsafe { dmpc_plant_free(p) };
}

#[test]
fn a_gradient_that_overflows_in_the_reverse_pass_is_a_numerical_error() {
    // x stays finite (y = x ≤ 2^1000) but θ̄ = Σ y̅ ∂y/∂A sums terms ~ t·2^t and overflows.
    let p = plant(DOUBLING);
    let u = vec![0.0; 1020];
    let mut y = vec![0.0; 1020];
    assert_eq!(rollout(p, &u, &[2.0], &mut y), DMPC_OK, "{}", last_error());
    let mut u_bar = vec![0.0; 1020];
    let status = gradient(p, &u, &[2.0], &mut u_bar);
    expect_error(status, DMPC_ERROR_NUMERICAL, "gradient step");
    unsafe { dmpc_plant_free(p) };
}

#[test]
fn huge_inputs_that_overflow_a_step_are_numerical_errors() {
    let p = plant(DOUBLING);
    for big in [1e154, 1e200, 1e308] {
        // y_1 = 2 x_1 ... with x_1 = 1e308: the product overflows within a few steps.
        let u = vec![big, big, big];
        let mut y = vec![0.0; 3];
        let status = rollout(p, &u, &[2.0], &mut y);
        if big >= 1e308 {
            expect_error(status, DMPC_ERROR_NUMERICAL, "rollout step");
        } else {
            assert_eq!(status, DMPC_OK, "{}", last_error());
            assert!(y.iter().all(|v| v.is_finite()));
        }
        // x = 10 and A = 1e308: A x overflows whatever u is.
        assert_eq!(
            unsafe { dmpc_plant_set_state(p, [10.0].as_ptr(), 1) },
            DMPC_OK
        );
        let mut y1 = [0.0];
        let status = unsafe {
            dmpc_plant_step(
                p,
                [big].as_ptr(),
                1,
                [1e308].as_ptr(),
                1,
                y1.as_mut_ptr(),
                1,
            )
        };
        expect_error(
            status,
            DMPC_ERROR_NUMERICAL,
            "plant step 0: x_next[0] is inf",
        );
        let mut x = [0.0];
        assert_eq!(
            unsafe { dmpc_plant_get_state(p, x.as_mut_ptr(), 1) },
            DMPC_OK
        );
        assert_eq!(x[0], 10.0, "a failed step leaves the state alone");
    }
    unsafe { dmpc_plant_free(p) };
}

#[test]
fn the_ipf_line_with_a_400_m_quadrupole_fails_alike_in_rollout_and_gradient() {
    let text = std::fs::read_to_string("data/ipf/plant.json").unwrap();
    let mut config: serde_json::Value = serde_json::from_str(&text).unwrap();
    let elements = config["elements"].as_array_mut().unwrap();
    let quad = elements
        .iter_mut()
        .find(|e| e["type"] == "quadrupole")
        .unwrap();
    quad["length"] = serde_json::json!(400.0);
    let p = plant(&config.to_string());
    let mut dims = DmpcDims::default();
    assert_eq!(unsafe { dmpc_plant_dims(p, &mut dims) }, DMPC_OK);
    let mut u = vec![0.0; dims.nu];
    let mut theta = vec![0.0; dims.ntheta];
    assert_eq!(
        unsafe { dmpc_plant_nominal_input(p, u.as_mut_ptr(), dims.nu) },
        DMPC_OK
    );
    assert_eq!(
        unsafe { dmpc_plant_nominal_theta(p, theta.as_mut_ptr(), dims.ntheta) },
        DMPC_OK
    );
    let mut y = vec![0.0; dims.ny];
    let rollout_status = rollout(p, &u, &theta, &mut y);
    let rollout_message = last_error();
    let mut u_bar = vec![0.0; dims.nu];
    let y_bar = vec![1.0; dims.ny];
    let gradient_status = unsafe {
        dmpc_gradient(
            p,
            null(),
            0,
            u.as_ptr(),
            u.len(),
            theta.as_ptr(),
            theta.len(),
            y_bar.as_ptr(),
            y_bar.len(),
            null(),
            0,
            u_bar.as_mut_ptr(),
            u_bar.len(),
            null_mut(),
            0,
            null_mut(),
            0,
        )
    };
    assert_eq!(
        rollout_status,
        gradient_status,
        "{rollout_message} / {}",
        last_error()
    );
    if rollout_status == DMPC_OK {
        assert!(y.iter().chain(&u_bar).all(|v| v.is_finite()));
    } else {
        assert_eq!(rollout_status, DMPC_ERROR_NUMERICAL, "{rollout_message}");
        assert!(
            rollout_message.contains("rollout step 0"),
            "{rollout_message}"
        );
    }
    // Inputs of 1e154..1e308 on the IPF line: finite sizes or a numerical error, never OK with
    // inf/NaN.
    for big in [1e154, 1e200, 1e308, -1e308] {
        let u = vec![big; dims.nu];
        let mut y = vec![0.0; dims.ny];
        let status = rollout(p, &u, &theta, &mut y);
        if status == DMPC_OK {
            assert!(
                y.iter().all(|v| v.is_finite()),
                "OK with {y:?} at u = {big}"
            );
        } else {
            expect_error(status, DMPC_ERROR_NUMERICAL, "rollout step 0");
        }
    }
    unsafe { dmpc_plant_free(p) };
}

#[test]
fn standard_errors_that_overflow_are_a_numerical_error() {
    let p = plant(
        LINEAR
            .replace("\"C\": [[1.0]]", "\"C\": [[1.0]], \"D\": [[0.5]]")
            .replace("A.0.0", "D.0.0")
            .as_str(),
    );
    let mut o = estimator_options();
    o.output_scale = 1e300;
    let mut e = null_mut();
    assert_eq!(
        unsafe { dmpc_estimator_create(p, &o, &mut e) },
        DMPC_OK,
        "{}",
        last_error()
    );
    for k in 0..3 {
        let u = [0.1 * (k as f64 + 1.0)];
        let status =
            unsafe { dmpc_estimator_push(e, [0.0].as_ptr(), 1, u.as_ptr(), 1, [0.2].as_ptr(), 1) };
        assert_eq!(status, DMPC_OK, "{}", last_error());
    }
    let mut se = [-1.0];
    let status =
        unsafe { dmpc_estimator_standard_errors(e, [0.5].as_ptr(), 1, se.as_mut_ptr(), 1) };
    if status == DMPC_OK {
        assert!(se[0].is_finite(), "OK with se = {}", se[0]);
    } else {
        expect_error(status, DMPC_ERROR_NUMERICAL, "se");
        assert_eq!(se[0], -1.0);
    }
    unsafe {
        dmpc_estimator_free(e);
        dmpc_plant_free(p);
    }
}

// ---------------------------------------------------------------------------------------------
// Defect 2: a callback calling back into a busy handle gets an error, never a hang.

struct Reentry {
    plant: *const DmpcPlant,
    mpc: *const DmpcMpc,
    estimator: *const DmpcEstimator,
    statuses: Vec<DmpcStatus>,
    messages: Vec<String>,
}

impl Reentry {
    fn new() -> Box<Reentry> {
        Box::new(Reentry {
            plant: null(),
            mpc: null(),
            estimator: null(),
            statuses: vec![],
            messages: vec![],
        })
    }
}

/// Calls back into every handle it knows, records what it got, and cancels.
unsafe extern "C" fn reenter_and_cancel(_fraction: f64, user_data: *mut c_void) -> c_int {
    let r = unsafe { &mut *(user_data as *mut Reentry) };
    let mut dims = DmpcDims::default();
    let mut n = 0usize;
    let mut one = [0.0];
    if !r.plant.is_null() {
        r.statuses
            .push(unsafe { dmpc_plant_dims(r.plant, &mut dims) });
        r.messages.push(last_error());
    }
    if !r.mpc.is_null() {
        r.statuses
            .push(unsafe { dmpc_mpc_plan(r.mpc, one.as_mut_ptr(), 1) });
        r.messages.push(last_error());
    }
    if !r.estimator.is_null() {
        r.statuses
            .push(unsafe { dmpc_estimator_record_count(r.estimator, &mut n) });
        r.messages.push(last_error());
    }
    0
}

struct Sendable<T>(T);
// SAFETY: the tests hand each pointer to exactly one thread at a time.
unsafe impl<T> Send for Sendable<T> {}

fn assert_refused(r: &Reentry, expected: usize) {
    assert_eq!(r.statuses.len(), expected, "{:?}", r.messages);
    for (status, message) in r.statuses.iter().zip(&r.messages) {
        assert_eq!(*status, DMPC_ERROR_INVALID_ARGUMENT, "{message}");
        assert!(message.contains("re-entrant call"), "{message}");
    }
}

#[test]
fn a_swimmer_progress_callback_calling_back_into_its_plant_gets_an_error_not_a_deadlock() {
    let config = tiny_swimmer(BODY, GRID, GAIT);
    let r = within(120, move || {
        let p = plant(&config);
        let mut r = Reentry::new();
        r.plant = p;
        let data = &mut *r as *mut Reentry as *mut c_void;
        assert_eq!(
            unsafe { dmpc_plant_set_progress(p, Some(reenter_and_cancel), data) },
            DMPC_OK
        );
        let mut dims = DmpcDims::default();
        assert_eq!(unsafe { dmpc_plant_dims(p, &mut dims) }, DMPC_OK);
        let u = vec![0.0; dims.nu];
        let theta = vec![-6.2; dims.ntheta];
        let mut y = vec![0.0; dims.ny];
        let status = unsafe {
            dmpc_plant_step(
                p,
                u.as_ptr(),
                u.len(),
                theta.as_ptr(),
                theta.len(),
                y.as_mut_ptr(),
                y.len(),
            )
        };
        expect_error(
            status,
            DMPC_ERROR_CANCELLED,
            "stopped by the progress callback",
        );
        // Free again afterwards.
        assert_eq!(unsafe { dmpc_plant_dims(p, &mut dims) }, DMPC_OK);
        unsafe { dmpc_plant_free(p) };
        Sendable(r)
    });
    assert_refused(&r.0, 1);
}

#[test]
fn progress_callbacks_inherited_by_a_controller_and_an_estimator_cannot_deadlock_them() {
    let config = tiny_swimmer(BODY, GRID, GAIT);
    let (mpc_side, estimator_side) = within(120, move || {
        let p = plant(&config);
        let mut dims = DmpcDims::default();
        assert_eq!(unsafe { dmpc_plant_dims(p, &mut dims) }, DMPC_OK);
        let mut x = vec![0.0; dims.nx];
        assert_eq!(
            unsafe { dmpc_plant_get_state(p, x.as_mut_ptr(), dims.nx) },
            DMPC_OK
        );
        let theta = vec![-6.2; dims.ntheta];
        let u = vec![0.0; dims.nu];

        let mut rm = Reentry::new();
        let data = &mut *rm as *mut Reentry as *mut c_void;
        assert_eq!(
            unsafe { dmpc_plant_set_progress(p, Some(reenter_and_cancel), data) },
            DMPC_OK
        );
        let mut o = mpc_options();
        o.horizon = 1;
        o.max_iterations = 1;
        let objective = CString::new(
            r#"{"terms":[{"type":"ratio","num":0,"den":1,"maximize":true,"weight":1.0}]}"#,
        )
        .unwrap();
        let mut m = null_mut();
        let status = unsafe { dmpc_mpc_create(p, &o, objective.as_ptr(), &mut m) };
        assert_eq!(status, DMPC_OK, "{}", last_error());
        rm.mpc = m;
        rm.plant = p; // idle: the controller owns a copy, so this one must answer normally
        let mut u_apply = vec![0.0; dims.nu];
        let status = unsafe {
            dmpc_mpc_solve(
                m,
                x.as_ptr(),
                x.len(),
                theta.as_ptr(),
                theta.len(),
                u.as_ptr(),
                u.len(),
                u_apply.as_mut_ptr(),
                u_apply.len(),
                null_mut(),
            )
        };
        expect_error(
            status,
            DMPC_ERROR_CANCELLED,
            "stopped by the progress callback",
        );
        unsafe { dmpc_mpc_free(m) };

        let mut re = Reentry::new();
        let data = &mut *re as *mut Reentry as *mut c_void;
        assert_eq!(
            unsafe { dmpc_plant_set_progress(p, Some(reenter_and_cancel), data) },
            DMPC_OK
        );
        let mut o = estimator_options();
        o.solver = 1;
        let mut e = null_mut();
        assert_eq!(
            unsafe { dmpc_estimator_create(p, &o, &mut e) },
            DMPC_OK,
            "{}",
            last_error()
        );
        re.estimator = e;
        let y = vec![0.1; dims.ny];
        assert_eq!(
            unsafe {
                dmpc_estimator_push(
                    e,
                    x.as_ptr(),
                    x.len(),
                    u.as_ptr(),
                    u.len(),
                    y.as_ptr(),
                    y.len(),
                )
            },
            DMPC_OK
        );
        let mut estimate = theta.clone();
        let status =
            unsafe { dmpc_estimate_theta(e, estimate.as_mut_ptr(), estimate.len(), null_mut()) };
        expect_error(
            status,
            DMPC_ERROR_CANCELLED,
            "stopped by the progress callback",
        );
        unsafe {
            dmpc_estimator_free(e);
            dmpc_plant_free(p);
        }
        (Sendable(rm), Sendable(re))
    });
    let rm = mpc_side.0;
    // The plant handle was idle: dims answered; the controller was busy: refused.
    assert_eq!(rm.statuses.len(), 2, "{:?}", rm.messages);
    assert_eq!(rm.statuses[0], DMPC_OK, "{}", rm.messages[0]);
    assert_eq!(
        rm.statuses[1], DMPC_ERROR_INVALID_ARGUMENT,
        "{}",
        rm.messages[1]
    );
    assert!(rm.messages[1].contains("re-entrant call: the mpc handle is busy"));
    assert_refused(&estimator_side.0, 1);
}

/// A custom term that calls back into its own controller.
unsafe extern "C" fn reentrant_term(
    _y: *const f64,
    _ny: usize,
    _u: *const f64,
    _nu: usize,
    _horizon: usize,
    _y_bar: *mut f64,
    _u_bar: *mut f64,
    loss: *mut f64,
    user_data: *mut c_void,
) -> c_int {
    let r = unsafe { &mut *(user_data as *mut Reentry) };
    let mut one = [0.0];
    r.statuses
        .push(unsafe { dmpc_mpc_plan(r.mpc, one.as_mut_ptr(), 1) });
    r.messages.push(last_error());
    unsafe { *loss = 0.0 };
    0
}

#[test]
fn a_custom_term_calling_back_into_its_controller_gets_an_error_not_a_deadlock() {
    let r = within(60, || {
        let p = plant(LINEAR);
        let mut r = Reentry::new();
        let term = DmpcCustomTerm {
            evaluate: Some(reentrant_term),
            user_data: &mut *r as *mut Reentry as *mut c_void,
            weight: 1.0,
        };
        let mut o = mpc_options();
        o.horizon = 1;
        o.max_iterations = 2;
        let mut m = null_mut();
        let status = unsafe { dmpc_mpc_create_with_terms(p, &o, null(), &term, 1, &mut m) };
        assert_eq!(status, DMPC_OK, "{}", last_error());
        r.mpc = m;
        let mut u_apply = [0.0];
        let status = unsafe {
            dmpc_mpc_solve(
                m,
                [0.0].as_ptr(),
                1,
                [0.9].as_ptr(),
                1,
                [0.0].as_ptr(),
                1,
                u_apply.as_mut_ptr(),
                1,
                null_mut(),
            )
        };
        assert_eq!(status, DMPC_OK, "{}", last_error());
        unsafe {
            dmpc_mpc_free(m);
            dmpc_plant_free(p);
        }
        Sendable(r)
    });
    let r = r.0;
    assert!(!r.statuses.is_empty());
    assert_refused(&r, r.statuses.len());
}

// ---------------------------------------------------------------------------------------------
// Extras: rate limits, panics during a create, options layouts.

#[test]
fn null_zero_du_max_means_no_rate_limit() {
    let p = plant(LINEAR);
    let mut o = mpc_options();
    o.max_iterations = 200;
    o.learning_rate = 0.1;
    let (status, m) = mpc_with(p, &o);
    assert_eq!(status, DMPC_OK, "{}", last_error());
    let (lo, hi) = ([-10.0], [10.0]);
    let status = unsafe { dmpc_mpc_set_bounds(m, lo.as_ptr(), hi.as_ptr(), 1, null(), 0) };
    assert_eq!(status, DMPC_OK, "{}", last_error());
    // A rate limit of 0.01 holds u near u_prev = 0; without one the plan moves far more.
    let solve = |m: *mut DmpcMpc| {
        let mut u = [0.0];
        let status = unsafe {
            dmpc_mpc_solve(
                m,
                [0.0].as_ptr(),
                1,
                [0.9].as_ptr(),
                1,
                [0.0].as_ptr(),
                1,
                u.as_mut_ptr(),
                1,
                null_mut(),
            )
        };
        assert_eq!(status, DMPC_OK, "{}", last_error());
        u[0]
    };
    let free = solve(m);
    assert!(free.abs() > 0.05, "no rate limit: u = {free}");
    let status = unsafe { dmpc_mpc_set_bounds(m, lo.as_ptr(), hi.as_ptr(), 1, [0.01].as_ptr(), 1) };
    assert_eq!(status, DMPC_OK);
    unsafe { dmpc_mpc_reset(m) };
    let limited = solve(m);
    assert!(limited.abs() <= 0.01 + 1e-12, "rate-limited: u = {limited}");
    unsafe {
        dmpc_mpc_free(m);
        dmpc_plant_free(p);
    }
}

/// A plant whose copy panics (a stand-in for a bug reached during a create).
struct PanicsWhenCopied;

impl diffmpc::core::plant::Plant for PanicsWhenCopied {
    fn kind(&self) -> &'static str {
        "panics-when-copied"
    }
    fn dims(&self) -> diffmpc::core::plant::Dims {
        diffmpc::core::plant::Dims {
            nx: 0,
            nu: 1,
            ny: 1,
            ntheta: 1,
        }
    }
    fn nominal_input(&self) -> Vec<f64> {
        vec![0.0]
    }
    fn nominal_theta(&self) -> Vec<f64> {
        vec![0.0]
    }
    fn initial_state(&mut self) -> diffmpc::error::Result<Vec<f64>> {
        Ok(vec![])
    }
    fn step(
        &mut self,
        _: &[f64],
        u: &[f64],
        _: &[f64],
        _: &mut [f64],
        y: &mut [f64],
    ) -> diffmpc::error::Result<()> {
        y[0] = u[0];
        Ok(())
    }
    fn step_vjp(
        &mut self,
        _: &[f64],
        _: &[f64],
        _: &[f64],
        _: &[f64],
        y_bar: &[f64],
        _: &mut [f64],
        u_bar: &mut [f64],
        theta_bar: &mut [f64],
    ) -> diffmpc::error::Result<()> {
        u_bar[0] = y_bar[0];
        theta_bar[0] = 0.0;
        Ok(())
    }
    fn clone_box(&self) -> Box<dyn diffmpc::core::plant::Plant> {
        panic!("clone_box of a plant that panics when copied")
    }
}

#[test]
fn a_panic_during_a_create_does_not_claim_a_new_handle_is_poisoned() {
    let p = DmpcPlant::into_raw(Box::new(PanicsWhenCopied));
    let mut m = null_mut();
    let objective = CString::new(OBJECTIVE).unwrap();
    let status = unsafe { dmpc_mpc_create(p, null(), objective.as_ptr(), &mut m) };
    let message = last_error();
    assert_eq!(status, DMPC_ERROR_PANIC, "{message}");
    assert!(m.is_null());
    assert!(message.contains("no handle was created"), "{message}");
    assert!(
        !message.contains("the handle used is now poisoned"),
        "{message}"
    );
    // The plant was locked while it panicked: that handle is poisoned, and says so.
    let mut dims = DmpcDims::default();
    expect_error(
        unsafe { dmpc_plant_dims(p, &mut dims) },
        DMPC_ERROR_POISONED,
        "dmpc_mpc_create",
    );
    unsafe { dmpc_plant_free(p) };
}

#[test]
fn older_options_layouts_are_read_with_defaults_for_the_fields_they_lack() {
    let p = plant(LINEAR);
    let v1 = std::mem::offset_of!(DmpcMpcOptions, time_limit_s);
    let v2 = std::mem::offset_of!(DmpcMpcOptions, warm_start_moments);
    assert_eq!(v1 + 8, v2);
    assert_eq!(v2 + 8, std::mem::size_of::<DmpcMpcOptions>());
    // Bytes past a v1 struct are not the caller's: poison them to show they are not read.
    let mut o = mpc_options();
    o.struct_size = v1;
    o.time_limit_s = f64::NAN;
    let (status, m) = mpc_with(p, &o);
    assert_eq!(status, DMPC_OK, "{}", last_error());
    unsafe { dmpc_mpc_free(m) };
    // v2 ends before warm_start_moments: a refused value past it (moments with the quasi-Newton
    // solver) is not read.
    o.time_limit_s = 0.0;
    o.struct_size = v2;
    o.solver = DmpcMpcSolver::DMPC_MPC_PROJECTED_QUASI_NEWTON as u32;
    o.warm_start_moments = 1;
    let (status, m) = mpc_with(p, &o);
    assert_eq!(status, DMPC_OK, "{}", last_error());
    unsafe { dmpc_mpc_free(m) };
    o.struct_size = std::mem::size_of::<DmpcMpcOptions>();
    let (status, _) = mpc_with(p, &o);
    expect_error(status, DMPC_ERROR_INVALID_ARGUMENT, "warm_start_moments");
    o.solver = DmpcMpcSolver::DMPC_MPC_PROJECTED_ADAM as u32;
    let (status, m) = mpc_with(p, &o);
    assert_eq!(status, DMPC_OK, "{}", last_error());
    unsafe { dmpc_mpc_free(m) };
    o.warm_start_moments = 0;
    o.time_limit_s = f64::NAN;
    // The same NaN in a v2 struct is read, and refused.
    o.struct_size = v2;
    let (status, _) = mpc_with(p, &o);
    expect_error(
        status,
        DMPC_ERROR_INVALID_ARGUMENT,
        "options.time_limit_s must be ≥ 0",
    );
    o.time_limit_s = -1.0;
    let (status, _) = mpc_with(p, &o);
    expect_error(status, DMPC_ERROR_INVALID_ARGUMENT, "options.time_limit_s");
    for ok in [0.0, f64::INFINITY, 0.5] {
        o.time_limit_s = ok;
        let (status, m) = mpc_with(p, &o);
        assert_eq!(status, DMPC_OK, "time_limit_s = {ok}: {}", last_error());
        unsafe { dmpc_mpc_free(m) };
    }
    for bad in [
        v1 - 8,
        v1 + 4,
        v2 + 4,
        std::mem::size_of::<DmpcMpcOptions>() + 8,
        0,
    ] {
        o.struct_size = bad;
        let (status, _) = mpc_with(p, &o);
        expect_error(status, DMPC_ERROR_INVALID_ARGUMENT, "no released layout");
    }

    let v1 = std::mem::offset_of!(DmpcEstimatorOptions, time_limit_s);
    let mut e_opts = estimator_options();
    e_opts.struct_size = v1;
    e_opts.time_limit_s = -3.0;
    let mut e = null_mut();
    assert_eq!(
        unsafe { dmpc_estimator_create(p, &e_opts, &mut e) },
        DMPC_OK,
        "{}",
        last_error()
    );
    unsafe { dmpc_estimator_free(e) };
    e_opts.struct_size = std::mem::size_of::<DmpcEstimatorOptions>();
    let status = unsafe { dmpc_estimator_create(p, &e_opts, &mut e) };
    expect_error(status, DMPC_ERROR_INVALID_ARGUMENT, "options.time_limit_s");
    e_opts.struct_size += 8;
    let status = unsafe { dmpc_estimator_create(p, &e_opts, &mut e) };
    expect_error(status, DMPC_ERROR_INVALID_ARGUMENT, "no released layout");
    unsafe { dmpc_plant_free(p) };
}

#[test]
fn an_mpc_progress_callback_cancels_the_solve_and_cannot_reenter_its_controller() {
    let r = within(60, move || {
        let p = plant(LINEAR);
        let mut o = mpc_options();
        o.horizon = 3;
        o.max_iterations = 4;
        let (status, m) = mpc_with(p, &o);
        assert_eq!(status, DMPC_OK, "{}", last_error());
        let mut r = Reentry::new();
        r.mpc = m;
        r.plant = p; // idle: the controller owns a copy, so this one answers normally
        let data = &mut *r as *mut Reentry as *mut c_void;
        assert_eq!(
            unsafe { dmpc_mpc_set_progress(m, Some(reenter_and_cancel), data) },
            DMPC_OK
        );
        let (x, theta, u) = ([0.0], [0.9], [0.0]);
        let mut u_apply = [f64::NAN];
        let solve = |u_apply: &mut [f64; 1]| unsafe {
            dmpc_mpc_solve(
                m,
                x.as_ptr(),
                1,
                theta.as_ptr(),
                1,
                u.as_ptr(),
                1,
                u_apply.as_mut_ptr(),
                1,
                null_mut(),
            )
        };
        expect_error(
            solve(&mut u_apply),
            DMPC_ERROR_CANCELLED,
            "cancelled by the progress callback after 1 gradient evaluations",
        );
        assert!(u_apply[0].is_nan(), "a cancelled solve wrote u_apply");
        // Removed (NULL), the solve runs; a NULL handle is refused.
        assert_eq!(
            unsafe { dmpc_mpc_set_progress(m, None, null_mut()) },
            DMPC_OK
        );
        assert_eq!(solve(&mut u_apply), DMPC_OK, "{}", last_error());
        expect_error(
            unsafe { dmpc_mpc_set_progress(null_mut(), None, null_mut()) },
            DMPC_ERROR_NULL_POINTER,
            "mpc",
        );
        unsafe {
            dmpc_mpc_free(m);
            dmpc_plant_free(p);
        }
        Sendable(r)
    });
    // The plant answered (idle copy); the busy controller refused.
    assert_eq!(r.0.statuses.len(), 2, "{:?}", r.0.messages);
    assert_eq!(r.0.statuses[0], DMPC_OK, "{}", r.0.messages[0]);
    assert_eq!(
        r.0.statuses[1], DMPC_ERROR_INVALID_ARGUMENT,
        "{}",
        r.0.messages[1]
    );
    assert!(
        r.0.messages[1].contains("re-entrant call"),
        "{}",
        r.0.messages[1]
    );
}
