//! Missing measurements in the parameter estimator (issues 10 and 17): a masked output
//! contributes nothing, so records with masked outputs give the estimate of the same records
//! without those outputs; what a masked reading holds (NaN included) does not matter; a NaN in
//! a valid reading is still an error.

use crate::common;

use common::Rng;
use diffmpc::control::estimation::{Estimator, EstimatorOptions, EstimatorSolver};
use diffmpc::plants::plant_from_json;
use diffmpc::Error;

/// Three outputs; the third row of C and D is what the reduced plant drops.
const FULL: &str = r#"{"kind": "linear",
    "A": [[0.9, 0.2, 0.0], [-0.1, 0.8, 0.1], [0.0, 0.1, 0.7]],
    "B": [[0.0, 0.1], [0.5, 0.0], [0.1, 0.3]],
    "C": [[1.0, 0.3, 0.0], [0.0, 0.5, 1.0], [0.4, 0.0, -0.6]],
    "D": [[0.0, 0.1], [0.2, 0.0], [0.3, 0.1]],
    "x0": [0.0, 0.0, 0.0], "parameters": ["C.0.1", "D.1.0"]}"#;

const REDUCED: &str = r#"{"kind": "linear",
    "A": [[0.9, 0.2, 0.0], [-0.1, 0.8, 0.1], [0.0, 0.1, 0.7]],
    "B": [[0.0, 0.1], [0.5, 0.0], [0.1, 0.3]],
    "C": [[1.0, 0.3, 0.0], [0.0, 0.5, 1.0]],
    "D": [[0.0, 0.1], [0.2, 0.0]],
    "x0": [0.0, 0.0, 0.0], "parameters": ["C.0.1", "D.1.0"]}"#;

const THETA_TRUE: [f64; 2] = [0.45, 0.35];

/// Records (x_start, u, y) of the full plant at θ_true with 1e-3 noise.
fn records(n: usize) -> Vec<(Vec<f64>, Vec<f64>, Vec<f64>)> {
    let mut plant = plant_from_json(FULL).unwrap();
    let mut rng = Rng(5);
    (0..n)
        .map(|_| {
            let x = rng.vector(3, -1.0, 1.0);
            let u = rng.vector(2, -1.0, 1.0);
            let (mut x_next, mut y) = (vec![0.0; 3], vec![0.0; 3]);
            plant
                .step(&x, &u, &THETA_TRUE, &mut x_next, &mut y)
                .unwrap();
            for v in y.iter_mut() {
                *v += 1e-3 * rng.gaussian();
            }
            (x, u, y)
        })
        .collect()
}

fn estimator(config: &str, solver: EstimatorSolver) -> Estimator {
    let mut e = Estimator::new(
        plant_from_json(config).unwrap(),
        EstimatorOptions {
            solver,
            max_iterations: 40,
            learning_rate: 1e-2,
            ..EstimatorOptions::default()
        },
    )
    .unwrap();
    e.set_prior(&[0.3, 0.2], 1e-4).unwrap();
    e
}

fn estimate(e: &mut Estimator) -> Vec<f64> {
    let mut theta = vec![0.3, 0.2];
    e.estimate(&mut theta).unwrap();
    theta
}

#[test]
fn masked_outputs_give_the_estimate_of_the_records_without_them() {
    // Every record's third output masked (a retracted screen) is the reduced plant's problem:
    // the same residuals plus exact zero rows, so only rounding separates the two (1e-12).
    for solver in [
        EstimatorSolver::LevenbergMarquardt,
        EstimatorSolver::Adam,
        EstimatorSolver::GradientDescent,
    ] {
        let mut masked = estimator(FULL, solver);
        let mut reduced = estimator(REDUCED, solver);
        for (x, u, y) in records(8) {
            let mut hidden = y.clone();
            hidden[2] = f64::NAN;
            masked
                .push_masked(&x, &u, &hidden, Some(&[true, true, false]))
                .unwrap();
            reduced.push(&x, &u, &y[..2]).unwrap();
        }
        let (a, b) = (estimate(&mut masked), estimate(&mut reduced));
        for i in 0..2 {
            assert!(
                (a[i] - b[i]).abs() <= 1e-12 * b[i].abs().max(1.0),
                "{solver:?}: θ[{i}] {} (masked) vs {} (without the outputs)",
                a[i],
                b[i]
            );
        }
        assert!(
            (masked.loss(&a).unwrap() - reduced.loss(&b).unwrap()).abs() <= 1e-12,
            "{solver:?}: the masked outputs changed the loss"
        );
    }
}

#[test]
fn a_fully_masked_record_is_a_record_that_was_never_pushed() {
    let data = records(6);
    let mut with = estimator(FULL, EstimatorSolver::LevenbergMarquardt);
    let mut without = estimator(FULL, EstimatorSolver::LevenbergMarquardt);
    for (k, (x, u, y)) in data.iter().enumerate() {
        if k == 2 {
            with.push_masked(x, u, &[9.0; 3], Some(&[false; 3]))
                .unwrap();
        } else {
            with.push(x, u, y).unwrap();
            without.push(x, u, y).unwrap();
        }
    }
    let (a, b) = (estimate(&mut with), estimate(&mut without));
    for i in 0..2 {
        assert!((a[i] - b[i]).abs() <= 1e-12, "θ[{i}] {} vs {}", a[i], b[i]);
    }
}

#[test]
fn what_a_masked_reading_holds_does_not_matter_bit_for_bit() {
    let data = records(5);
    let run = |fill: f64| {
        let mut e = estimator(FULL, EstimatorSolver::LevenbergMarquardt);
        for (k, (x, u, y)) in data.iter().enumerate() {
            let mut y = y.clone();
            let mask = [true, k % 2 == 0, true];
            if !mask[1] {
                y[1] = fill;
            }
            e.push_masked(x, u, &y, Some(&mask)).unwrap();
        }
        let theta = estimate(&mut e);
        let se = e.standard_errors(&theta).unwrap();
        (theta, se, e.loss_history().to_vec())
    };
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    let (a, b) = (run(f64::NAN), run(-1e300));
    assert_eq!(bits(&a.0), bits(&b.0));
    assert_eq!(bits(&a.1), bits(&b.1));
    assert_eq!(bits(&a.2), bits(&b.2));
}

#[test]
fn a_nan_in_a_valid_reading_and_a_wrong_mask_are_errors() {
    let mut e = estimator(FULL, EstimatorSolver::LevenbergMarquardt);
    let (x, u) = ([0.1, 0.2, 0.3], [0.0, 1.0]);
    let err = e
        .push_masked(&x, &u, &[0.0, f64::NAN, 0.0], Some(&[true, true, false]))
        .unwrap_err();
    assert!(
        matches!(&err, Error::NonFinite(m) if m.contains("y[1]")),
        "{err}"
    );
    let err = e.push(&x, &u, &[0.0, 0.0, f64::NAN]).unwrap_err();
    assert!(matches!(err, Error::NonFinite(_)), "{err}");
    let err = e
        .push_masked(&x, &u, &[0.0; 3], Some(&[true, false]))
        .unwrap_err();
    assert!(
        matches!(&err, Error::LengthMismatch(m) if m.contains("mask")),
        "{err}"
    );
    assert_eq!(e.len(), 0, "a refused record must not be stored");
}
