//! Operators move set points, limits and weights while the controller runs: the run-time setters
//! of the objective give exactly the objective that a JSON with those values would have built.

use crate::common;

use common::{rel_err, Rng};
use diffmpc::control::objective::Objective;
use diffmpc::Error;

const NY: usize = 3;
const NU: usize = 2;
const N: usize = 4;

fn evaluate(
    obj: &mut Objective,
    y: &[f64],
    u: &[f64],
    u_prev: &[f64],
) -> (f64, Vec<f64>, Vec<f64>) {
    let (mut yb, mut ub) = (vec![0.0; y.len()], vec![0.0; u.len()]);
    let e = obj.evaluate(y, u, u_prev, &mut yb, &mut ub).unwrap();
    (e.loss, yb, ub)
}

fn sample(seed: u64) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let mut rng = Rng(seed);
    (
        rng.vector(N * NY, 0.005, 0.02),
        rng.vector(N * NU, -1.0, 1.0),
        rng.vector(NU, -1.0, 1.0),
    )
}

fn objective(reference: &str, bound: &str, weight: f64) -> Objective {
    let json = format!(
        r#"{{"output_scale": [1000, 1000, 2], "terms": [
            {{"type": "track", "outputs": [0, 2], "reference": {reference}, "weight": {weight}}},
            {{"type": "smooth", "weight": 1e-3}},
            {{"type": "soft_upper", "outputs": [0, 1], "bound": {bound}}},
            {{"type": "hard_lower", "outputs": [1], "bound": 0.004}},
            {{"type": "terminal", "outputs": [1], "reference": 0.011}}]}}"#
    );
    Objective::from_json(&json, NY, NU).unwrap()
}

#[test]
fn set_reference_gives_the_objective_the_json_would_have_built() {
    let (y, u, u_prev) = sample(3);
    let mut moved = objective("[0.01, 0.012]", "0.014", 1.0);
    moved.set_reference(0, &[0.0105, 0.0093], N).unwrap();
    let mut built = objective("[0.0105, 0.0093]", "0.014", 1.0);
    assert_eq!(
        evaluate(&mut moved, &y, &u, &u_prev),
        evaluate(&mut built, &y, &u, &u_prev)
    );
}

#[test]
fn a_constant_trajectory_equals_the_constant_reference_bit_for_bit() {
    let (y, u, u_prev) = sample(4);
    let mut constant = objective("[0.01, 0.012]", "0.014", 1.0);
    let mut trajectory = objective("[0.01, 0.012]", "0.014", 1.0);
    let rows: Vec<f64> = (0..N).flat_map(|_| [0.01, 0.012]).collect();
    trajectory.set_reference(0, &rows, N).unwrap();
    assert_eq!(
        evaluate(&mut constant, &y, &u, &u_prev),
        evaluate(&mut trajectory, &y, &u, &u_prev)
    );
}

/// Eq. (4) with r_{t+k}: the track term is (1/N) Σ_k ‖s·y_k − s·r_k‖² and its gradient is exact.
#[test]
fn a_reference_trajectory_is_tracked_stage_by_stage() {
    let (y, u, u_prev) = sample(5);
    let json = r#"{"output_scale": [1000, 1000, 2], "terms": [
        {"type": "track", "outputs": [0, 2], "reference": [0.0, 0.0]}]}"#;
    let mut obj = Objective::from_json(json, NY, NU).unwrap();
    let mut rng = Rng(6);
    let rows = rng.vector(N * 2, 0.008, 0.012);
    obj.set_reference(0, &rows, N).unwrap();
    let (loss, yb, _) = evaluate(&mut obj, &y, &u, &u_prev);
    let scale = [1000.0, 1000.0, 2.0];
    let mut expected = 0.0;
    for k in 0..N {
        for (j, &o) in [0usize, 2].iter().enumerate() {
            let e = scale[o] * y[k * NY + o] - scale[o] * rows[k * 2 + j];
            expected += e * e / N as f64;
        }
    }
    assert!(
        rel_err(loss, expected, 1e-30) < 1e-14,
        "{loss} vs {expected}"
    );
    for i in 0..y.len() {
        // The loss is quadratic in y, so central differences are exact but for round-off: a
        // large step keeps that (≈ 1e-16 · J / h) far below the tolerance.
        let h = 1e-5;
        let (mut p, mut m) = (y.clone(), y.clone());
        p[i] += h;
        m[i] -= h;
        let fd = (evaluate(&mut obj, &p, &u, &u_prev).0 - evaluate(&mut obj, &m, &u, &u_prev).0)
            / (2.0 * h);
        assert!(
            rel_err(fd, yb[i], 1e-3) < 1e-6,
            "y[{i}]: fd {fd} vs {}",
            yb[i]
        );
    }
}

