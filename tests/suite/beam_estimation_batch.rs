//! The estimator on the plant's record batch (`Plant::batch_prepare`) against the same estimator
//! record by record: the paper's IPF estimation (projected Adam, 50 iterations, 11 records, θ =
//! the incoming beam's sizes), Levenberg–Marquardt, masked records with a prior, and the automatic
//! fall-back when θ holds an element key (its maps then move with θ).

use diffmpc::beam::BeamlinePlant;
use diffmpc::control::estimation::{
    Estimator, EstimatorOptions, EstimatorSolver, Reparameterization,
};
use diffmpc::control::SolveInfo;
use diffmpc::core::config::parse_json;
use diffmpc::Plant;
use serde_json::Value;

const THETA_TRUE: [f64; 4] = [0.005, 0.001, 0.0045, 0.0009];
const THETA_GUESS: [f64; 4] = [0.0065, 0.0007, 0.003375, 0.00126];

fn ipf_config() -> Value {
    parse_json(diffmpc::beam::IPF_CONFIG).unwrap()
}

/// 11 distinct input vectors near the IPF setpoints (as `benches/beam.rs`).
fn inputs() -> Vec<Vec<f64>> {
    (0..11)
        .map(|i| {
            let d = 1e-3 * i as f64;
            vec![2.9 + d, -2.1 - d, 1.9 + d, -1.6, 2.5 - d, -2.0, 1.4 + d]
        })
        .collect()
}

/// The paper's estimator over `plant` with the 11 records measured on the IPF at θ_true.
fn paper_estimator(
    plant: BeamlinePlant,
    solver: EstimatorSolver,
    batching: bool,
    theta: &[f64],
) -> Estimator {
    let n = theta.len();
    let mut truth = BeamlinePlant::from_config(&ipf_config()).unwrap();
    let mut estimator = Estimator::new(
        Box::new(plant),
        EstimatorOptions {
            window: 0,
            solver,
            max_iterations: 50,
            learning_rate: 1e-3,
            output_scale: 1000.0,
            ..EstimatorOptions::default()
        },
    )
    .unwrap();
    let (lo, hi): (Vec<f64>, Vec<f64>) = theta.iter().map(|t| (0.02 * t, 10.0 * t)).unzip();
    estimator.set_bounds(&lo, &hi).unwrap();
    let scales: Vec<Reparameterization> = theta
        .iter()
        .map(|&g| Reparameterization::Scale(g))
        .collect();
    estimator.set_reparameterization(&scales).unwrap();
    estimator.set_record_batching(batching);
    let mut y = vec![0.0; 8];
    for u in inputs() {
        truth.step(&[], &u, &THETA_TRUE, &mut [], &mut y).unwrap();
        estimator.push(&[], &u[..7 - (n - 4)], &y).unwrap();
    }
    assert_eq!(estimator.dims().ntheta, n);
    estimator
}

fn relative(a: f64, b: f64) -> f64 {
    (a - b).abs() / b.abs().max(f64::MIN_POSITIVE)
}

fn worst(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| relative(*x, *y))
        .fold(0.0, f64::max)
}

/// θ, the loss history and the counts of two estimates agree to `tolerance` relative.
fn assert_agree(
    (theta_a, info_a, history_a): &(Vec<f64>, SolveInfo, Vec<f64>),
    (theta_b, info_b, history_b): &(Vec<f64>, SolveInfo, Vec<f64>),
    tolerance: f64,
    what: &str,
) {
    assert_eq!(info_a.iterations, info_b.iterations, "{what}: iterations");
    assert_eq!(info_a.status, info_b.status, "{what}: status");
    assert_eq!(
        info_a.loss_evaluations, info_b.loss_evaluations,
        "{what}: loss evaluations"
    );
    let dt = worst(theta_a, theta_b);
    let dh = worst(history_a, history_b);
    let df = relative(info_a.final_loss, info_b.final_loss);
    assert!(
        dt <= tolerance && dh <= tolerance && df <= tolerance,
        "{what}: θ differs by {dt:.2e}, the loss history by {dh:.2e}, the final loss by {df:.2e} \
         (relative; allowed {tolerance:.0e})"
    );
}

fn estimate(estimator: &mut Estimator, start: &[f64]) -> (Vec<f64>, SolveInfo, Vec<f64>) {
    let mut theta = start.to_vec();
    let info = estimator.estimate(&mut theta).unwrap();
    (theta, info, estimator.loss_history().to_vec())
}

fn ipf() -> BeamlinePlant {
    BeamlinePlant::from_config(&ipf_config()).unwrap()
}

#[test]
fn the_paper_estimation_is_the_same_on_the_record_batch() {
    let mut batched = paper_estimator(ipf(), EstimatorSolver::Adam, true, &THETA_GUESS);
    let mut single = paper_estimator(ipf(), EstimatorSolver::Adam, false, &THETA_GUESS);
    let mut propagating_plant = ipf();
    propagating_plant.set_record_linearisation(false);
    let mut propagating =
        paper_estimator(propagating_plant, EstimatorSolver::Adam, true, &THETA_GUESS);
    let reference = estimate(&mut single, &THETA_GUESS);
    // It fits (the paper's small steps: the loss falls by a third over the 50).
    let h = &reference.2;
    assert_eq!(h.len(), 50, "the loss at every iteration");
    assert!(h[49] < 0.7 * h[0], "loss {} → {}", h[0], h[49]);
    // Twice: the second estimate runs on the records the first one linearised.
    for round in 0..2 {
        let on = estimate(&mut batched, &THETA_GUESS);
        assert_agree(
            &on,
            &reference,
            1e-13,
            &format!("round {round}: batch vs records"),
        );
        // The propagation (no linearisations, so no batch: every evaluation propagates).
        let plain = estimate(&mut propagating, &THETA_GUESS);
        assert_agree(
            &on,
            &plain,
            1e-13,
            &format!("round {round}: batch vs propagation"),
        );
    }
}

