//! The beamline plant against Cheetah 0.8.4 (`tests/data/ipf/cheetah_reference.json`: six
//! (u, θ) cases of the IPF lattice with sizes, autograd Jacobians and beam moments, plus every
//! element's 7×7 map at u_initial). The tolerances are the acceptance bounds; the measured
//! errors sit well below them (float64 rounding of two different evaluation orders).

use diffmpc::beam::{BeamlinePlant, Lattice, Map7};
use diffmpc::core::config::parse_json;
use diffmpc::Plant;
use serde_json::Value;

/// Reads a JSON file named relative to the repository root (cargo runs tests from anywhere).
fn read(path: &str) -> Value {
    let path = format!("{}/{path}", env!("CARGO_MANIFEST_DIR"));
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
    parse_json(&text).unwrap()
}

fn reference() -> Value {
    read("tests/data/ipf/cheetah_reference.json")
}

fn plant_config() -> Value {
    read("data/ipf/plant.json")
}

fn vector(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

fn matrix(v: &Value) -> Vec<Vec<f64>> {
    v.as_array().unwrap().iter().map(vector).collect()
}

fn cases() -> Vec<Value> {
    reference()["cases"].as_array().unwrap().clone()
}

#[test]
fn every_element_map_matches_cheetah_to_1e_14() {
    let reference = reference();
    let mut lattice = Lattice::from_config(&plant_config()).unwrap();
    let u_initial = vector(&read("data/ipf/experiment.json")["u_initial"]);
    lattice.load(&u_initial, &[0.005, 0.001, 0.0045, 0.0009]);
    let maps = reference["element_maps_at_u_initial"].as_array().unwrap();
    assert_eq!(maps.len(), lattice.elements.len());
    let mut worst: f64 = 0.0;
    for entry in maps {
        let name = entry["name"].as_str().unwrap();
        let index = lattice.element_index(name).unwrap();
        let ours = lattice.elements[index].element.optics().map(&lattice.rel);
        let theirs = matrix(&entry["R"]);
        for i in 0..7 {
            for j in 0..7 {
                let err = (ours[(i, j)] - theirs[i][j]).abs();
                worst = worst.max(err);
                assert!(
                    err <= 1e-14,
                    "{name} R[{i}][{j}]: ours {} Cheetah {} (|Δ| = {err:e})",
                    ours[(i, j)],
                    theirs[i][j]
                );
            }
        }
    }
    eprintln!("worst element-map error vs Cheetah: {worst:e}");
}

#[test]
fn the_eight_sizes_match_cheetah_to_1e_12_relative_in_all_six_cases() {
    let mut plant = BeamlinePlant::from_config(&plant_config()).unwrap();
    let mut worst: f64 = 0.0;
    for case in cases() {
        let u = vector(&case["u"]);
        let theta = vector(&case["theta"]);
        let expected = vector(&case["y"]);
        let mut y = vec![0.0; 8];
        plant.step(&[], &u, &theta, &mut [], &mut y).unwrap();
        for (k, (a, b)) in y.iter().zip(&expected).enumerate() {
            let rel = (a - b).abs() / b.abs();
            worst = worst.max(rel);
            assert!(
                rel <= 1e-12,
                "{} y[{k}]: {a} vs {b} (rel {rel:e})",
                case["label"]
            );
        }
    }
    eprintln!("worst size error vs Cheetah: {worst:e} relative");
}

/// |ours − theirs| ≤ 1e-9 |theirs| entry by entry (exact where Cheetah's entry is 0).
fn assert_jacobian(label: &str, what: &str, ours: &[f64], theirs: &[Vec<f64>], worst: &mut f64) {
    let cols = theirs[0].len();
    for (i, row) in theirs.iter().enumerate() {
        for (j, &t) in row.iter().enumerate() {
            let o = ours[i * cols + j];
            // Structural zeros (a downstream magnet cannot move an upstream size) must be exact.
            let rel = if t == 0.0 {
                (o != 0.0) as u8 as f64
            } else {
                (o - t).abs() / t.abs()
            };
            *worst = worst.max(rel);
            assert!(
                rel <= 1e-9,
                "{label} {what}[{i}][{j}]: ours {o} Cheetah {t} (rel {rel:e})"
            );
        }
    }
}

#[test]
fn jacobians_from_reverse_mode_match_cheetah_autograd_to_1e_9() {
    let mut plant = BeamlinePlant::from_config(&plant_config()).unwrap();
    let mut worst: f64 = 0.0;
    for case in cases() {
        let label = case["label"].as_str().unwrap().to_string();
        let u = vector(&case["u"]);
        let theta = vector(&case["theta"]);
        let mut j_u = vec![0.0; 8 * 7];
        let mut j_theta = vec![0.0; 8 * 4];
        plant.jacobian(&u, &theta, &mut j_u, &mut j_theta).unwrap();
        assert_jacobian(&label, "J_u", &j_u, &matrix(&case["J_u"]), &mut worst);
        assert_jacobian(
            &label,
            "J_theta",
            &j_theta,
            &matrix(&case["J_theta"]),
            &mut worst,
        );
        // The same rows through the Plant trait's VJP.
        for i in 0..8 {
            let mut y_bar = vec![0.0; 8];
            y_bar[i] = 1.0;
            let (mut u_bar, mut theta_bar) = (vec![0.0; 7], vec![0.0; 4]);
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
            assert_eq!(&u_bar[..], &j_u[i * 7..(i + 1) * 7]);
            assert_eq!(&theta_bar[..], &j_theta[i * 4..(i + 1) * 4]);
        }
    }
    eprintln!("worst Jacobian error vs Cheetah (reverse mode): {worst:e} relative");
}

#[test]
fn jacobians_from_forward_mode_match_cheetah_autograd_to_1e_9() {
    let mut plant = BeamlinePlant::from_config(&plant_config()).unwrap();
    let mut worst: f64 = 0.0;
    for case in cases() {
        let label = case["label"].as_str().unwrap().to_string();
        let u = vector(&case["u"]);
        let theta = vector(&case["theta"]);
        let mut j_u = vec![0.0; 8 * 7];
        let mut j_theta = vec![0.0; 8 * 4];
        for col in 0..11 {
            let mut u_dot = vec![0.0; 7];
            let mut theta_dot = vec![0.0; 4];
            if col < 7 {
                u_dot[col] = 1.0;
            } else {
                theta_dot[col - 7] = 1.0;
            }
            let mut y_dot = vec![0.0; 8];
            plant
                .step_jvp(
                    &[],
                    &u,
                    &theta,
                    &[],
                    &u_dot,
                    &theta_dot,
                    &mut [],
                    &mut y_dot,
                )
                .unwrap();
            for i in 0..8 {
                if col < 7 {
                    j_u[i * 7 + col] = y_dot[i];
                } else {
                    j_theta[i * 4 + col - 7] = y_dot[i];
                }
            }
        }
        assert_jacobian(&label, "J_u", &j_u, &matrix(&case["J_u"]), &mut worst);
        assert_jacobian(
            &label,
            "J_theta",
            &j_theta,
            &matrix(&case["J_theta"]),
            &mut worst,
        );
    }
    eprintln!("worst Jacobian error vs Cheetah (forward mode): {worst:e} relative");
}

#[test]
fn full_beam_moments_at_the_diagnostics_match_cheetah() {
    // The reference path (element by element, full 7×7) against Cheetah's mu and cov, including
    // the τ and p rows the fast plant does not carry. Bound: 1e-12 of the matrix's largest entry.
    let mut lattice = Lattice::from_config(&plant_config()).unwrap();
    for case in cases() {
        lattice.load(&vector(&case["u"]), &vector(&case["theta"]));
        let tracked = lattice.track().unwrap();
        for (name, moments) in case["moments"].as_object().unwrap() {
            let (mu, cov) = &tracked[lattice.element_index(name).unwrap()];
            let expected_cov = matrix(&moments["cov"]);
            let expected_mu = vector(&moments["mu"]);
            let scale = expected_cov
                .iter()
                .flatten()
                .fold(0.0f64, |m, v| m.max(v.abs()));
            for i in 0..7 {
                assert!((mu[i] - expected_mu[i]).abs() <= 1e-15, "{name} mu[{i}]");
                for j in 0..7 {
                    let err = (cov[(i, j)] - expected_cov[i][j]).abs();
                    assert!(
                        err <= 1e-12 * scale,
                        "{} {name} cov[{i}][{j}]: {} vs {} ",
                        case["label"],
                        cov[(i, j)],
                        expected_cov[i][j]
                    );
                }
            }
        }
    }
}

/// `data/ipf/plant.json` is the one copy of the lattice: embedded by `include_str!` and read here
/// from disk, the two must build the same plant.
#[test]
fn the_embedded_ipf_default_is_the_lattice_file() {
    let mut embedded = diffmpc::plants::default_plant("ipf").unwrap();
    let mut from_file = BeamlinePlant::from_config(&plant_config()).unwrap();
    let (u, theta) = (embedded.nominal_input(), embedded.nominal_theta());
    assert_eq!(u, vec![2.8, -2.0, 2.0, -1.7, 2.4, -2.1, 1.5]);
    assert_eq!(theta, vec![0.005, 0.001, 0.0045, 0.0009]);
    let (mut a, mut b) = (vec![0.0; 8], vec![0.0; 8]);
    embedded.step(&[], &u, &theta, &mut [], &mut a).unwrap();
    from_file.step(&[], &u, &theta, &mut [], &mut b).unwrap();
    assert_eq!(a, b);
    assert_eq!(embedded.kind(), "beamline");
    let _ = Map7::identity();
}