#[test]
fn set_bound_and_set_term_weight_give_the_json_objective() {
    let (y, u, u_prev) = sample(7);
    let mut moved = objective("[0.01, 0.012]", "0.014", 1.0);
    moved.set_bound(2, &[0.009, 0.013]).unwrap();
    moved.set_term_weight(0, 2.5).unwrap();
    let mut built = objective("[0.01, 0.012]", "[0.009, 0.013]", 2.5);
    assert_eq!(
        evaluate(&mut moved, &y, &u, &u_prev),
        evaluate(&mut built, &y, &u, &u_prev)
    );
    // The hard constraint's bound moves too (its value g = s·(b − y) changes by s·Δb).
    let mut hard = objective("[0.01, 0.012]", "0.014", 1.0);
    hard.set_bound(3, &[0.005]).unwrap();
    let (mut yb, mut ub) = (vec![0.0; y.len()], vec![0.0; u.len()]);
    let before = built.evaluate(&y, &u, &u_prev, &mut yb, &mut ub).unwrap();
    let after = hard.evaluate(&y, &u, &u_prev, &mut yb, &mut ub).unwrap();
    for (a, b) in after
        .constraint_values
        .iter()
        .zip(&before.constraint_values)
    {
        assert!((a - b - 1000.0 * 0.001).abs() < 1e-12, "{a} vs {b}");
    }
}

#[test]
fn run_time_changes_are_checked_and_leave_the_objective_unchanged_on_error() {
    let (y, u, u_prev) = sample(8);
    let mut obj = objective("[0.01, 0.012]", "0.014", 1.0);
    let before = evaluate(&mut obj, &y, &u, &u_prev);
    assert_eq!(obj.term_count(), 5);
    let cases: Vec<(Result<(), Error>, &str)> = vec![
        (obj.set_reference(5, &[0.01], N), "term 5 does not exist"),
        (obj.set_reference(1, &[0.01], N), "not a track or terminal"),
        (obj.set_reference(3, &[0.01], N), "hard constraint"),
        (
            obj.set_reference(0, &[0.01, 0.01, 0.01], N),
            "expected 2 (one per output) or 8",
        ),
        (obj.set_reference(0, &[f64::NAN, 0.01], N), "not finite"),
        (obj.set_reference(0, &[1e306, 0.01], N), "not finite"),
        (
            obj.set_bound(0, &[0.01, 0.01]),
            "not a soft or hard output bound",
        ),
        (obj.set_bound(2, &[0.01]), "expected 2"),
        (obj.set_term_weight(3, 1.0), "takes no weight"),
        (obj.set_term_weight(0, -1.0), "finite and ≥ 0"),
        (obj.set_term_weight(0, f64::INFINITY), "finite and ≥ 0"),
    ];
    for (result, needle) in cases {
        let message = result.expect_err(needle).to_string();
        assert!(message.contains(needle), "{message} (expected {needle:?})");
    }
    assert_eq!(evaluate(&mut obj, &y, &u, &u_prev), before);
}

#[test]
fn a_trajectory_set_for_another_horizon_is_an_error_at_evaluation() {
    let (y, u, u_prev) = sample(9);
    let mut obj = objective("[0.01, 0.012]", "0.014", 1.0);
    obj.set_reference(0, &[0.01; 2 * (N + 1)], N + 1).unwrap();
    let (mut yb, mut ub) = (vec![0.0; y.len()], vec![0.0; u.len()]);
    let err = obj.evaluate(&y, &u, &u_prev, &mut yb, &mut ub).unwrap_err();
    assert!(err.to_string().contains("trajectory of 5 stages"), "{err}");
}

