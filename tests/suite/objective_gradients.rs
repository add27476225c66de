//! Every objective term's gradient (w.r.t. the plant outputs and the plan) is exact.

use crate::common;

use common::{add_scaled, dot, rel_err, Rng};
use diffmpc::control::objective::{CustomTerm, Objective};
use diffmpc::Result;

const NY: usize = 4;
const NU: usize = 3;
const N: usize = 5;
const SCALES: [f64; NY] = [1000.0, 1000.0, 2.0, 0.5];

fn objectives() -> Vec<(&'static str, String)> {
    vec![
        ("track", r#"{"terms":[{"type":"track","outputs":[1,3],"reference":[0.2,-0.1],"weight":1.5}]}"#.into()),
        ("terminal", r#"{"terms":[{"type":"terminal","outputs":[0,2],"reference":0.3}]}"#.into()),
        ("smooth", r#"{"terms":[{"type":"smooth","weight":0.7}]}"#.into()),
        // Bounds inside the sampled range so some hinges are active and some are not.
        ("soft_upper", r#"{"terms":[{"type":"soft_upper","outputs":"all","bound":0.1,"weight":2.0}]}"#.into()),
        ("soft_lower", r#"{"terms":[{"type":"soft_lower","outputs":[0,1,2],"bound":[0.0,0.1,-0.2]}]}"#.into()),
        ("ratio", r#"{"terms":[{"type":"ratio","num":0,"den":3,"maximize":true}]}"#.into()),
        (
            "combined, scaled",
            // References and bounds in plant units: scaled, they are 0.1 and 0.2 on every output.
            r#"{"output_scale":[1000,1000,2,0.5],"terms":[{"type":"track","outputs":[3],"reference":[0.2]},
               {"type":"smooth","weight":1e-2},{"type":"soft_upper","outputs":"all","bound":[0.2e-3,0.2e-3,0.1,0.4]}]}"#
                .into(),
        ),
    ]
}

/// Outputs kept away from the hinge kinks (|y − bound| > 0.01) and from a zero denominator.
fn sample(rng: &mut Rng) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let mut y = rng.vector(N * NY, -0.5, 0.5);
    for (i, v) in y.iter_mut().enumerate() {
        for b in [0.1, 0.0, -0.2, 0.2, 0.1e-3, 0.2e-3, 0.1 / 2.0, 0.4] {
            if (*v - b).abs() < 0.01 {
                *v += 0.03;
            }
        }
        if i % NY == 3 {
            *v = 1.0 + v.abs();
        }
    }
    (y, rng.vector(N * NU, -1.0, 1.0), rng.vector(NU, -1.0, 1.0))
}

fn loss(obj: &mut Objective, y: &[f64], u: &[f64], u_prev: &[f64]) -> f64 {
    let (mut yb, mut ub) = (vec![0.0; y.len()], vec![0.0; u.len()]);
    obj.evaluate(y, u, u_prev, &mut yb, &mut ub).unwrap().loss
}

#[test]
fn every_term_gradient_matches_central_differences() {
    let mut rng = Rng(5);
    for (name, json) in objectives() {
        let mut obj = Objective::from_json(&json, NY, NU).unwrap();
        let (mut y, u, u_prev) = sample(&mut rng);
        // In the scaled case the samples are scaled outputs; the plant speaks unscaled units.
        let scale = if name.contains("scaled") {
            SCALES
        } else {
            [1.0; NY]
        };
        for (i, v) in y.iter_mut().enumerate() {
            *v /= scale[i % NY];
        }
        let (mut yb, mut ub) = (vec![0.0; y.len()], vec![0.0; u.len()]);
        obj.evaluate(&y, &u, &u_prev, &mut yb, &mut ub).unwrap();
        for i in 0..y.len() {
            let h = 1e-6 / scale[i % NY];
            let (mut p, mut m) = (y.clone(), y.clone());
            p[i] += h;
            m[i] -= h;
            let fd =
                (loss(&mut obj, &p, &u, &u_prev) - loss(&mut obj, &m, &u, &u_prev)) / (2.0 * h);
            assert!(
                rel_err(fd, yb[i], 1e-4) < 1e-6,
                "{name}: y[{i}] fd {fd} grad {}",
                yb[i]
            );
        }
        for i in 0..u.len() {
            let (mut p, mut m) = (u.clone(), u.clone());
            p[i] += 1e-6;
            m[i] -= 1e-6;
            let fd = (loss(&mut obj, &y, &p, &u_prev) - loss(&mut obj, &y, &m, &u_prev)) / 2e-6;
            assert!(
                rel_err(fd, ub[i], 1e-4) < 1e-6,
                "{name}: u[{i}] fd {fd} grad {}",
                ub[i]
            );
        }
    }
}

#[test]
fn every_term_has_a_second_order_taylor_remainder() {
    let mut rng = Rng(6);
    for (name, json) in objectives() {
        let mut obj = Objective::from_json(&json, NY, NU).unwrap();
        let (mut y, u, u_prev) = sample(&mut rng);
        let scale = if name.contains("scaled") {
            SCALES
        } else {
            [1.0; NY]
        };
        for (i, v) in y.iter_mut().enumerate() {
            *v /= scale[i % NY];
        }
        let dy: Vec<f64> = (0..y.len())
            .map(|i| rng.uniform(-1.0, 1.0) / scale[i % NY])
            .collect();
        let du = rng.vector(u.len(), -1.0, 1.0);
        let (mut yb, mut ub) = (vec![0.0; y.len()], vec![0.0; u.len()]);
        let f0 = obj
            .evaluate(&y, &u, &u_prev, &mut yb, &mut ub)
            .unwrap()
            .loss;
        let slope = dot(&yb, &dy) + dot(&ub, &du);
        let r: Vec<f64> = (0..3)
            .map(|k| {
                let eps = 1e-3 / 2f64.powi(k);
                let f = loss(
                    &mut obj,
                    &add_scaled(&y, eps, &dy),
                    &add_scaled(&u, eps, &du),
                    &u_prev,
                );
                (f - f0 - eps * slope).abs()
            })
            .collect();
        for w in r.windows(2) {
            // Quadratic terms have a remainder that is exactly quadratic (ratio 4); the ratio term
            // is smooth. Round-off floor: skip pairs already at 1e-13 of f0.
            if w[1] > 1e-13 * f0.abs().max(1.0) {
                assert!((w[0] / w[1]).log2() > 1.8, "{name}: remainders {r:?}");
            }
        }
    }
}

struct Energy;

impl CustomTerm for Energy {
    /// Σ u² + Σ y³ (an arbitrary smooth user term).
    fn evaluate(
        &mut self,
        y: &[f64],
        u: &[f64],
        _n: usize,
        y_bar: &mut [f64],
        u_bar: &mut [f64],
    ) -> Result<f64> {
        for (b, v) in u_bar.iter_mut().zip(u) {
            *b = 2.0 * v;
        }
        for (b, v) in y_bar.iter_mut().zip(y) {
            *b = 3.0 * v * v;
        }
        Ok(u.iter().map(|v| v * v).sum::<f64>() + y.iter().map(|v| v * v * v).sum::<f64>())
    }
}

#[test]
fn custom_term_is_weighted_scaled_and_differentiated() {
    let json = r#"{"output_scale":2.0,"terms":[{"type":"smooth","weight":0.0}]}"#;
    let mut obj = Objective::from_json(json, NY, NU).unwrap();
    obj.add_custom(0.5, Box::new(Energy)).unwrap();
    let mut rng = Rng(8);
    let (y, u, u_prev) = sample(&mut rng);
    let (mut yb, mut ub) = (vec![0.0; y.len()], vec![0.0; u.len()]);
    let e = obj.evaluate(&y, &u, &u_prev, &mut yb, &mut ub).unwrap();
    let expected = 0.5
        * (u.iter().map(|v| v * v).sum::<f64>() + y.iter().map(|v| 8.0 * v * v * v).sum::<f64>());
    assert!(rel_err(e.loss, expected, 1e-12) < 1e-14);
    for i in 0..y.len() {
        // d/dy of 0.5 (2y)³ = 12 y².
        assert!(rel_err(yb[i], 12.0 * y[i] * y[i], 1e-12) < 1e-14);
    }
}

#[test]
fn objective_config_errors_name_the_key() {
    let cases = [
        (
            r#"{"terms":[{"type":"track","outputs":[9],"reference":0.1}]}"#,
            "objective.terms[0].outputs[0]",
        ),
        (
            r#"{"terms":[{"type":"trak"}]}"#,
            "unknown term type \"trak\"",
        ),
        (
            r#"{"terms":[{"type":"smooth","wieght":1}]}"#,
            "unknown key \"wieght\"",
        ),
        (
            r#"{"terms":[{"type":"track","outputs":[0,1],"reference":[1,2,3]}]}"#,
            "objective.terms[0].reference",
        ),
        (r#"{"terms":[]}"#, "objective.terms: is empty"),
        (
            r#"{"terms":[{"type":"smooth"}],"extra":1}"#,
            "unknown key \"extra\"",
        ),
        (
            r#"{"terms":[{"type":"ratio","num":0}]}"#,
            "objective.terms[0].den",
        ),
        (
            r#"{"terms":[{"type":"smooth","weight":-1}]}"#,
            "objective.terms[0].weight",
        ),
        (r#"{"terms": [ "#, "malformed JSON"),
    ];
    for (json, needle) in cases {
        let err = Objective::from_json(json, NY, NU)
            .err()
            .expect(json)
            .to_string();
        assert!(err.contains(needle), "{json}: {err}");
        assert!(err.starts_with("bad config"), "{err}");
    }
}

/// SPEC §2: `reference` and `bound` are in the plant's output units whatever `output_scale` is;
/// the scale only conditions the loss (every term's value is multiplied by s²), so the optimum
/// (the set point, the limit) does not move.
#[test]
fn output_scale_conditions_the_loss_but_never_moves_the_reference_or_bound() {
    let terms = r#"[{"type":"track","outputs":[0,1],"reference":[0.01,0.012]},
        {"type":"terminal","outputs":[2],"reference":0.011},
        {"type":"soft_upper","outputs":"all","bound":0.014},
        {"type":"soft_lower","outputs":[3],"bound":0.009}]"#;
    let plain = format!(r#"{{"terms":{terms}}}"#);
    let in_mm = format!(r#"{{"output_scale":1000,"terms":{terms}}}"#);
    let mut plain = Objective::from_json(&plain, NY, NU).unwrap();
    let mut in_mm = Objective::from_json(&in_mm, NY, NU).unwrap();
    let mut rng = Rng(11);
    let u = rng.vector(N * NU, -1.0, 1.0);
    let u_prev = rng.vector(NU, -1.0, 1.0);
    // Outputs around 10-14 mm, in metres, so every hinge is active somewhere and idle elsewhere.
    let y = rng.vector(N * NY, 0.008, 0.016);
    let (mut yb, mut ub) = (vec![0.0; y.len()], vec![0.0; u.len()]);
    let a = plain.evaluate(&y, &u, &u_prev, &mut yb, &mut ub).unwrap();
    let (mut yb_mm, mut ub_mm) = (vec![0.0; y.len()], vec![0.0; u.len()]);
    let b = in_mm
        .evaluate(&y, &u, &u_prev, &mut yb_mm, &mut ub_mm)
        .unwrap();
    assert!(a.loss > 0.0);
    // s² = 1e6 exactly; the scaled references differ from 1000·r by at most an ulp.
    assert!(
        rel_err(b.loss, 1e6 * a.loss, 0.0) < 1e-12,
        "{} vs {}",
        b.loss,
        a.loss
    );
    for (g, g_mm) in yb.iter().zip(&yb_mm) {
        assert!(
            (g_mm - 1e6 * g).abs() <= 1e-9 * (1.0 + g_mm.abs()),
            "{g_mm} vs {g}"
        );
    }
    // At the reference, with every output inside its band, the scaled loss is zero too.
    let mut at_reference = vec![0.0; N * NY];
    for k in 0..N {
        at_reference[k * NY..(k + 1) * NY].copy_from_slice(&[0.01, 0.012, 0.011, 0.0095]);
    }
    let json = r#"{"output_scale":1000,"terms":[{"type":"track","outputs":[0,1],"reference":[0.01,0.012]},
        {"type":"soft_upper","outputs":"all","bound":0.014}]}"#;
    let mut obj = Objective::from_json(json, NY, NU).unwrap();
    let e = obj
        .evaluate(&at_reference, &u, &u_prev, &mut yb, &mut ub)
        .unwrap();
    assert!(e.loss.abs() < 1e-20, "loss at the reference {}", e.loss);
}
