//! User-defined plants through the C ABI (issue 16): a plant made of `extern "C"` callbacks gives
//! exactly what the built-in plant with the same equations gives, the gradient checker tells a
//! correct VJP from a wrong one, and hostile callbacks (NULL, absurd dims, failures, NaN,
//! re-entry, slowness) end in their status with a message naming what went wrong.

use crate::common;

use std::ffi::{c_char, c_int, c_void, CString};
use std::ptr::{null, null_mut};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use diffmpc::core::plant::Plant;
use diffmpc::ffi::boundary::last_error;
use diffmpc::ffi::estimator::*;
use diffmpc::ffi::gradient_check::*;
use diffmpc::ffi::mpc::*;
use diffmpc::ffi::plant::*;
use diffmpc::ffi::status::*;
use diffmpc::ffi::user_plant::*;
use diffmpc::linear::LinearPlant;

use common::{random_linear, Rng};
use DmpcStatus::*;

// --- a callback plant whose equations are a LinearPlant's ------------------------------------
//
// The callbacks run the linear plant's own arithmetic on the user_data, so any difference from
// the built-in plant can only come from the callback path (pointer passing, NaN pre-fill, checks,
// locking): the comparisons below are bit for bit.

struct Linear {
    plant: LinearPlant,
    /// When true, step_vjp uses A instead of Aᵀ for x̄ (the "transposed block" mistake).
    transposed_a: bool,
    /// Frees of this user_data observed by the test (shared across copies).
    frees: Option<&'static AtomicUsize>,
}

fn dims_of(data: &Linear) -> (usize, usize, usize, usize) {
    let d = data.plant.dims();
    (d.nx, d.nu, d.ny, d.ntheta)
}

unsafe fn slice<'a>(p: *const f64, n: usize) -> &'a [f64] {
    if n == 0 {
        &[]
    } else {
        unsafe { std::slice::from_raw_parts(p, n) }
    }
}

unsafe fn slice_mut<'a>(p: *mut f64, n: usize) -> &'a mut [f64] {
    if n == 0 {
        &mut []
    } else {
        unsafe { std::slice::from_raw_parts_mut(p, n) }
    }
}

unsafe extern "C" fn linear_step(
    x: *const f64,
    u: *const f64,
    theta: *const f64,
    x_next: *mut f64,
    y: *mut f64,
    user_data: *mut c_void,
) -> c_int {
    let data = unsafe { &mut *(user_data as *mut Linear) };
    let (nx, nu, ny, nt) = dims_of(data);
    let ok = unsafe {
        data.plant.step(
            slice(x, nx),
            slice(u, nu),
            slice(theta, nt),
            slice_mut(x_next, nx),
            slice_mut(y, ny),
        )
    };
    c_int::from(ok.is_err())
}

unsafe extern "C" fn linear_step_vjp(
    x: *const f64,
    u: *const f64,
    theta: *const f64,
    x_next_bar: *const f64,
    y_bar: *const f64,
    x_bar: *mut f64,
    u_bar: *mut f64,
    theta_bar: *mut f64,
    user_data: *mut c_void,
) -> c_int {
    let data = unsafe { &mut *(user_data as *mut Linear) };
    let (nx, nu, ny, nt) = dims_of(data);
    let (x, x_next_bar) = unsafe { (slice(x, nx), slice(x_next_bar, nx)) };
    let x_bar = unsafe { slice_mut(x_bar, nx) };
    let ok = unsafe {
        data.plant.step_vjp(
            x,
            slice(u, nu),
            slice(theta, nt),
            x_next_bar,
            slice(y_bar, ny),
            x_bar,
            slice_mut(u_bar, nu),
            slice_mut(theta_bar, nt),
        )
    };
    if data.transposed_a {
        // x̄ += (A − Aᵀ) x̄' turns Aᵀ x̄' into A x̄' (JVP of A at θ's nominal entries aside).
        let probe = linear_matrix_a(&mut data.plant, unsafe { slice(theta, nt) });
        for i in 0..nx {
            for j in 0..nx {
                x_bar[i] += (probe[i * nx + j] - probe[j * nx + i]) * x_next_bar[j];
            }
        }
    }
    c_int::from(ok.is_err())
}

/// The A matrix the linear plant uses at theta, read off its JVP along unit x-directions.
fn linear_matrix_a(plant: &mut LinearPlant, theta: &[f64]) -> Vec<f64> {
    let d = plant.dims();
    let mut a = vec![0.0; d.nx * d.nx];
    let (x, u) = (vec![0.0; d.nx], vec![0.0; d.nu]);
    let (mut xn, mut y) = (vec![0.0; d.nx], vec![0.0; d.ny]);
    for j in 0..d.nx {
        let mut e = vec![0.0; d.nx];
        e[j] = 1.0;
        plant
            .step_jvp(&x, &u, theta, &e, &u, &vec![0.0; d.ntheta], &mut xn, &mut y)
            .unwrap();
        for i in 0..d.nx {
            a[i * d.nx + j] = xn[i];
        }
    }
    a
}

unsafe extern "C" fn linear_step_jvp(
    x: *const f64,
    u: *const f64,
    theta: *const f64,
    x_dot: *const f64,
    u_dot: *const f64,
    theta_dot: *const f64,
    x_next_dot: *mut f64,
    y_dot: *mut f64,
    user_data: *mut c_void,
) -> c_int {
    let data = unsafe { &mut *(user_data as *mut Linear) };
    let (nx, nu, ny, nt) = dims_of(data);
    let ok = unsafe {
        data.plant.step_jvp(
            slice(x, nx),
            slice(u, nu),
            slice(theta, nt),
            slice(x_dot, nx),
            slice(u_dot, nu),
            slice(theta_dot, nt),
            slice_mut(x_next_dot, nx),
            slice_mut(y_dot, ny),
        )
    };
    c_int::from(ok.is_err())
}

