//! The beamline plant's full derivative check, shared by the element tests: every Jacobian
//! column (JVP) against central differences, and every row (VJP) against those columns.
#![allow(dead_code)]

use diffmpc::beam::BeamlinePlant;
use diffmpc::Plant;

pub fn eval(plant: &mut BeamlinePlant, u: &[f64], theta: &[f64]) -> Vec<f64> {
    let mut y = vec![0.0; plant.dims().ny];
    plant.step(&[], u, theta, &mut [], &mut y).unwrap();
    y
}

pub fn max_abs(v: &[f64]) -> f64 {
    v.iter().fold(0.0f64, |m, x| m.max(x.abs()))
}

/// At the plant's nominal (u, θ), with `step_for(value, path)` the finite-difference step of
/// each input/parameter; `label` names the case in failures.
pub fn check_against_central_differences(
    plant: &mut BeamlinePlant,
    step_for: impl Fn(f64, &str) -> f64,
    label: &str,
) {
    let dims = plant.dims();
    let names: Vec<String> = plant
        .input_names()
        .into_iter()
        .chain(plant.parameter_names())
        .collect();
    let u = plant.nominal_input();
    let theta = plant.nominal_theta();
    let mut x: Vec<f64> = u.iter().chain(&theta).copied().collect();
    let mut columns = vec![];
    for k in 0..x.len() {
        let h = step_for(x[k], &names[k]);
        let x0 = x[k];
        x[k] = x0 + h;
        let plus = eval(plant, &x[..dims.nu], &x[dims.nu..]);
        x[k] = x0 - h;
        let minus = eval(plant, &x[..dims.nu], &x[dims.nu..]);
        x[k] = x0;
        let fd: Vec<f64> = plus
            .iter()
            .zip(&minus)
            .map(|(p, m)| (p - m) / (2.0 * h))
            .collect();
        let (mut u_dot, mut theta_dot) = (vec![0.0; dims.nu], vec![0.0; dims.ntheta]);
        if k < dims.nu {
            u_dot[k] = 1.0;
        } else {
            theta_dot[k - dims.nu] = 1.0;
        }
        let mut jvp = vec![0.0; dims.ny];
        plant
            .step_jvp(&[], &u, &theta, &[], &u_dot, &theta_dot, &mut [], &mut jvp)
            .unwrap();
        // Central differences at h = 1e-5·scale: truncation ~1e-10, roundoff ~1e-11 of the
        // column's scale; 1e-6 of the largest entry of the column (plus an absolute floor for
        // columns that are zero, e.g. a sextupole's k2) leaves room for both.
        let scale = max_abs(&jvp).max(max_abs(&fd));
        for i in 0..dims.ny {
            let err = (jvp[i] - fd[i]).abs();
            assert!(
                err <= 1e-6 * scale + 1e-12,
                "{label}: d y[{i}] / d {}: analytic {} vs central difference {} (|Δ| {err:e}, column scale {scale:e})",
                names[k],
                jvp[i],
                fd[i]
            );
        }
        columns.push(jvp);
    }
    // Rows from the VJP equal the JVP columns (two independent sweeps of the same derivative).
    for i in 0..dims.ny {
        let mut y_bar = vec![0.0; dims.ny];
        y_bar[i] = 1.0;
        let (mut u_bar, mut theta_bar) = (vec![0.0; dims.nu], vec![0.0; dims.ntheta]);
        plant
            .step_vjp(
                &[],
                &u,
                &theta,
                &[],
                &y_bar,
                &mut [],
                &mut u_bar,
                &mut theta_bar,
            )
            .unwrap();
        for (k, bar) in u_bar.iter().chain(&theta_bar).enumerate() {
            let col = &columns[k];
            assert!(
                (bar - col[i]).abs() <= 1e-10 * max_abs(col) + 1e-300,
                "{label}: row {i} / {}: VJP {bar} vs JVP {}",
                names[k],
                col[i]
            );
        }
    }
}
