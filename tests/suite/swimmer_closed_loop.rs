//! The paper's fluid experiment (§V) in closed loop on a small grid: the MPC optimises the gait
//! (projected Adam, 5 steps per cycle, the paper's per-input rates) on a model with η̂ while the
//! true plant runs with η_true, and the estimator fits log η to the measured powers.
//!
//! Reductions against the paper, so that the loop runs in CI on two cores:
//! - a 32² grid on a 3.2 m box ([`small_config`]: `swimmer-small`'s cell size, body and 0.5 Hz
//!   gait on a quarter of its area, 3 gait modes, one gait period per control step), with
//!   dt = 4 ms instead of 2 ms (500 solver steps per cycle; the plant checks the advective Courant
//!   and diffusion numbers before every step and would fail the test with `Error::Numerical` if
//!   the gait made them unstable). The same loop on `swimmer-small` itself is
//!   `examples/swimmer_closed_loop.rs` (`docs/results/swimmer_small_*`);
//! - the estimator runs after every cycle (M = 1) over the last W = 5 cycles, instead of every
//!   5th, so that 10 estimator updates fit in 10 cycles; each update is one Levenberg–Marquardt
//!   (Gauss–Newton) step, which needs no learning rate tuned to the power scale.
//!
//! What is asserted is the paper's qualitative result: η̂ within 1% of η_true within 10
//! estimator updates (and staying there), the power-prediction residual below 1e-3 of P̄_osc
//! once η̂ has converged, and a clearly higher efficiency at the end than at the start.
//! Both tests together: 22.6 s CPU (`/usr/bin/time` on the test binary; 126 s on `swimmer-small`).

use diffmpc::control::closed_loop::{ClosedLoop, ClosedLoopOptions, StepRecord};
use diffmpc::control::estimation::{Estimator, EstimatorOptions, EstimatorSolver};
use diffmpc::control::mpc::{Mpc, MpcOptions, MpcSolver};
use diffmpc::control::objective::Objective;
use diffmpc::plants::plant_from_value;
use serde_json::{json, Value};

const EFFICIENCY: &str = r#"{"terms":[{"type":"ratio","num":0,"den":1,"maximize":true}]}"#;

/// `swimmer-small` on a quarter of its area: 32² on a 3.2 m box (the same cell size h = 0.1 m,
/// chord, Reynolds number and 0.5 Hz gait), 3 gait modes instead of 6, one period (500 solver
/// steps of 4 ms) per control step instead of two — 8× cheaper per cycle.
fn small_config() -> Value {
    json!({"kind": "swimmer",
        "grid": {"nx": 32, "ny": 32, "lx": 3.2, "ly": 3.2}, "dt": 4e-3,
        "background_velocity": 1.0, "rheology": {"model": "newtonian", "viscosity": 1e-3},
        "body": {"semi_major": 0.5, "semi_minor": 0.06, "center": [1.0, 1.6], "markers": 32},
        "gait": {"frequency": 0.5, "modes": 3, "phase_lag": std::f64::consts::FRAC_PI_2,
                 "pitch_offset": 0.0, "initial": {"pitch_sin": [0.2], "heave_sin": [0.15]}},
        "periods_per_step": 1, "measure_periods": 1, "warmup_periods": 1,
        "advection": "van_leer", "inputs": "gait", "parameters": ["rheology.log_viscosity"]})
}

/// Per-input Adam rates: pitch coefficients (first half of u) 2e-2, heave 4e-3 (paper §V).
fn gait_rates(nu: usize) -> Vec<f64> {
    (0..nu)
        .map(|j| if j < nu / 2 { 2e-2 } else { 4e-3 })
        .collect()
}

struct Cycle {
    record: StepRecord,
    efficiency: f64,
    /// max over both powers of |P_pred(x_t, u_t; θ̂ used) − P_meas| / P̄_osc.
    residual: f64,
}