unsafe extern "C" fn linear_clone(user_data: *mut c_void) -> *mut c_void {
    let data = unsafe { &*(user_data as *const Linear) };
    Box::into_raw(Box::new(Linear {
        plant: data.plant.clone(),
        transposed_a: data.transposed_a,
        frees: data.frees,
    })) as *mut c_void
}

unsafe extern "C" fn linear_free(user_data: *mut c_void) {
    let data = unsafe { Box::from_raw(user_data as *mut Linear) };
    if let Some(frees) = data.frees {
        frees.fetch_add(1, Ordering::SeqCst);
    }
}

fn linear_callbacks(plant: &LinearPlant, with_jvp: bool) -> (DmpcPlantCallbacks, Vec<f64>) {
    let d = plant.dims();
    let mut cb = DmpcPlantCallbacks::default();
    assert_eq!(unsafe { dmpc_plant_callbacks_default(&mut cb) }, DMPC_OK);
    cb.nx = d.nx;
    cb.nu = d.nu;
    cb.ny = d.ny;
    cb.ntheta = d.ntheta;
    cb.step = Some(linear_step);
    cb.step_vjp = Some(linear_step_vjp);
    cb.step_jvp = if with_jvp {
        Some(linear_step_jvp)
    } else {
        None
    };
    cb.clone_user_data = Some(linear_clone);
    cb.free_user_data = Some(linear_free);
    // The defaults are copied at creation; the returned Vec keeps them alive until then.
    let mut defaults = plant.nominal_theta();
    defaults.extend(plant.nominal_input());
    (cb, defaults)
}

/// The built-in plant and a callback plant with the same equations, both as C handles.
fn twin_plants(
    plant: &LinearPlant,
    with_jvp: bool,
    transposed_a: bool,
) -> (*mut DmpcPlant, *mut DmpcPlant) {
    twin_plants_counting(plant, with_jvp, transposed_a, None)
}

fn twin_plants_counting(
    plant: &LinearPlant,
    with_jvp: bool,
    transposed_a: bool,
    frees: Option<&'static AtomicUsize>,
) -> (*mut DmpcPlant, *mut DmpcPlant) {
    let builtin = DmpcPlant::into_raw(Box::new(plant.clone()));
    let (mut cb, defaults) = linear_callbacks(plant, with_jvp);
    let mut initial = plant.clone();
    let x0 = initial.initial_state().unwrap();
    let nt = plant.dims().ntheta;
    cb.nominal_theta = defaults.as_ptr();
    cb.nominal_input = defaults[nt..].as_ptr();
    cb.initial_state = x0.as_ptr();
    cb.user_data = Box::into_raw(Box::new(Linear {
        plant: plant.clone(),
        transposed_a,
        frees,
    })) as *mut c_void;
    let mut callback = null_mut();
    let status = unsafe { dmpc_plant_create_callbacks(&cb, &mut callback) };
    assert_eq!(status, DMPC_OK, "{}", last_error());
    (builtin, callback)
}

fn free_plants(plants: &[*mut DmpcPlant]) {
    for &p in plants {
        unsafe { dmpc_plant_free(p) };
    }
}

fn bits(v: &[f64]) -> Vec<u64> {
    v.iter().map(|x| x.to_bits()).collect()
}

fn test_linear() -> LinearPlant {
    random_linear(&mut Rng(16), 3, 2, 2)
}

struct RolloutResult {
    y: Vec<f64>,
    x_final: Vec<f64>,
    u_bar: Vec<f64>,
    theta_bar: Vec<f64>,
    x0_bar: Vec<f64>,
}

fn rollout_and_gradient(p: *const DmpcPlant, steps: usize, rng: &mut Rng) -> RolloutResult {
    let (nx, nu, ny, nt) = (3, 2, 2, 6);
    let x0 = rng.vector(nx, -1.0, 1.0);
    let u = rng.vector(steps * nu, -1.0, 1.0);
    let mut theta = vec![0.0; nt];
    assert_eq!(
        unsafe { dmpc_plant_nominal_theta(p, theta.as_mut_ptr(), nt) },
        DMPC_OK
    );
    let (mut y, mut x_final) = (vec![0.0; steps * ny], vec![0.0; nx]);
    let status = unsafe {
        dmpc_rollout(
            p,
            x0.as_ptr(),
            nx,
            u.as_ptr(),
            u.len(),
            theta.as_ptr(),
            nt,
            y.as_mut_ptr(),
            y.len(),
            x_final.as_mut_ptr(),
            nx,
        )
    };
    assert_eq!(status, DMPC_OK, "{}", last_error());
    let y_bar = rng.vector(steps * ny, -1.0, 1.0);
    let xf_bar = rng.vector(nx, -1.0, 1.0);
    let (mut u_bar, mut theta_bar, mut x0_bar) = (vec![0.0; u.len()], vec![0.0; nt], vec![0.0; nx]);
    let status = unsafe {
        dmpc_gradient(
            p,
            x0.as_ptr(),
            nx,
            u.as_ptr(),
            u.len(),
            theta.as_ptr(),
            nt,
            y_bar.as_ptr(),
            y_bar.len(),
            xf_bar.as_ptr(),
            nx,
            u_bar.as_mut_ptr(),
            u_bar.len(),
            theta_bar.as_mut_ptr(),
            nt,
            x0_bar.as_mut_ptr(),
            nx,
        )
    };
    assert_eq!(status, DMPC_OK, "{}", last_error());
    RolloutResult {
        y,
        x_final,
        u_bar,
        theta_bar,
        x0_bar,
    }
}