#[test]
fn levenberg_marquardt_is_the_same_on_the_record_batch() {
    let solver = EstimatorSolver::LevenbergMarquardt;
    let mut batched = paper_estimator(ipf(), solver, true, &THETA_GUESS);
    let mut single = paper_estimator(ipf(), solver, false, &THETA_GUESS);
    let on = estimate(&mut batched, &THETA_GUESS);
    let off = estimate(&mut single, &THETA_GUESS);
    // Gauss–Newton reaches θ_true (noise-free records).
    assert!(worst(&on.0, &THETA_TRUE) < 1e-8, "θ = {:?}", on.0);
    // It ends at θ_true, where the loss is rounding noise (≈ 1e-20): the histories are compared
    // on the scale of the starting loss there.
    let scale = off.2[0];
    let gap =
        on.2.iter()
            .zip(&off.2)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
    assert_eq!(on.2.len(), off.2.len());
    assert!(
        gap <= 1e-13 * scale,
        "LM loss histories differ by {gap:.2e} of {scale:.2e}"
    );
    assert!(
        worst(&on.0, &off.0) <= 1e-12,
        "LM θ: {:?} vs {:?}",
        on.0,
        off.0
    );
    assert_eq!(on.1.iterations, off.1.iterations);
    // The information matrix (outside an estimate: record by record) at the estimate.
    let f_on = batched.information(&on.0).unwrap();
    let f_off = single.information(&on.0).unwrap();
    assert!(worst(f_on.as_slice(), f_off.as_slice()) <= 1e-13);
}

#[test]
fn masked_records_and_a_prior_are_the_same_on_the_record_batch() {
    let run = |batching: bool| {
        let mut e = paper_estimator(ipf(), EstimatorSolver::Adam, batching, &THETA_GUESS);
        // Two more records with screens retracted (masked readings hold NaN).
        let mut truth = ipf();
        let mut y = vec![0.0; 8];
        for (k, u) in inputs().iter().enumerate().take(2) {
            let u: Vec<f64> = u.iter().map(|v| v * 1.01).collect();
            truth.step(&[], &u, &THETA_TRUE, &mut [], &mut y).unwrap();
            let valid: Vec<bool> = (0..8).map(|o| (o + k) % 3 != 0).collect();
            for o in (0..8).filter(|&o| !valid[o]) {
                y[o] = f64::NAN;
            }
            e.push_masked(&[], &u, &y, Some(&valid)).unwrap();
        }
        e.set_prior(&[0.006, 0.0008, 0.004, 0.0011], 1e-3).unwrap();
        e.set_output_weights(&[1.0, 2.0, 0.5, 1.0, 1.0, 0.0, 3.0, 1.0])
            .unwrap();
        e.set_window(12).unwrap();
        estimate(&mut e, &THETA_GUESS)
    };
    assert_agree(
        &run(true),
        &run(false),
        1e-13,
        "masks, prior, weights, window",
    );
}

#[test]
fn an_element_key_in_theta_falls_back_to_the_records() {
    // Q7.k1 moved from u to θ: every record's maps now move with θ, so the plant declines the
    // batch and the estimator steps record by record: the same bits with batching on and off.
    let mut config = ipf_config();
    config["inputs"] = serde_json::json!(["Q1.k1", "Q2.k1", "Q3.k1", "Q4.k1", "Q5.k1", "Q6.k1"]);
    config["parameters"] = serde_json::json!([
        "beam.sigma_x",
        "beam.sigma_px",
        "beam.sigma_y",
        "beam.sigma_py",
        "Q7.k1"
    ]);
    let mut plant = BeamlinePlant::from_config(&config).unwrap();
    let theta: Vec<f64> = THETA_GUESS.iter().copied().chain([1.4]).collect();
    let u = &inputs()[0][..6];
    assert!(!plant.batch_prepare(&[&[]], &[u], &theta).unwrap());
    let start: Vec<f64> = theta.clone();
    let on = estimate(
        &mut paper_estimator(plant.clone(), EstimatorSolver::Adam, true, &start),
        &start,
    );
    let off = estimate(
        &mut paper_estimator(plant, EstimatorSolver::Adam, false, &start),
        &start,
    );
    assert_agree(&on, &off, 0.0, "θ with an element key");
    // A beam key as an input (the incoming beam then differs per record): declined too.
    let mut config = ipf_config();
    config["inputs"] = serde_json::json!(["Q1.k1", "beam.sigma_x"]);
    config["parameters"] = serde_json::json!(["beam.sigma_y"]);
    let mut plant = BeamlinePlant::from_config(&config).unwrap();
    assert!(!plant
        .batch_prepare(&[&[]], &[&[2.9, 0.005]], &[0.004])
        .unwrap());
    // Record linearisations off: declined (their promise is that every call propagates).
    let mut plant = ipf();
    plant.set_record_linearisation(false);
    assert!(!plant
        .batch_prepare(&[&[]], &[&inputs()[0]], &THETA_GUESS)
        .unwrap());
}
