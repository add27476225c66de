//! The per-step cost of the callback path (issue 16; target ≤ 100 ns): the same linear plant as a
//! built-in `LinearPlant` and as a `CallbackPlant` whose `extern "C"` callbacks run that plant's
//! own arithmetic, so the difference per step is only what the callback path adds (NaN pre-fill,
//! the user_data lock and re-entry marker, the finiteness checks, the indirect call).
//!
//!     cargo bench --bench user_plant
//!
//! overhead per step = (median(callbacks) − median(linear)) / 1000.
//!
//! Load-independent: instruction counts under callgrind, one plant per run (no criterion):
//!
//!     DMPC_BENCH_ONLY=linear    valgrind --tool=callgrind target/release/deps/user_plant-* --bench
//!     DMPC_BENCH_ONLY=callbacks valgrind --tool=callgrind target/release/deps/user_plant-* --bench
//!
//! overhead per step = (Ir(callbacks) − Ir(linear)) / (REPEATS × 1000), for rollout + gradient.
//!
//! Times are the benchmark thread's CPU time (CLOCK_THREAD_CPUTIME_ID), not wall time: on a shared
//! machine the wall clock also counts the time other processes held the core, which swamps a
//! difference of tens of nanoseconds per step.

use std::ffi::{c_int, c_void};
use std::time::Duration;

use criterion::{black_box, criterion_group, Criterion};
use diffmpc::core::checkpoint::MemoryBudget;
use diffmpc::core::rollout::{rollout, rollout_vjp};
use diffmpc::linear::LinearPlant;
use diffmpc::user_plant::{CallbackPlant, Callbacks, Description};
use diffmpc::Plant;

const STEPS: usize = 1000;

fn linear() -> LinearPlant {
    // The 4-state, 2-input, 2-output system of benches/linear.rs.
    let a = vec![
        0.95, 0.1, 0.0, 0.0, -0.1, 0.95, 0.0, 0.0, 0.0, 0.0, 0.9, 0.2, 0.0, 0.0, -0.2, 0.9,
    ];
    let b = vec![0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 0.0, 0.1];
    let c = vec![1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0];
    LinearPlant::new(a, b, c, vec![0.0; 4], 4, 2, 2, &["A.0.1", "B.1.0"])
        .unwrap()
        .with_initial_state(vec![1.0, 0.0, -1.0, 0.5])
}

unsafe fn slice<'a>(p: *const f64, n: usize) -> &'a [f64] {
    unsafe { std::slice::from_raw_parts(p, n) }
}

unsafe fn slice_mut<'a>(p: *mut f64, n: usize) -> &'a mut [f64] {
    unsafe { std::slice::from_raw_parts_mut(p, n) }
}

unsafe extern "C" fn step(
    x: *const f64,
    u: *const f64,
    theta: *const f64,
    x_next: *mut f64,
    y: *mut f64,
    user_data: *mut c_void,
) -> c_int {
    let plant = unsafe { &mut *(user_data as *mut LinearPlant) };
    let r = unsafe {
        plant.step(
            slice(x, 4),
            slice(u, 2),
            slice(theta, 2),
            slice_mut(x_next, 4),
            slice_mut(y, 2),
        )
    };
    c_int::from(r.is_err())
}

unsafe extern "C" fn step_vjp(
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
    let plant = unsafe { &mut *(user_data as *mut LinearPlant) };
    let r = unsafe {
        plant.step_vjp(
            slice(x, 4),
            slice(u, 2),
            slice(theta, 2),
            slice(x_next_bar, 4),
            slice(y_bar, 2),
            slice_mut(x_bar, 4),
            slice_mut(u_bar, 2),
            slice_mut(theta_bar, 2),
        )
    };
    c_int::from(r.is_err())
}

unsafe extern "C" fn free(user_data: *mut c_void) {
    drop(unsafe { Box::from_raw(user_data as *mut LinearPlant) });
}