/// Runs the loop for `cycles` cycles from θ̂_0 = theta_guess; the model's one-cycle-ahead
/// prediction at the θ̂ the MPC planned with gives the residual.
fn build_loop(config: &Value, theta_true: f64, theta_guess: f64, gait_steps: usize) -> ClosedLoop {
    let true_plant = plant_from_value(config).unwrap();
    let d = true_plant.dims();
    assert_eq!((d.ny, d.nu, d.ntheta), (2, 12, 1));
    let objective = Objective::from_json(EFFICIENCY, d.ny, d.nu).unwrap();
    let options = MpcOptions {
        horizon: 1,
        solver: MpcSolver::ProjectedAdam,
        max_iterations: gait_steps,
        tolerance: 0.0,
        ..MpcOptions::default()
    };
    let mut mpc = Mpc::new(true_plant.clone_box(), options, objective).unwrap();
    mpc.set_learning_rates(&gait_rates(d.nu)).unwrap();
    let estimator = Estimator::new(
        true_plant.clone_box(),
        EstimatorOptions {
            window: 5,
            capacity: 5,
            solver: EstimatorSolver::LevenbergMarquardt,
            max_iterations: 1,
            tolerance: 0.0,
            ..EstimatorOptions::default()
        },
    )
    .unwrap();
    let u0 = true_plant.nominal_input();
    ClosedLoop::new(
        true_plant,
        &[theta_true],
        mpc,
        estimator,
        &[theta_guess],
        &u0,
        ClosedLoopOptions {
            estimate_every: 1,
            ..ClosedLoopOptions::default()
        },
    )
    .unwrap()
}

fn run_loop(
    config: &Value,
    theta_true: f64,
    theta_guess: f64,
    cycles: usize,
    gait_steps: usize,
) -> Vec<Cycle> {
    let mut closed_loop = build_loop(config, theta_true, theta_guess, gait_steps);
    let mut predictor = plant_from_value(config).unwrap();
    let d = predictor.dims();
    let (mut x_pred, mut y_pred) = (vec![0.0; d.nx], vec![0.0; d.ny]);
    (0..cycles)
        .map(|t| {
            let x_start = closed_loop.state().to_vec();
            let record = closed_loop.step().unwrap();
            predictor
                .step(
                    &x_start,
                    &record.u,
                    &record.theta_used,
                    &mut x_pred,
                    &mut y_pred,
                )
                .unwrap();
            // The MPC's own rollout of its returned plan (what `swimmer_closed_loop` reports)
            // is the prediction to the bit: the model's caches never change a result.
            let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            let predicted = closed_loop.mpc().predicted_outputs().unwrap();
            assert_eq!(bits(predicted), bits(&y_pred), "cycle {t}");
            let p_osc = record.y_true[1];
            assert!(p_osc > 0.0, "cycle {t}: P_osc = {p_osc} must be positive");
            let residual = (0..2)
                .map(|o| (y_pred[o] - record.y_measured[o]).abs() / p_osc)
                .fold(0.0, f64::max);
            let efficiency = record.y_true[0] / p_osc;
            eprintln!(
                "cycle {t}: E = {efficiency:.5}, P = [{:.5e}, {:.5e}], theta_hat = {:.6} \
                 (used {:.6}), residual = {residual:.3e}",
                record.y_true[0], record.y_true[1], record.theta_after[0], record.theta_used[0]
            );
            Cycle {
                record,
                efficiency,
                residual,
            }
        })
        .collect()
}

