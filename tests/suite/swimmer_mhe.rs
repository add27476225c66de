//! Moving-horizon estimation of the swimmer's flow from sparse probes, at a size a test can afford
//! (the code path of examples/swimmer_mhe.rs on a 32² grid, 250 solver steps per control step):
//! the true plant's wake comes from a warm-up under a gait the estimator does not know, the MHE
//! sees 16 window-mean velocity probes and the two powers, and its estimate of the velocity field
//! must be much closer to the truth than the same model run open loop from the same prior.

use diffmpc::control::mhe::{Mhe, MheOptions, MheSolver};
use diffmpc::fluid::SwimmerPlant;
use diffmpc::Plant;
use serde_json::{json, Value};

const ETA: f64 = 1e-3;

/// 32² on a 3.2 m box, one 1 s flapping period per control step, 16 probes on a 4 × 4 lattice
/// in the wake (off the grid lines), read as window means.
fn model_config() -> Value {
    let probes: Vec<Value> = (0..16)
        .map(|k| {
            let (c, r) = ((k / 4) as f64, (k % 4) as f64);
            json!([1.77 + 0.29 * c, 1.03 + 0.4 * r])
        })
        .collect();
    json!({"kind": "swimmer",
        "grid": {"nx": 32, "ny": 32, "lx": 3.2, "ly": 3.2}, "dt": 4e-3,
        "background_velocity": 1.0, "rheology": {"model": "newtonian", "viscosity": ETA},
        "body": {"semi_major": 0.5, "semi_minor": 0.06, "center": [1.0, 1.6], "markers": 32},
        "gait": {"frequency": 1.0, "modes": 3, "phase_lag": std::f64::consts::FRAC_PI_2,
                 "pitch_offset": 0.0, "initial": {"pitch_sin": [0.2], "heave_sin": [0.15]}},
        "periods_per_step": 1, "measure_periods": 1, "warmup_periods": 1,
        "advection": "van_leer", "parameters": ["rheology.log_viscosity"],
        "probes": probes, "probe_sampling": "mean", "threads": 1})
}

/// ‖a − b‖ / ‖b − U∞ e_x‖ over the two velocity fields.
fn field_error(a: &[f64], b: &[f64], cells: usize) -> f64 {
    let (mut num, mut den) = (0.0, 0.0);
    for k in 0..2 * cells {
        num += (a[k] - b[k]).powi(2);
        den += if k < cells { b[k] - 1.0 } else { b[k] }.powi(2);
    }
    (num / den).sqrt()
}

#[test]
fn mhe_from_sparse_probes_recovers_an_unknown_wake_far_better_than_the_open_loop_model() {
    let model_value = model_config();
    let mut true_value = model_value.clone();
    true_value["gait"]["initial"] =
        json!({"pitch_sin": [0.35, 0.0, 0.12], "heave_sin": [0.1, 0.0, 0.06]});
    let mut model = SwimmerPlant::from_config(&model_value).unwrap();
    let mut truth = SwimmerPlant::from_config(&true_value).unwrap();
    let d = model.dims();
    let cells = (d.nx - 4) / 3;
    let theta = [ETA.ln()];
    let u = model.nominal_input();

    let mut x = truth.initial_state().unwrap();
    let mut mhe = Mhe::new(
        model.clone_box(),
        MheOptions {
            window: 2,
            solver: MheSolver::Lbfgsb,
            max_iterations: 10,
            tolerance: 0.0,
            ..MheOptions::default()
        },
    )
    .unwrap();
    // The swimmer knows its pose (t, x_c, y_c, ψ_end): it is written into the prior and held by
    // bounds; the flow is what is estimated. P = 1 per cell, R = 1/σ² with σ = 1 cm/s for the
    // probes and 1 % for the powers.
    let mut prior = mhe.arrival_prior().to_vec();
    prior[3 * cells..].copy_from_slice(&x[3 * cells..]);
    mhe.set_arrival_prior(&prior, &[1.0]).unwrap();
    let (mut x_next, mut y) = (vec![0.0; d.nx], vec![0.0; d.ny]);
    model.step(&prior, &u, &theta, &mut x_next, &mut y).unwrap();
    let mut r = vec![1e4; d.ny];
    r[0] = (1e-2 * y[0]).powi(-2);
    r[1] = (1e-2 * y[1]).powi(-2);
    mhe.set_output_weights(&r).unwrap();

    let initial_error = field_error(&prior, &x, cells);
    let mut open_loop = prior.clone();
    let mut poses = vec![x[3 * cells..].to_vec()];
    let mut theta_run = theta;
    let mut y_model = vec![0.0; d.ny];
    let cycles = 3;
    for cycle in 0..cycles {
        truth.step(&x.clone(), &u, &theta, &mut x, &mut y).unwrap();
        model
            .step(&open_loop.clone(), &u, &theta, &mut open_loop, &mut y_model)
            .unwrap();
        poses.push(x[3 * cells..].to_vec());
        mhe.push(&u, &y, None).unwrap();
        let pose = &poses[(cycle + 1usize).saturating_sub(2)];
        let (mut lower, mut upper) = (vec![f64::NEG_INFINITY; d.nx], vec![f64::INFINITY; d.nx]);
        lower[3 * cells..].copy_from_slice(pose);
        upper[3 * cells..].copy_from_slice(pose);
        mhe.set_state_bounds(&lower, &upper).unwrap();
        mhe.estimate(&mut theta_run).unwrap();
    }
    let mhe_error = field_error(mhe.state_estimate(), &x, cells);
    let open_error = field_error(&open_loop, &x, cells);
    eprintln!(
        "velocity error: prior {initial_error:.4}, open loop after {cycles} cycles \
         {open_error:.4}, MHE {mhe_error:.4}"
    );
    // The unknown wake is a large error at the start, and running the model without the
    // measurements leaves much of it.
    assert!(initial_error > 0.3, "{initial_error}");
    assert!(open_error > 0.05, "{open_error}");
    // Measured (x86-64, this config): prior 0.481, open loop 0.176, MHE 0.039, i.e. 0.22× the
    // open loop and 0.082× the prior; the bounds leave a margin of ~1.6–1.8× over those ratios
    // (an MHE that did not use the probes would sit at the open loop's error).
    assert!(
        mhe_error < 0.35 * open_error,
        "MHE {mhe_error} vs open loop {open_error}"
    );
    assert!(
        mhe_error < 0.15 * initial_error,
        "MHE {mhe_error} vs prior {initial_error}"
    );
}