fn callback_plant() -> CallbackPlant {
    let mut reference = linear();
    let mut description = Description::new(reference.dims());
    description.nominal_theta = reference.nominal_theta();
    description.initial_state = reference.initial_state().unwrap();
    let callbacks = Callbacks {
        step,
        step_vjp,
        step_jvp: None,
        clone_user_data: None,
        free_user_data: Some(free),
    };
    let user_data = Box::into_raw(Box::new(reference)) as *mut c_void;
    // SAFETY: the callbacks read and write exactly the plant's dimensions on its own LinearPlant.
    unsafe { CallbackPlant::new(callbacks, description, user_data) }.unwrap()
}

fn thread_cpu_time() -> Duration {
    let mut t = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: a valid timespec to write; CLOCK_THREAD_CPUTIME_ID exists on Linux.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut t) };
    assert_eq!(rc, 0, "clock_gettime(CLOCK_THREAD_CPUTIME_ID)");
    Duration::new(t.tv_sec as u64, t.tv_nsec as u32)
}

/// Runs `f` `iterations` times and returns the CPU time this thread spent.
fn cpu_time(iterations: u64, mut f: impl FnMut()) -> Duration {
    let start = thread_cpu_time();
    for _ in 0..iterations {
        f();
    }
    thread_cpu_time() - start
}

fn bench_per_step(c: &mut Criterion) {
    let mut builtin = linear();
    let mut callbacks = callback_plant();
    let x0 = builtin.initial_state().unwrap();
    let theta = builtin.nominal_theta();
    let u: Vec<f64> = (0..2 * STEPS).map(|i| (i as f64 * 0.37).sin()).collect();
    let y_bar: Vec<f64> = (0..2 * STEPS).map(|i| (i as f64 * 0.11).cos()).collect();
    let plants: [(&str, &mut dyn Plant); 2] =
        [("linear", &mut builtin), ("callbacks", &mut callbacks)];
    for (name, plant) in plants {
        c.bench_function(&format!("rollout n={STEPS} {name}"), |b| {
            b.iter_custom(|n| {
                cpu_time(n, || {
                    black_box(rollout(&mut *plant, &x0, black_box(&u), &theta).unwrap());
                })
            })
        });
        c.bench_function(&format!("rollout+gradient n={STEPS} {name}"), |b| {
            b.iter_custom(|n| {
                cpu_time(n, || {
                    black_box(
                        rollout_vjp(
                            &mut *plant,
                            &x0,
                            &u,
                            &theta,
                            black_box(&y_bar),
                            None,
                            MemoryBudget::StoreAll,
                        )
                        .unwrap(),
                    );
                })
            })
        });
    }
}

/// Rollouts and gradients of one plant only, for instruction counts under callgrind.
const REPEATS: usize = 100;

fn count_only(which: &str) {
    let mut builtin = linear();
    let mut callbacks = callback_plant();
    let x0 = builtin.initial_state().unwrap();
    let theta = builtin.nominal_theta();
    let u: Vec<f64> = (0..2 * STEPS).map(|i| (i as f64 * 0.37).sin()).collect();
    let y_bar: Vec<f64> = (0..2 * STEPS).map(|i| (i as f64 * 0.11).cos()).collect();
    let plant: &mut dyn Plant = match which {
        "linear" => &mut builtin,
        "callbacks" => &mut callbacks,
        other => panic!("DMPC_BENCH_ONLY={other}: expected linear or callbacks"),
    };
    for _ in 0..REPEATS {
        black_box(rollout(&mut *plant, &x0, black_box(&u), &theta).unwrap());
        black_box(
            rollout_vjp(
                &mut *plant,
                &x0,
                &u,
                &theta,
                black_box(&y_bar),
                None,
                MemoryBudget::StoreAll,
            )
            .unwrap(),
        );
    }
}

criterion_group!(benches, bench_per_step);

fn main() {
    if let Ok(which) = std::env::var("DMPC_BENCH_ONLY") {
        count_only(&which);
        return;
    }
    benches();
    Criterion::default().configure_from_args().final_summary();
}