#[test]
fn callback_plant_rollouts_and_gradients_equal_the_linear_plant_bit_for_bit() {
    let (builtin, callback) = twin_plants(&test_linear(), true, false);
    // 300 steps: the reverse sweep checkpoints (√n states) and recomputes through `step`.
    let a = rollout_and_gradient(builtin, 300, &mut Rng(7));
    let b = rollout_and_gradient(callback, 300, &mut Rng(7));
    assert_eq!(bits(&a.y), bits(&b.y));
    assert_eq!(bits(&a.x_final), bits(&b.x_final));
    assert_eq!(bits(&a.u_bar), bits(&b.u_bar));
    assert_eq!(bits(&a.theta_bar), bits(&b.theta_bar));
    assert_eq!(bits(&a.x0_bar), bits(&b.x0_bar));
    // The defaults and the state travel too.
    let (mut sa, mut sb) = (vec![0.0; 3], vec![0.0; 3]);
    unsafe {
        assert_eq!(dmpc_plant_get_state(builtin, sa.as_mut_ptr(), 3), DMPC_OK);
        assert_eq!(dmpc_plant_get_state(callback, sb.as_mut_ptr(), 3), DMPC_OK);
    }
    assert_eq!(bits(&sa), bits(&sb));
    free_plants(&[builtin, callback]);
}

const OBJECTIVE: &str = r#"{"terms": [
  {"type": "track", "outputs": [0, 1], "reference": [0.4, -0.2], "weight": 1.0},
  {"type": "smooth", "weight": 1e-2},
  {"type": "hard_upper", "outputs": [1], "bound": 0.3}]}"#;

/// A closed loop of `steps` solves on plant `p` (the plant is also the "true" system, stepped
/// with theta_true), recording every applied input, plan and final loss, then a θ estimate.
fn closed_loop(p: *mut DmpcPlant, solver: DmpcMpcSolver, steps: usize) -> Vec<u64> {
    let mut dims = DmpcDims::default();
    assert_eq!(unsafe { dmpc_plant_dims(p, &mut dims) }, DMPC_OK);
    let DmpcDims {
        nx,
        nu,
        ny,
        ntheta: nt,
    } = dims;
    assert_eq!(
        (nx, nu, ny),
        (3, 2, 2),
        "OBJECTIVE is written for two outputs"
    );
    let mut options = DmpcMpcOptions {
        struct_size: 0,
        horizon: 0,
        solver: 0,
        max_iterations: 0,
        learning_rate: 0.0,
        beta1: 0.0,
        beta2: 0.0,
        epsilon: 0.0,
        tolerance: 0.0,
        armijo_c: 0.0,
        backtrack_factor: 0.0,
        max_backtracks: 0,
        warm_start: 0,
        checkpoint_states: 0,
        constraint_tolerance: 0.0,
        max_outer_iterations: 0,
        penalty: 0.0,
        time_limit_s: 0.0,
        warm_start_moments: 0,
    };
    let mut record = Vec::new();
    unsafe {
        assert_eq!(dmpc_mpc_options_default(&mut options), DMPC_OK);
        options.horizon = 6;
        options.solver = solver as u32;
        options.max_iterations = 30;
        let objective = CString::new(OBJECTIVE).unwrap();
        let mut mpc = null_mut();
        let status = dmpc_mpc_create(p, &options, objective.as_ptr(), &mut mpc);
        assert_eq!(status, DMPC_OK, "{}", last_error());
        let (lo, hi, du) = ([-1.0, -1.0], [1.0, 1.0], [0.3, 0.3]);
        assert_eq!(
            dmpc_mpc_set_bounds(mpc, lo.as_ptr(), hi.as_ptr(), nu, du.as_ptr(), nu),
            DMPC_OK
        );
        let mut eopts = DmpcEstimatorOptions {
            struct_size: 0,
            window: 0,
            capacity: 0,
            solver: 0,
            max_iterations: 0,
            learning_rate: 0.0,
            tolerance: 0.0,
            output_scale: 0.0,
            time_limit_s: 0.0,
        };
        assert_eq!(dmpc_estimator_options_default(&mut eopts), DMPC_OK);
        eopts.solver = DmpcEstimatorSolver::DMPC_ESTIMATOR_LEVENBERG_MARQUARDT as u32;
        let mut estimator = null_mut();
        assert_eq!(dmpc_estimator_create(p, &eopts, &mut estimator), DMPC_OK);
        let mut theta = vec![0.0; nt];
        assert_eq!(dmpc_plant_nominal_theta(p, theta.as_mut_ptr(), nt), DMPC_OK);
        let theta_true: Vec<f64> = theta.iter().map(|t| t * 1.1 + 0.02).collect();
        let (mut x, mut y, mut u_prev, mut u) =
            (vec![0.0; nx], vec![0.0; ny], vec![0.0; nu], vec![0.0; nu]);
        for _ in 0..steps {
            assert_eq!(dmpc_plant_get_state(p, x.as_mut_ptr(), nx), DMPC_OK);
            let mut info = DmpcSolveInfo {
                struct_size: std::mem::size_of::<DmpcSolveInfo>(),
                status: DmpcSolveStatus::DMPC_SOLVE_CONVERGED,
                iterations: 0,
                loss_evaluations: 0,
                gradient_evaluations: 0,
                final_loss: 0.0,
                optimality: 0.0,
                solve_time_s: 0.0,
                max_constraint_violation: 0.0,
            };
            let status = dmpc_mpc_solve(
                mpc,
                x.as_ptr(),
                nx,
                theta.as_ptr(),
                nt,
                u_prev.as_ptr(),
                nu,
                u.as_mut_ptr(),
                nu,
                &mut info,
            );
            assert_eq!(status, DMPC_OK, "{}", last_error());
            let mut plan = vec![0.0; 6 * nu];
            assert_eq!(dmpc_mpc_plan(mpc, plan.as_mut_ptr(), plan.len()), DMPC_OK);
            record.extend(bits(&u));
            record.extend(bits(&plan));
            record.extend(bits(&[info.final_loss, info.optimality]));
            record.extend([info.iterations as u64, info.loss_evaluations as u64]);
            let status = dmpc_plant_step(
                p,
                u.as_ptr(),
                nu,
                theta_true.as_ptr(),
                nt,
                y.as_mut_ptr(),
                ny,
            );
            assert_eq!(status, DMPC_OK, "{}", last_error());
            assert_eq!(
                dmpc_estimator_push(estimator, x.as_ptr(), nx, u.as_ptr(), nu, y.as_ptr(), ny),
                DMPC_OK
            );
            u_prev.copy_from_slice(&u);
        }
        let mut info = DmpcSolveInfo {
            struct_size: std::mem::size_of::<DmpcSolveInfo>(),
            status: DmpcSolveStatus::DMPC_SOLVE_CONVERGED,
            iterations: 0,
            loss_evaluations: 0,
            gradient_evaluations: 0,
            final_loss: 0.0,
            optimality: 0.0,
            solve_time_s: 0.0,
            max_constraint_violation: 0.0,
        };
        let status = dmpc_estimate_theta(estimator, theta.as_mut_ptr(), nt, &mut info);
        assert_eq!(status, DMPC_OK, "{}", last_error());
        record.extend(bits(&theta));
        record.extend(bits(&[info.final_loss]));
        dmpc_mpc_free(mpc);
        dmpc_estimator_free(estimator);
    }
    record
}

