//! The beamline plant's hot paths on the IPF lattice (8 sizes, 7 quadrupole inputs, 4 beam
//! parameters). Every call is at a fresh (u, θ) (the inputs cycle through 64 distinct points, more
//! than the plant keeps forward frames for), so nothing is served from the frames unless the
//! benchmark says so:
//!
//! - `forward`: one y = h(u; θ);
//! - `vjp`: one cold VJP (forward + reverse);
//! - `forward_then_vjp`: a forward and then the VJP at the same point (the VJP reuses the frame):
//!   what one optimiser iteration costs per horizon stage;
//! - `jacobian_8x11`: the full Jacobian (one forward, one reverse sweep per output);
//! - `jvp`: one cold forward-mode directional derivative.

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use diffmpc::beam::BeamlinePlant;
use diffmpc::core::config::parse_json;
use diffmpc::Plant;

fn ipf() -> BeamlinePlant {
    BeamlinePlant::from_config(&parse_json(diffmpc::beam::IPF_CONFIG).unwrap()).unwrap()
}

/// 64 distinct input vectors near the IPF setpoints.
fn inputs() -> Vec<[f64; 7]> {
    (0..64)
        .map(|i| {
            let d = 1e-3 * i as f64;
            [2.9 + d, -2.1 - d, 1.9 + d, -1.6, 2.5 - d, -2.0, 1.4 + d]
        })
        .collect()
}

fn bench(c: &mut Criterion) {
    let mut plant = ipf();
    let us = inputs();
    let theta = [0.0052, 0.0011, 0.0043, 0.0008];
    let y_bar = [0.3, -0.2, 0.5, 0.1, -0.4, 0.7, 1.0, -0.9];
    let mut y = [0.0; 8];
    let mut k = 0;
    c.bench_function("beam/ipf_forward_8_sizes", |b| {
        b.iter(|| {
            k = (k + 1) % us.len();
            plant
                .step(&[], black_box(&us[k]), black_box(&theta), &mut [], &mut y)
                .unwrap();
            black_box(y[7])
        })
    });
    let (mut u_bar, mut theta_bar) = ([0.0; 7], [0.0; 4]);
    c.bench_function("beam/ipf_vjp_cold", |b| {
        b.iter(|| {
            k = (k + 1) % us.len();
            plant
                .step_vjp(
                    &[],
                    black_box(&us[k]),
                    black_box(&theta),
                    &[],
                    black_box(&y_bar),
                    &mut [],
                    &mut u_bar,
                    &mut theta_bar,
                )
                .unwrap();
            black_box(u_bar[0])
        })
    });
    c.bench_function("beam/ipf_forward_then_vjp", |b| {
        b.iter(|| {
            k = (k + 1) % us.len();
            plant
                .step(&[], black_box(&us[k]), black_box(&theta), &mut [], &mut y)
                .unwrap();
            plant
                .step_vjp(
                    &[],
                    &us[k],
                    &theta,
                    &[],
                    black_box(&y_bar),
                    &mut [],
                    &mut u_bar,
                    &mut theta_bar,
                )
                .unwrap();
            black_box(u_bar[0] + y[0])
        })
    });
    let (mut j_u, mut j_theta) = ([0.0; 56], [0.0; 32]);
    c.bench_function("beam/ipf_jacobian_8x11", |b| {
        b.iter(|| {
            k = (k + 1) % us.len();
            plant
                .jacobian(black_box(&us[k]), black_box(&theta), &mut j_u, &mut j_theta)
                .unwrap();
            black_box(j_u[0])
        })
    });
    let u_dot = [0.1, 0.2, -0.3, 0.4, 0.5, -0.6, 0.7];
    let theta_dot = [1e-4, 2e-5, -1e-4, 3e-5];
    c.bench_function("beam/ipf_jvp_cold", |b| {
        b.iter(|| {
            k = (k + 1) % us.len();
            plant
                .step_jvp(
                    &[],
                    black_box(&us[k]),
                    black_box(&theta),
                    &[],
                    &u_dot,
                    &theta_dot,
                    &mut [],
                    &mut y,
                )
                .unwrap();
            black_box(y[0])
        })
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