fn constrained(constraints: &str) -> Objective {
    let json = format!(
        r#"{{"output_scale": [1000, 1000, 2], "terms": [
            {{"type": "track", "outputs": [0, 2], "reference": [0.01, 0.012]}},
            {{"type": "smooth", "weight": 1e-3}}],
            "constraints": [{constraints}]}}"#
    );
    Objective::from_json(&json, NY, NU).unwrap()
}

fn evaluate_constrained(obj: &mut Objective, seed: u64) -> (f64, Vec<f64>, Vec<f64>, Vec<f64>) {
    let (y, u, u_prev) = sample(seed);
    // Multipliers and a penalty that make every augmented-Lagrangian term count.
    let m = obj.constraint_count(N);
    let multipliers: Vec<f64> = (0..m).map(|i| 0.1 + 0.05 * i as f64).collect();
    obj.set_augmented_lagrangian(&multipliers, 30.0);
    let (mut yb, mut ub) = (vec![0.0; y.len()], vec![0.0; u.len()]);
    let e = obj.evaluate(&y, &u, &u_prev, &mut yb, &mut ub).unwrap();
    (e.loss, yb, ub, e.constraint_values)
}

#[test]
fn set_linear_constraint_bounds_gives_the_json_objective() {
    // Two constraints; the second's bounds move, one side at a time and both.
    let first = r#"{"a_y": [1, 0, -0.5], "a_u": [0.2, 0], "upper": 0.02}"#;
    let second = |bounds: &str| {
        format!(r#"{first}, {{"a_y": [0, 3, 0], "a_u": [1, -1], {bounds}, "steps": [0, 2]}}"#)
    };
    let mut moved = constrained(&second(r#""lower": -0.5, "upper": 0.5"#));
    for (lower, upper, json) in [
        (-0.2, 0.3, r#""lower": -0.2, "upper": 0.3"#),
        (f64::NEG_INFINITY, 0.1, r#""upper": 0.1"#),
        (-0.4, f64::INFINITY, r#""lower": -0.4"#),
        (0.05, 0.05, r#""lower": 0.05, "upper": 0.05"#),
    ] {
        moved.set_linear_constraint_bounds(1, lower, upper).unwrap();
        assert_eq!(moved.linear_constraint_bounds(1), Some((lower, upper)));
        let mut built = constrained(&second(json));
        assert_eq!(moved.constraint_count(N), built.constraint_count(N));
        assert_eq!(
            evaluate_constrained(&mut moved, 9),
            evaluate_constrained(&mut built, 9),
            "{json}"
        );
    }
    // Both sides absent: the constraint is off, as if it were not there.
    moved
        .set_linear_constraint_bounds(1, f64::NEG_INFINITY, f64::INFINITY)
        .unwrap();
    let mut without = constrained(first);
    assert_eq!(moved.constraint_count(N), without.constraint_count(N));
    assert_eq!(
        evaluate_constrained(&mut moved, 10),
        evaluate_constrained(&mut without, 10)
    );
}

#[test]
fn linear_constraint_bounds_are_checked_and_an_error_changes_nothing() {
    let mut obj = constrained(r#"{"a_u": [1, 1], "lower": -1, "upper": 1}"#);
    let cases = [
        (obj.set_linear_constraint_bounds(0, f64::NAN, 1.0), "NaN"),
        (obj.set_linear_constraint_bounds(0, 0.0, f64::NAN), "NaN"),
        (obj.set_linear_constraint_bounds(0, 2.0, 1.0), "above upper"),
        (
            obj.set_linear_constraint_bounds(0, f64::INFINITY, f64::INFINITY),
            "no value satisfies",
        ),
        (
            obj.set_linear_constraint_bounds(0, f64::NEG_INFINITY, f64::NEG_INFINITY),
            "no value satisfies",
        ),
        (
            obj.set_linear_constraint_bounds(1, 0.0, 1.0),
            "does not exist",
        ),
    ];
    for (result, needle) in cases {
        let message = result.unwrap_err().to_string();
        assert!(message.contains(needle), "{message} lacks {needle}");
    }
    assert!(matches!(
        obj.set_linear_constraint_bounds(0, f64::NAN, 1.0),
        Err(Error::NonFinite(_))
    ));
    assert_eq!(obj.linear_constraint_bounds(0), Some((-1.0, 1.0)));
}