#[test]
fn mpc_solvers_and_the_estimator_give_the_linear_plants_results_bit_for_bit() {
    use DmpcMpcSolver::*;
    for solver in [
        DMPC_MPC_PROJECTED_ADAM,
        DMPC_MPC_ADAM_BACKTRACKING,
        DMPC_MPC_PROJECTED_QUASI_NEWTON,
    ] {
        for with_jvp in [true, false] {
            let (builtin, callback) = twin_plants(&test_linear(), with_jvp, false);
            let a = closed_loop(builtin, solver, 5);
            let b = closed_loop(callback, solver, 5);
            assert_eq!(a, b, "solver {solver:?}, jvp {with_jvp}");
            free_plants(&[builtin, callback]);
        }
    }
}

#[test]
fn the_estimators_jacobian_through_the_jvp_callback_equals_the_linear_plants() {
    // ntheta = 1 < ny = 2: Levenberg–Marquardt assembles its Jacobian from step_jvp.
    let mut rng = Rng(21);
    let reference = random_linear(&mut rng, 3, 2, 2);
    let d = reference.dims();
    let x0 = reference.clone().initial_state().unwrap();
    let mut a = vec![0.0; 9];
    let (mut b, mut c) = (vec![0.0; 6], vec![0.0; 6]);
    let zeros_u = vec![0.0; d.nu];
    let mut probe = reference.clone();
    let theta0 = probe.nominal_theta();
    // Read A, B, C back off the reference's JVP, then rebuild it with a single C entry as theta.
    for j in 0..3 {
        let mut e = vec![0.0; 3];
        e[j] = 1.0;
        let (mut xn, mut y) = (vec![0.0; 3], vec![0.0; 2]);
        probe
            .step_jvp(
                &x0,
                &zeros_u,
                &theta0,
                &e,
                &zeros_u,
                &vec![0.0; d.ntheta],
                &mut xn,
                &mut y,
            )
            .unwrap();
        for i in 0..3 {
            a[i * 3 + j] = xn[i];
        }
        for i in 0..2 {
            c[i * 3 + j] = y[i];
        }
    }
    for j in 0..2 {
        let mut e = vec![0.0; 2];
        e[j] = 1.0;
        let (mut xn, mut y) = (vec![0.0; 3], vec![0.0; 2]);
        probe
            .step_jvp(
                &x0,
                &zeros_u,
                &theta0,
                &[0.0; 3],
                &e,
                &vec![0.0; d.ntheta],
                &mut xn,
                &mut y,
            )
            .unwrap();
        for i in 0..3 {
            b[i * 2 + j] = xn[i];
        }
    }
    let plant = LinearPlant::new(a, b, c, vec![0.0; 4], 3, 2, 2, &["C.1.2"])
        .unwrap()
        .with_initial_state(x0);
    let (builtin, callback) = twin_plants(&plant, true, false);
    let expected = closed_loop(builtin, DmpcMpcSolver::DMPC_MPC_PROJECTED_QUASI_NEWTON, 4);
    assert_eq!(
        closed_loop(callback, DmpcMpcSolver::DMPC_MPC_PROJECTED_QUASI_NEWTON, 4),
        expected
    );
    free_plants(&[builtin, callback]);
}