#[test]
fn newtonian_viscosity_converges_and_the_gait_improves() {
    let eta_true: f64 = 1e-3;
    let cycles = run_loop(&small_config(), eta_true.ln(), (2.0 * eta_true).ln(), 10, 5);

    // η̂ within 1% of η_true within 10 estimator updates (one per cycle here), and it stays.
    let relative = |c: &Cycle| (c.record.theta_after[0].exp() / eta_true - 1.0).abs();
    let first = cycles
        .iter()
        .position(|c| relative(c) < 0.01)
        .expect("η̂ never came within 1% of η_true in 10 estimator updates");
    for c in &cycles[first..] {
        assert!(
            relative(c) < 0.01,
            "cycle {}: η̂ left the 1% band again ({:.3e})",
            c.record.step,
            relative(c)
        );
    }
    eprintln!("η̂ within 1% after {} estimator updates", first + 1);

    // Once the MPC plans with the converged η̂, its predicted powers match the measured ones
    // to below 1e-3 of P_osc (paper Fig. c).
    for c in &cycles[first + 1..] {
        assert!(
            c.residual < 1e-3,
            "cycle {}: residual {:.3e} ≥ 1e-3 with η̂ converged",
            c.record.step,
            c.residual
        );
    }
    assert!(
        first + 1 < cycles.len(),
        "no cycle planned with the converged η̂"
    );

    // The efficiency clearly rises (paper Fig. a): mean of the last 5 cycles above the first 5
    // by more than a tenth of the range the loop explored.
    let e: Vec<f64> = cycles.iter().map(|c| c.efficiency).collect();
    let mean = |s: &[f64]| s.iter().sum::<f64>() / s.len() as f64;
    let (early, late) = (mean(&e[..5]), mean(&e[5..]));
    let range =
        e.iter().cloned().fold(f64::MIN, f64::max) - e.iter().cloned().fold(f64::MAX, f64::min);
    assert!(
        late > early + 0.1 * range,
        "efficiency did not rise: first 5 mean {early:.5}, last 5 mean {late:.5} (E = {e:?})"
    );
}

#[test]
fn carreau_yasuda_zero_shear_viscosity_converges() {
    // A shear-thinning fluid (n = 0.6) between η0 = 2e-3 and η∞ = 5e-4 m²/s, λ = 1 s: the foil's
    // shear rates (≈ 1–20 1/s) sit in the transition, so P depends on η0 but not only on it.
    let mut config = small_config();
    config["rheology"] = json!({"model": "carreau_yasuda",
        "eta_0": 2e-3, "eta_inf": 5e-4, "lambda": 1.0, "n": 0.6, "a": 2.0});
    config["parameters"] = json!(["rheology.log_eta_0"]);
    let eta_0_true: f64 = 2e-3;
    let cycles = run_loop(&config, eta_0_true.ln(), (1.5 * eta_0_true).ln(), 4, 2);
    let last = cycles.last().unwrap();
    let relative = (last.record.theta_after[0].exp() / eta_0_true - 1.0).abs();
    assert!(
        relative < 0.01,
        "η̂0 = {} after {} updates, {relative:.3e} from η0 = {eta_0_true}",
        last.record.theta_after[0].exp(),
        cycles.len()
    );
    assert!(
        last.residual < 1e-3 || cycles.len() < 2,
        "residual {:.3e} with η̂0 converged",
        last.residual
    );
}

#[test]
fn a_swimmer_loop_saved_after_one_cycle_and_restored_continues_bit_for_bit() {
    // What `swimmer_closed_loop --save/--resume` relies on for the paper's 100 cycles: the
    // plant's caches (step tape, marker interpolation) change the cost of a restored loop's
    // first solves, never a bit of their results.
    let eta_true: f64 = 1e-3;
    let config = small_config();
    let build = || build_loop(&config, eta_true.ln(), (2.0 * eta_true).ln(), 2);
    let bits = |r: &StepRecord| {
        [
            &r.u,
            &r.y_true,
            &r.theta_after,
            &r.mpc_loss_history,
            &r.estimation_loss_history,
        ]
        .iter()
        .flat_map(|v| v.iter().map(|x| x.to_bits()))
        .collect::<Vec<u64>>()
    };
    let mut straight = build();
    let uninterrupted: Vec<_> = (0..3).map(|_| bits(&straight.step().unwrap())).collect();
    let mut first = build();
    assert_eq!(bits(&first.step().unwrap()), uninterrupted[0]);
    let blob = first.save();
    drop(first);
    let mut resumed = build();
    resumed.restore(&blob).unwrap();
    for (t, expected) in uninterrupted.iter().enumerate().skip(1) {
        assert_eq!(
            &bits(&resumed.step().unwrap()),
            expected,
            "cycle {t} after the restore"
        );
    }
}
