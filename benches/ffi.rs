//! The cost of the C layer itself: the same rollout and gradient called through `dmpc_rollout` /
//! `dmpc_gradient` (pointer checks, lock, copies) and through the Rust API directly, on a small
//! linear plant where the physics is cheap and the overhead shows.

use std::ffi::CString;
use std::ptr::{null, null_mut};

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use diffmpc::core::checkpoint::MemoryBudget;
use diffmpc::core::rollout::{rollout, rollout_vjp};
use diffmpc::ffi::plant::{dmpc_gradient, dmpc_plant_create, dmpc_plant_free, dmpc_rollout};
use diffmpc::ffi::DmpcStatus;
use diffmpc::plants::plant_from_json;

const CONFIG: &str = r#"{"kind": "linear", "A": [[0.95, 0.1], [-0.1, 0.95]], "B": [[0.0], [0.1]],
  "C": [[1.0, 0.0]], "x0": [1.0, 0.0], "parameters": ["A.0.1", "B.1.0"]}"#;

fn bench_overhead(c: &mut Criterion) {
    let config = CString::new(CONFIG).unwrap();
    let mut handle = null_mut();
    assert_eq!(
        unsafe { dmpc_plant_create(config.as_ptr(), &mut handle) },
        DmpcStatus::DMPC_OK
    );
    let mut plant = plant_from_json(CONFIG).unwrap();
    let (x0, theta) = ([1.0, 0.0], [0.1, 0.1]);
    for n in [10usize, 1000] {
        let u: Vec<f64> = (0..n).map(|i| (i as f64 * 0.37).sin()).collect();
        let y_bar: Vec<f64> = (0..n).map(|i| (i as f64 * 0.11).cos()).collect();
        let (mut y, mut u_bar, mut theta_bar) = (vec![0.0; n], vec![0.0; n], [0.0; 2]);
        c.bench_function(&format!("rollout n={n} rust"), |b| {
            b.iter(|| rollout(plant.as_mut(), &x0, black_box(&u), &theta).unwrap())
        });
        c.bench_function(&format!("rollout n={n} c_abi"), |b| {
            b.iter(|| unsafe {
                dmpc_rollout(
                    handle,
                    x0.as_ptr(),
                    2,
                    black_box(u.as_ptr()),
                    n,
                    theta.as_ptr(),
                    2,
                    y.as_mut_ptr(),
                    n,
                    null_mut(),
                    0,
                )
            })
        });
        c.bench_function(&format!("gradient n={n} rust"), |b| {
            b.iter(|| {
                rollout_vjp(
                    plant.as_mut(),
                    &x0,
                    &u,
                    &theta,
                    black_box(&y_bar),
                    None,
                    MemoryBudget::Auto,
                )
                .unwrap()
            })
        });
        c.bench_function(&format!("gradient n={n} c_abi"), |b| {
            b.iter(|| unsafe {
                dmpc_gradient(
                    handle,
                    x0.as_ptr(),
                    2,
                    u.as_ptr(),
                    n,
                    theta.as_ptr(),
                    2,
                    black_box(y_bar.as_ptr()),
                    n,
                    null(),
                    0,
                    u_bar.as_mut_ptr(),
                    n,
                    theta_bar.as_mut_ptr(),
                    2,
                    null_mut(),
                    0,
                )
            })
        });
    }
    unsafe { dmpc_plant_free(handle) };
}

criterion_group!(benches, bench_overhead);
criterion_main!(benches);