#[test]
fn two_controllers_on_clones_in_two_threads_give_the_sequential_results() {
    let (builtin, callback) = twin_plants(&test_linear(), true, false);
    let mut clones = [null_mut(), null_mut()];
    for c in clones.iter_mut() {
        assert_eq!(unsafe { dmpc_plant_clone(callback, c) }, DMPC_OK);
    }
    let sequential = closed_loop(builtin, DmpcMpcSolver::DMPC_MPC_PROJECTED_QUASI_NEWTON, 4);
    // Raw pointers are not Send; the handles are documented as usable from any thread.
    let addresses = clones.map(|c| c as usize);
    let results: Vec<Vec<u64>> = std::thread::scope(|s| {
        let handles: Vec<_> = addresses
            .iter()
            .map(|&a| {
                s.spawn(move || {
                    closed_loop(
                        a as *mut DmpcPlant,
                        DmpcMpcSolver::DMPC_MPC_PROJECTED_QUASI_NEWTON,
                        4,
                    )
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    for r in &results {
        assert_eq!(r, &sequential);
    }
    free_plants(&[builtin, callback, clones[0], clones[1]]);
}

#[test]
fn clones_that_share_one_user_data_in_two_threads_are_serialised_and_still_exact() {
    // No clone_user_data: both clones call into the same user_data, one thread at a time.
    let plant = test_linear();
    let (mut cb, defaults) = linear_callbacks(&plant, true);
    cb.clone_user_data = None;
    let x0 = plant.clone().initial_state().unwrap();
    cb.nominal_theta = defaults.as_ptr();
    cb.initial_state = x0.as_ptr();
    cb.user_data = Box::into_raw(Box::new(Linear {
        plant: plant.clone(),
        transposed_a: false,
        frees: None,
    })) as *mut c_void;
    let mut shared = null_mut();
    assert_eq!(
        unsafe { dmpc_plant_create_callbacks(&cb, &mut shared) },
        DMPC_OK
    );
    let mut clones = [null_mut(), null_mut()];
    for c in clones.iter_mut() {
        assert_eq!(unsafe { dmpc_plant_clone(shared, c) }, DMPC_OK);
    }
    let builtin = DmpcPlant::into_raw(Box::new(plant));
    let sequential = closed_loop(builtin, DmpcMpcSolver::DMPC_MPC_PROJECTED_QUASI_NEWTON, 3);
    let addresses = clones.map(|c| c as usize);
    std::thread::scope(|s| {
        for a in addresses {
            let expected = &sequential;
            s.spawn(move || {
                let got = closed_loop(
                    a as *mut DmpcPlant,
                    DmpcMpcSolver::DMPC_MPC_PROJECTED_QUASI_NEWTON,
                    3,
                );
                assert_eq!(&got, expected);
            });
        }
    });
    free_plants(&[builtin, shared, clones[0], clones[1]]);
}

#[test]
fn user_data_is_freed_once_per_copy_after_the_last_plant_using_it() {
    static FREES: AtomicUsize = AtomicUsize::new(0);
    let (builtin, callback) = twin_plants_counting(&test_linear(), true, false, Some(&FREES));
    let mut copy = null_mut();
    assert_eq!(unsafe { dmpc_plant_clone(callback, &mut copy) }, DMPC_OK);
    let objective = CString::new(OBJECTIVE).unwrap();
    let mut mpc = null_mut();
    assert_eq!(
        unsafe { dmpc_mpc_create(callback, null(), objective.as_ptr(), &mut mpc) },
        DMPC_OK
    );
    free_plants(&[callback]);
    assert_eq!(FREES.load(Ordering::SeqCst), 1);
    free_plants(&[copy]);
    assert_eq!(FREES.load(Ordering::SeqCst), 2);
    unsafe { dmpc_mpc_free(mpc) };
    assert_eq!(FREES.load(Ordering::SeqCst), 3);
    free_plants(&[builtin]);
}

// --- the gradient checker ---------------------------------------------------------------------

fn new_check() -> DmpcGradientCheck {
    DmpcGradientCheck {
        struct_size: std::mem::size_of::<DmpcGradientCheck>(),
        u_error: -1.0,
        theta_error: -1.0,
        x0_error: -1.0,
        has_jvp: 7,
        u_jvp_error: -1.0,
        theta_jvp_error: -1.0,
        x0_jvp_error: -1.0,
        max_error: -1.0,
        directions: 0,
        relative_step: 0.0,
    }
}

fn check(p: *const DmpcPlant, steps: usize, seed: u64) -> DmpcGradientCheck {
    let mut out = new_check();
    let status = unsafe {
        dmpc_plant_check_gradient(p, null(), 0, null(), 0, null(), 0, steps, seed, &mut out)
    };
    assert_eq!(status, DMPC_OK, "{}", last_error());
    out
}

#[test]
fn gradient_checker_passes_correct_plants_with_errors_below_1e_7() {
    let (builtin, callback) = twin_plants(&test_linear(), true, false);
    let (builtin_twin, no_jvp) = twin_plants(&test_linear(), false, false);
    for (p, has_jvp) in [(builtin, 1), (callback, 1), (no_jvp, 0)] {
        for seed in 1..4 {
            let c = check(p, 12, seed);
            assert_eq!(c.has_jvp, has_jvp);
            assert!(c.max_error <= 1e-7, "{c:?}");
            assert!(
                c.u_error >= 0.0 && c.theta_error >= 0.0 && c.x0_error >= 0.0,
                "{c:?}"
            );
            if has_jvp == 1 {
                // The dot-product identity holds to round-off.
                assert!(c.u_jvp_error < 1e-12 && c.x0_jvp_error < 1e-12, "{c:?}");
            } else {
                assert!(c.u_jvp_error.is_nan());
            }
            assert_eq!(c.directions, 3);
        }
    }
    // The built-in IPF beamline (static, 8 outputs, 4 beam parameters).
    let name = CString::new("ipf").unwrap();
    let mut ipf = null_mut();
    assert_eq!(
        unsafe { dmpc_plant_create_default(name.as_ptr(), &mut ipf) },
        DMPC_OK
    );
    let c = check(ipf, 2, 5);
    assert!(c.max_error <= 1e-7, "ipf: {c:?}");
    assert_eq!(c.x0_error, 0.0, "a static plant has no x0 to check");
    free_plants(&[builtin, callback, builtin_twin, no_jvp, ipf]);
}

#[test]
fn gradient_checker_flags_a_transposed_block_with_an_error_above_1e_2() {
    let (builtin, wrong) = twin_plants(&test_linear(), true, true);
    let c = check(wrong, 12, 3);
    assert!(c.x0_error >= 1e-2, "{c:?}");
    assert!(c.u_error >= 1e-2, "{c:?}");
    assert!(c.x0_jvp_error >= 1e-2, "{c:?}");
    assert!(c.max_error >= 1e-2);
    free_plants(&[builtin, wrong]);
}

#[test]
fn gradient_checker_rejects_bad_arguments_with_messages() {
    let (builtin, _callback) = twin_plants(&test_linear(), true, false);
    let mut out = new_check();
    out.struct_size = 8;
    let status = unsafe {
        dmpc_plant_check_gradient(builtin, null(), 0, null(), 0, null(), 0, 3, 1, &mut out)
    };
    expect(status, DMPC_ERROR_INVALID_ARGUMENT, "out.struct_size is 8");
    let mut out = new_check();
    let status = unsafe {
        dmpc_plant_check_gradient(builtin, null(), 0, null(), 0, null(), 0, 0, 1, &mut out)
    };
    expect(status, DMPC_ERROR_INVALID_ARGUMENT, "steps is 0");
    let u = [0.1; 5];
    let status = unsafe {
        dmpc_plant_check_gradient(builtin, null(), 0, u.as_ptr(), 5, null(), 0, 3, 1, &mut out)
    };
    expect(status, DMPC_ERROR_LENGTH_MISMATCH, "u_seq");
    let status = unsafe {
        dmpc_plant_check_gradient(null(), null(), 0, null(), 0, null(), 0, 3, 1, &mut out)
    };
    expect(status, DMPC_ERROR_NULL_POINTER, "plant handle is NULL");
    free_plants(&[builtin, _callback]);
}

// --- hostile callers ----------------------------------------------------------------------------

fn expect(status: DmpcStatus, expected: DmpcStatus, needle: &str) {
    let message = last_error();
    assert_eq!(status, expected, "message: {message}");
    assert!(
        message.contains(needle),
        "message {message:?} does not contain {needle:?}"
    );
}

/// A scalar plant x⁺ = 0.9 x + u, y = x⁺ that misbehaves on purpose at its `fail_at`-th step call.
#[derive(Clone)]
struct Hostile {
    calls: usize,
    fail_at: usize,
    mode: Mode,
    /// For re-entry: the plant handle running this callback.
    plant: *const DmpcPlant,
    inner_status: Option<DmpcStatus>,
    inner_message: String,
    sleep: Duration,
}

#[derive(Clone, Copy, PartialEq)]
enum Mode {
    Fail,
    NaN,
    Unwritten,
    Reenter,
    Slow,
}

unsafe extern "C" fn hostile_step(
    x: *const f64,
    u: *const f64,
    _theta: *const f64,
    x_next: *mut f64,
    y: *mut f64,
    user_data: *mut c_void,
) -> c_int {
    let h = unsafe { &mut *(user_data as *mut Hostile) };
    let k = h.calls;
    h.calls += 1;
    let value = unsafe { 0.9 * *x + *u };
    unsafe { *x_next = value };
    if k == h.fail_at {
        match h.mode {
            Mode::Fail => {
                let why = CString::new("the reactor ran dry").unwrap();
                unsafe { dmpc_callback_error(why.as_ptr()) };
                return 3;
            }
            Mode::NaN => {
                unsafe { *y = f64::NAN };
                return 0;
            }
            Mode::Unwritten => return 0,
            Mode::Reenter => {
                let (x0, u0) = ([0.0], [0.0]);
                let mut y0 = [0.0];
                h.inner_status = Some(unsafe {
                    dmpc_rollout(
                        h.plant,
                        x0.as_ptr(),
                        1,
                        u0.as_ptr(),
                        1,
                        null(),
                        0,
                        y0.as_mut_ptr(),
                        1,
                        null_mut(),
                        0,
                    )
                });
                h.inner_message = last_error();
                return 1;
            }
            Mode::Slow => {}
        }
    }
    if h.mode == Mode::Slow {
        std::thread::sleep(h.sleep);
    }
    unsafe { *y = value };
    0
}

unsafe extern "C" fn hostile_vjp(
    _x: *const f64,
    _u: *const f64,
    _theta: *const f64,
    x_next_bar: *const f64,
    y_bar: *const f64,
    x_bar: *mut f64,
    u_bar: *mut f64,
    _theta_bar: *mut f64,
    _user_data: *mut c_void,
) -> c_int {
    unsafe {
        let g = *x_next_bar + *y_bar;
        *x_bar = 0.9 * g;
        *u_bar = g;
    }
    0
}

fn hostile_callbacks(h: *mut Hostile) -> DmpcPlantCallbacks {
    let mut cb = DmpcPlantCallbacks::default();
    assert_eq!(unsafe { dmpc_plant_callbacks_default(&mut cb) }, DMPC_OK);
    cb.nx = 1;
    cb.nu = 1;
    cb.ny = 1;
    cb.step = Some(hostile_step);
    cb.step_vjp = Some(hostile_vjp);
    cb.user_data = h as *mut c_void;
    cb
}

fn hostile(mode: Mode, fail_at: usize) -> Box<Hostile> {
    Box::new(Hostile {
        calls: 0,
        fail_at,
        mode,
        plant: null(),
        inner_status: None,
        inner_message: String::new(),
        sleep: Duration::from_millis(20),
    })
}

fn create(cb: &DmpcPlantCallbacks) -> (DmpcStatus, *mut DmpcPlant) {
    let mut p = std::ptr::dangling_mut::<DmpcPlant>(); // garbage: a failed create resets it
    let status = unsafe { dmpc_plant_create_callbacks(cb, &mut p) };
    (status, p)
}

fn rollout_50(p: *const DmpcPlant) -> DmpcStatus {
    let u = [0.1; 50];
    let mut y = [0.0; 50];
    unsafe {
        dmpc_rollout(
            p,
            [0.0].as_ptr(),
            1,
            u.as_ptr(),
            50,
            null(),
            0,
            y.as_mut_ptr(),
            50,
            null_mut(),
            0,
        )
    }
}

#[test]
fn null_pointers_are_refused_with_their_names() {
    let mut h = hostile(Mode::Fail, usize::MAX);
    let mut p = null_mut();
    expect(
        unsafe { dmpc_plant_create_callbacks(null(), &mut p) },
        DMPC_ERROR_NULL_POINTER,
        "callbacks is NULL",
    );
    let cb = hostile_callbacks(&mut *h);
    expect(
        unsafe { dmpc_plant_create_callbacks(&cb, null_mut()) },
        DMPC_ERROR_NULL_POINTER,
        "out is NULL",
    );
    let mut no_step = cb;
    no_step.step = None;
    let (status, p) = create(&no_step);
    expect(status, DMPC_ERROR_NULL_POINTER, "callbacks.step is NULL");
    assert!(p.is_null());
    let mut no_vjp = cb;
    no_vjp.step_vjp = None;
    expect(
        create(&no_vjp).0,
        DMPC_ERROR_NULL_POINTER,
        "callbacks.step_vjp is NULL",
    );
    let names: [*const c_char; 1] = [null()];
    let mut null_name = cb;
    null_name.output_names = names.as_ptr();
    expect(
        create(&null_name).0,
        DMPC_ERROR_NULL_POINTER,
        "callbacks.output_names[0] is NULL",
    );
    let mut clone_without_free = cb;
    clone_without_free.clone_user_data = Some(linear_clone);
    expect(
        create(&clone_without_free).0,
        DMPC_ERROR_INVALID_ARGUMENT,
        "free_user_data is NULL",
    );
}

#[test]
fn zero_absurd_dims_and_a_wrong_struct_size_are_refused() {
    let mut h = hostile(Mode::Fail, usize::MAX);
    let cb = hostile_callbacks(&mut *h);
    let mut zero_nu = cb;
    zero_nu.nu = 0;
    expect(create(&zero_nu).0, DMPC_ERROR_INVALID_ARGUMENT, "nu is 0");
    let mut zero_ny = cb;
    zero_ny.ny = 0;
    expect(create(&zero_ny).0, DMPC_ERROR_INVALID_ARGUMENT, "ny is 0");
    for absurd in [1usize << 40, usize::MAX] {
        let mut big = cb;
        big.nx = absurd;
        expect(create(&big).0, DMPC_ERROR_INVALID_ARGUMENT, "nx = ");
        let mut big = cb;
        big.ntheta = absurd;
        expect(
            create(&big).0,
            DMPC_ERROR_INVALID_ARGUMENT,
            "absurdly large",
        );
    }
    let mut old = cb;
    old.struct_size = std::mem::size_of::<DmpcPlantCallbacks>() - 8;
    expect(
        create(&old).0,
        DMPC_ERROR_INVALID_ARGUMENT,
        "callbacks.struct_size",
    );
    let bad_default = [f64::NAN];
    let mut nan_default = cb;
    nan_default.initial_state = bad_default.as_ptr();
    expect(
        create(&nan_default).0,
        DMPC_ERROR_NON_FINITE,
        "initial_state[0]",
    );
    // A static plant (nx = 0) is fine.
    let mut static_plant = cb;
    static_plant.nx = 0;
    let (status, p) = create(&static_plant);
    assert_eq!(status, DMPC_OK, "{}", last_error());
    free_plants(&[p]);
}

#[test]
fn a_callback_failing_at_step_17_of_50_names_the_callback_the_step_and_its_message() {
    let mut h = hostile(Mode::Fail, 17);
    let (status, p) = create(&hostile_callbacks(&mut *h));
    assert_eq!(status, DMPC_OK);
    expect(
        rollout_50(p),
        DMPC_ERROR_CALLBACK,
        "rollout step 17: step callback returned 3: the reactor ran dry",
    );
    assert!(
        last_error().starts_with("dmpc_rollout: "),
        "{}",
        last_error()
    );
    assert_eq!(h.calls, 18, "the rollout stops at the failing step");
    // The message does not leak into the next failure: a callback returning non-zero without one.
    h.calls = 0;
    h.mode = Mode::Reenter;
    h.plant = null();
    h.fail_at = 2;
    expect(
        rollout_50(p),
        DMPC_ERROR_CALLBACK,
        "rollout step 2: step callback returned 1",
    );
    assert!(!last_error().contains("ran dry"), "{}", last_error());
    assert!(!dmpc_status_string(12).is_null());
    free_plants(&[p]);
}

#[test]
fn a_callback_writing_nan_or_leaving_an_output_unwritten_is_non_finite_naming_output_and_step() {
    for (mode, needle) in [(Mode::NaN, "is NaN"), (Mode::Unwritten, "not written")] {
        let mut h = hostile(mode, 23);
        let names = [CString::new("temperature").unwrap()];
        let name_ptrs: Vec<*const c_char> = names.iter().map(|n| n.as_ptr()).collect();
        let mut cb = hostile_callbacks(&mut *h);
        cb.output_names = name_ptrs.as_ptr();
        let (status, p) = create(&cb);
        assert_eq!(status, DMPC_OK);
        drop(names); // copied at creation
        expect(
            rollout_50(p),
            DMPC_ERROR_NON_FINITE,
            "rollout step 23: step callback: y[0] (temperature)",
        );
        assert!(last_error().contains(needle), "{}", last_error());
        free_plants(&[p]);
    }
}

#[test]
fn a_callback_re_entering_its_own_handle_is_refused_not_deadlocked() {
    let mut h = hostile(Mode::Reenter, 4);
    let (status, p) = create(&hostile_callbacks(&mut *h));
    assert_eq!(status, DMPC_OK);
    h.plant = p;
    expect(
        rollout_50(p),
        DMPC_ERROR_CALLBACK,
        "rollout step 4: step callback returned 1",
    );
    assert_eq!(h.inner_status, Some(DMPC_ERROR_INVALID_ARGUMENT));
    assert!(
        h.inner_message.contains("re-entrant call"),
        "{}",
        h.inner_message
    );
    // A clone sharing the user_data (no clone_user_data) re-entered from the callback: refused
    // by the user_data's own guard.
    let mut copy = null_mut();
    assert_eq!(unsafe { dmpc_plant_clone(p, &mut copy) }, DMPC_OK);
    h.calls = 0;
    h.plant = copy;
    expect(
        rollout_50(p),
        DMPC_ERROR_CALLBACK,
        "step callback returned 1",
    );
    assert_eq!(h.inner_status, Some(DMPC_ERROR_INVALID_ARGUMENT));
    assert!(
        h.inner_message.contains("user_data is busy"),
        "{}",
        h.inner_message
    );
    // Afterwards both handles work again.
    h.mode = Mode::Fail;
    h.fail_at = usize::MAX;
    assert_eq!(rollout_50(p), DMPC_OK, "{}", last_error());
    assert_eq!(rollout_50(copy), DMPC_OK, "{}", last_error());
    free_plants(&[p, copy]);
}

unsafe extern "C" fn cancel_after_three(_fraction: f64, user_data: *mut c_void) -> c_int {
    let calls = unsafe { &*(user_data as *const AtomicUsize) };
    c_int::from(calls.fetch_add(1, Ordering::SeqCst) < 3)
}

#[test]
fn a_slow_callback_is_cancelled_through_the_progress_callback() {
    let mut h = hostile(Mode::Slow, usize::MAX);
    let (status, p) = create(&hostile_callbacks(&mut *h));
    assert_eq!(status, DMPC_OK);
    let asked = AtomicUsize::new(0);
    let status = unsafe {
        dmpc_plant_set_progress(
            p,
            Some(cancel_after_three),
            &asked as *const AtomicUsize as *mut c_void,
        )
    };
    assert_eq!(status, DMPC_OK);
    let start = Instant::now();
    expect(
        rollout_50(p),
        DMPC_ERROR_CANCELLED,
        "rollout step 3: stopped by the progress callback",
    );
    // 3 slow steps ran (60 ms), not 50 (1 s).
    assert_eq!(h.calls, 3);
    assert!(
        start.elapsed() < Duration::from_millis(600),
        "{:?}",
        start.elapsed()
    );
    free_plants(&[p]);
}

unsafe extern "C" fn clone_fails(_user_data: *mut c_void) -> *mut c_void {
    null_mut()
}

unsafe extern "C" fn free_nothing(_user_data: *mut c_void) {}

#[test]
fn a_copy_whose_clone_user_data_failed_reports_it_on_use() {
    let mut h = hostile(Mode::Fail, usize::MAX);
    let mut cb = hostile_callbacks(&mut *h);
    cb.clone_user_data = Some(clone_fails);
    cb.free_user_data = Some(free_nothing);
    let (status, p) = create(&cb);
    assert_eq!(status, DMPC_OK);
    let mut copy = null_mut();
    assert_eq!(unsafe { dmpc_plant_clone(p, &mut copy) }, DMPC_OK);
    expect(
        rollout_50(copy),
        DMPC_ERROR_CALLBACK,
        "clone_user_data returned NULL",
    );
    assert_eq!(rollout_50(p), DMPC_OK, "{}", last_error());
    free_plants(&[p, copy]);
}
