//! Exact derivatives of the beamline plant, at random lattices with every element type, tilts,
//! misalignments, correlated beams with offsets, and several species and energies:
//!
//! - each element's dR/d(key) against central differences of its map, for every key;
//! - the plant's VJP and JVP against central differences, for every element and beam key;
//! - the Taylor remainder of the first-order expansion shrinks at second order;
//! - the VJP/JVP dot-product identity ⟨ȳ, J v⟩ = ⟨Jᵀ ȳ, v⟩;
//! - the fast plant (decoupled or coupled planes, merged fixed stages) against the plain
//!   element-by-element 7×7 propagation.

use std::collections::BTreeSet;

use diffmpc::beam::element::{Element, Key};
use diffmpc::beam::{BeamlinePlant, Lattice};
use diffmpc::Plant;

use crate::support::beam_jacobian;
use beam_jacobian::{check_against_central_differences, eval, max_abs};
use serde_json::{json, Value};

/// A small deterministic generator (SplitMix64), so failures reproduce.
struct Rng(u64);

impl Rng {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
    fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }
    fn signed(&mut self, lo: f64, hi: f64) -> f64 {
        let v = self.range(lo, hi);
        if self.uniform() < 0.5 {
            -v
        } else {
            v
        }
    }
    fn chance(&mut self, p: f64) -> bool {
        self.uniform() < p
    }
}

const QUANTITIES: [&str; 10] = [
    "sigma_x", "sigma_px", "sigma_y", "sigma_py", "mu_x", "mu_px", "mu_y", "mu_py", "cov_x_px",
    "cov_y_py",
];

const BEAM_KEYS: [&str; 17] = [
    "mu_x",
    "mu_px",
    "mu_y",
    "mu_py",
    "mu_tau",
    "mu_p",
    "sigma_x",
    "sigma_px",
    "sigma_y",
    "sigma_py",
    "sigma_tau",
    "sigma_p",
    "cov_x_px",
    "cov_y_py",
    "cov_tau_p",
    "cov_x_p",
    "cov_px_p",
];

/// The numeric keys of each element type that a random lattice varies.
fn keys_of(type_name: &str) -> &'static [&'static str] {
    match type_name {
        "drift" => &["length"],
        "quadrupole" => &["length", "k1", "tilt", "misalignment_x", "misalignment_y"],
        "dipole" | "rbend" => &[
            "length",
            "angle",
            "k1",
            "e1",
            "e2",
            "fint",
            "fint_exit",
            "gap",
            "tilt",
        ],
        "horizontal_corrector" | "vertical_corrector" => &["length", "angle"],
        "solenoid" => &["length", "k", "misalignment_x", "misalignment_y"],
        "sextupole" => &["length", "k2", "tilt", "misalignment_x", "misalignment_y"],
        _ => &[],
    }
}

/// A random element of the given type, with a random value for every key.
fn random_element(rng: &mut Rng, type_name: &str, name: &str, tilted: bool) -> Value {
    let mut e = json!({"type": type_name, "name": name});
    let tilt = if tilted { rng.signed(0.05, 0.8) } else { 0.0 };
    match type_name {
        "drift" => e["length"] = json!(rng.range(0.2, 2.0)),
        "quadrupole" => {
            e["length"] = json!(rng.range(0.1, 0.5));
            e["k1"] = json!(rng.signed(0.3, 4.0));
            e["tilt"] = json!(tilt);
            e["misalignment"] = json!([rng.signed(1e-4, 2e-3), rng.signed(1e-4, 2e-3)]);
        }
        "dipole" | "rbend" => {
            e["length"] = json!(rng.range(0.5, 2.0));
            e["angle"] = json!(rng.signed(0.05, 0.4));
            e["k1"] = json!(rng.signed(0.0, 0.8));
            e["e1"] = json!(rng.signed(0.0, 0.3));
            e["e2"] = json!(rng.signed(0.0, 0.3));
            e["fint"] = json!(rng.range(0.1, 0.7));
            if rng.chance(0.5) {
                e["fint_exit"] = json!(rng.range(0.1, 0.7));
            }
            e["gap"] = json!(rng.range(0.01, 0.08));
            e["tilt"] = json!(tilt);
        }
        "horizontal_corrector" | "vertical_corrector" => {
            e["length"] = json!(rng.range(0.05, 0.4));
            e["angle"] = json!(rng.signed(1e-4, 3e-3));
        }
        "solenoid" => {
            e["length"] = json!(rng.range(0.2, 1.0));
            e["k"] = json!(if tilted { rng.signed(0.2, 2.0) } else { 0.0 });
            e["misalignment"] = json!([rng.signed(1e-4, 2e-3), rng.signed(1e-4, 2e-3)]);
        }
        "sextupole" => {
            e["length"] = json!(rng.range(0.1, 0.4));
            e["k2"] = json!(rng.signed(1.0, 20.0));
            e["tilt"] = json!(tilt);
            e["misalignment"] = json!([rng.signed(1e-4, 2e-3), rng.signed(1e-4, 2e-3)]);
        }
        _ => {}
    }
    e
}

struct Case {
    config: Value,
    /// (type, key) pairs varied by this case.
    varied: Vec<(String, String)>,
}

/// A random lattice of every element type, with a random subset of keys as inputs, beam keys
/// as parameters, and every quantity measured at several read-out points. `coupled` adds
/// tilts and solenoid fields (x–y coupling).
fn random_case(seed: u64, coupled: bool) -> Case {
    let mut rng = Rng(seed);
    let species = match seed % 3 {
        0 => json!("proton"),
        1 => json!("electron"),
        _ => json!({"mass_ev": 3.727379e9, "charge_e": 2.0}),
    };
    let mut types = vec![
        "drift",
        "quadrupole",
        "dipole",
        "rbend",
        "horizontal_corrector",
        "vertical_corrector",
        "solenoid",
        "sextupole",
        "quadrupole",
        "drift",
        "quadrupole",
    ];
    // Shuffle (Fisher–Yates) so element order differs between cases.
    for i in (1..types.len()).rev() {
        let j = (rng.next_u64() % (i as u64 + 1)) as usize;
        types.swap(i, j);
    }
    let mut elements = vec![];
    let mut inputs = vec![];
    let mut varied = vec![];
    let mut markers = vec![];
    for (n, t) in types.iter().enumerate() {
        let name = format!("E{n}");
        let tilted = coupled && rng.chance(0.7);
        elements.push(random_element(&mut rng, t, &name, tilted));
        for key in keys_of(t) {
            // Varying a tilt or a solenoid field couples x and y: only in coupled cases.
            let couples = *key == "tilt" || (*t == "solenoid" && *key == "k");
            if rng.chance(0.6) && (coupled || !couples) {
                inputs.push(format!("{name}.{key}"));
                varied.push((t.to_string(), key.to_string()));
            }
        }
        elements
            .push(json!({"type": "drift", "name": format!("D{n}"), "length": rng.range(0.3, 1.5)}));
        if n % 3 == 2 || n + 1 == types.len() {
            let marker = format!("M{n}");
            let kind = ["marker", "screen", "bpm"][n % 3];
            elements.push(json!({"type": kind, "name": marker}));
            markers.push(marker);
        }
    }
    if inputs.is_empty() {
        inputs.push("D0.length".to_string());
    }
    let sx = rng.range(1e-3, 5e-3);
    let spx = rng.range(2e-4, 1e-3);
    let sp = rng.range(2e-4, 2e-3);
    let sy = rng.range(1e-3, 5e-3);
    let spy = rng.range(2e-4, 1e-3);
    let st = rng.range(1e-4, 1e-3);
    // |correlation coefficients| ≤ 0.3: the normalised covariance is diagonally dominant (PD).
    let beam = json!({
        "mu_x": rng.signed(0.0, 1e-3), "mu_px": rng.signed(0.0, 1e-4),
        "mu_y": rng.signed(0.0, 1e-3), "mu_py": rng.signed(0.0, 1e-4),
        "mu_tau": rng.signed(0.0, 1e-4), "mu_p": rng.signed(0.0, 1e-4),
        "sigma_x": sx, "sigma_px": spx, "sigma_y": sy, "sigma_py": spy,
        "sigma_tau": st, "sigma_p": sp,
        "cov_x_px": rng.signed(0.0, 0.3) * sx * spx,
        "cov_y_py": rng.signed(0.0, 0.3) * sy * spy,
        "cov_tau_p": rng.signed(0.0, 0.3) * st * sp,
        "cov_x_p": rng.signed(0.0, 0.3) * sx * sp,
        "cov_px_p": rng.signed(0.0, 0.3) * spx * sp,
    });
    let parameters: Vec<String> = BEAM_KEYS
        .iter()
        .filter(|_| rng.chance(0.7))
        .map(|k| format!("beam.{k}"))
        .collect();
    for p in &parameters {
        varied.push(("beam".into(), p["beam.".len()..].to_string()));
    }
    let measurements: Vec<String> = markers
        .iter()
        .flat_map(|m| QUANTITIES.iter().map(move |q| format!("{m}.{q}")))
        .collect();
    let energy = match seed % 3 {
        0 => json!({"kinetic_energy_ev": rng.range(5e7, 3e8)}),
        1 => json!({"energy_ev": rng.range(5e6, 2e8)}),
        _ => json!({"kinetic_energy_ev": rng.range(1e8, 1e9)}),
    };
    let mut config = json!({
        "kind": "beamline", "species": species, "beam": beam, "elements": elements,
        "inputs": inputs, "parameters": parameters, "measurements": measurements,
    });
    for (k, v) in energy.as_object().unwrap() {
        config[k] = v.clone();
    }
    Case { config, varied }
}

/// A finite-difference step for a key: 1e-5 of the value's typical scale.
fn step_for(value: f64, path: &str) -> f64 {
    let scale = if path.starts_with("beam.cov") {
        1e-7
    } else if path.starts_with("beam.") || path.contains("misalignment") {
        1e-3
    } else {
        1.0
    };
    1e-5 * value.abs().max(scale)
}

fn check_case(case: &Case) {
    let mut plant = BeamlinePlant::from_config(&case.config).unwrap();
    check_against_central_differences(&mut plant, step_for, "case");
}

#[test]
fn element_map_derivatives_match_central_differences_for_every_key() {
    let mut rng = Rng(7);
    let rel_cases = [
        ("proton", json!({"kinetic_energy_ev": 1e8})),
        ("electron", json!({"energy_ev": 5e7})),
    ];
    for (species, energy) in rel_cases {
        for t in [
            "drift",
            "quadrupole",
            "dipole",
            "rbend",
            "horizontal_corrector",
            "vertical_corrector",
            "solenoid",
            "sextupole",
        ] {
            for trial in 0..4 {
                let element = random_element(&mut rng, t, "X", trial % 2 == 1);
                let mut config = json!({
                    "kind": "beamline", "species": species,
                    "beam": {"sigma_x": 1e-3, "sigma_px": 1e-4, "sigma_y": 1e-3, "sigma_py": 1e-4,
                             "sigma_tau": 1e-3, "sigma_p": 1e-3},
                    "elements": [element, {"type": "marker", "name": "M"}],
                    "inputs": [format!("X.{}", keys_of(t)[0])],
                    "measurements": ["M.sigma_x"],
                });
                for (k, v) in energy.as_object().unwrap() {
                    config[k] = v.clone();
                }
                let lattice = Lattice::from_config(&config).unwrap();
                let rel = lattice.rel;
                let base: Element = lattice.elements[0].element.clone();
                for key_name in keys_of(t) {
                    let key = Key::from_name(key_name).unwrap();
                    let analytic = base.optics().map_derivative(&rel, key);
                    let value = base.optics().get(key);
                    let h = 1e-6
                        * value.abs().max(if key_name.contains("misalignment") {
                            1e-3
                        } else {
                            1.0
                        });
                    let mut plus = base.clone();
                    plus.optics_mut().set(key, value + h);
                    let mut minus = base.clone();
                    minus.optics_mut().set(key, value - h);
                    let fd = (plus.optics().map(&rel) - minus.optics().map(&rel)) / (2.0 * h);
                    let scale = analytic.amax().max(fd.amax()).max(1e-300);
                    let err = (analytic - fd).amax();
                    // h = 1e-6: truncation ~1e-12 · |R'''|, roundoff ~1e-10 of |R|; 1e-7 of the
                    // derivative's scale plus 1e-9 absolute covers both.
                    assert!(
                        err <= 1e-7 * scale + 1e-9,
                        "{species} {t} d R / d {key_name}: max |Δ| {err:e} (scale {scale:e})\nanalytic {analytic}\nfd {fd}"
                    );
                }
            }
        }
    }
}

#[test]
fn plant_gradients_match_central_differences_without_coupling() {
    let mut covered = BTreeSet::new();
    for seed in 0..6 {
        let case = random_case(1000 + seed, false);
        let plant = BeamlinePlant::from_config(&case.config).unwrap();
        assert!(
            plant.planes_decoupled(),
            "seed {seed}: expected decoupled planes"
        );
        covered.extend(case.varied.iter().cloned());
        check_case(&case);
    }
    assert_coverage(&covered, false);
}

#[test]
fn plant_gradients_match_central_differences_with_tilts_and_solenoids() {
    let mut covered = BTreeSet::new();
    for seed in 0..6 {
        let case = random_case(2000 + seed, true);
        let plant = BeamlinePlant::from_config(&case.config).unwrap();
        assert!(
            !plant.planes_decoupled(),
            "seed {seed}: expected a coupled lattice"
        );
        covered.extend(case.varied.iter().cloned());
        check_case(&case);
    }
    assert_coverage(&covered, true);
}

/// Every (type, key) and every beam key was varied by at least one case.
fn assert_coverage(covered: &BTreeSet<(String, String)>, coupled: bool) {
    for t in [
        "drift",
        "quadrupole",
        "dipole",
        "rbend",
        "horizontal_corrector",
        "vertical_corrector",
        "solenoid",
        "sextupole",
    ] {
        for k in keys_of(t) {
            // Without coupling no tilt or solenoid field is varied (either couples x and y).
            let couples = *k == "tilt" || (t == "solenoid" && *k == "k");
            assert!(
                covered.contains(&(t.to_string(), k.to_string())) || (!coupled && couples),
                "no case varied {t}.{k}"
            );
        }
    }
    for k in BEAM_KEYS {
        assert!(
            covered.contains(&("beam".to_string(), k.to_string())),
            "no case varied beam.{k}"
        );
    }
}

/// The plant's measurements at (u, θ) against the plain 7×7 propagation of the lattice.
fn reference_outputs(case: &Case, u: &[f64], theta: &[f64]) -> Vec<f64> {
    let mut lattice = Lattice::from_config(&case.config).unwrap();
    lattice.load(u, theta);
    lattice.measure(&lattice.track().unwrap())
}

#[test]
fn fast_plant_equals_the_plain_seven_by_seven_propagation() {
    for (seed, coupled) in [(11, false), (12, false), (13, true), (14, true), (15, true)] {
        let case = random_case(seed, coupled);
        let mut plant = BeamlinePlant::from_config(&case.config).unwrap();
        let mut rng = Rng(seed);
        let u: Vec<f64> = plant
            .nominal_input()
            .iter()
            .map(|v| v * (1.0 + rng.signed(0.0, 0.05)))
            .collect();
        let theta = plant.nominal_theta();
        let fast = eval(&mut plant, &u, &theta);
        let reference = reference_outputs(&case, &u, &theta);
        let scale = max_abs(&reference);
        for (i, (a, b)) in fast.iter().zip(&reference).enumerate() {
            // Merged stages change the rounding order only: 1e-12 of each value, or of the
            // largest output for entries that nearly cancel (a cov_x_px near 0).
            assert!(
                (a - b).abs() <= 1e-12 * b.abs().max(1e-6 * scale),
                "seed {seed} y[{i}]: fast {a} vs reference {b}"
            );
        }
    }
}

#[test]
fn taylor_remainder_shrinks_at_second_order() {
    for (seed, coupled) in [(21, false), (22, true)] {
        let case = random_case(seed, coupled);
        let mut plant = BeamlinePlant::from_config(&case.config).unwrap();
        let dims = plant.dims();
        let u = plant.nominal_input();
        let theta = plant.nominal_theta();
        let mut rng = Rng(seed + 100);
        // A random direction scaled per key, so every key moves by a similar relative amount.
        let names: Vec<String> = plant
            .input_names()
            .into_iter()
            .chain(plant.parameter_names())
            .collect();
        let x: Vec<f64> = u.iter().chain(&theta).copied().collect();
        let v: Vec<f64> = x
            .iter()
            .zip(&names)
            .map(|(xk, name)| rng.signed(0.5, 1.0) * step_for(*xk, name) * 1e3)
            .collect();
        let y0 = eval(&mut plant, &u, &theta);
        let mut jv = vec![0.0; dims.ny];
        plant
            .step_jvp(
                &[],
                &u,
                &theta,
                &[],
                &v[..dims.nu],
                &v[dims.nu..],
                &mut [],
                &mut jv,
            )
            .unwrap();
        let y_bar: Vec<f64> = (0..dims.ny).map(|_| rng.signed(0.5, 1.0)).collect();
        let remainder = |plant: &mut BeamlinePlant, t: f64| -> f64 {
            let xt: Vec<f64> = x.iter().zip(&v).map(|(a, b)| a + t * b).collect();
            let yt = eval(plant, &xt[..dims.nu], &xt[dims.nu..]);
            yt.iter()
                .zip(&y0)
                .zip(&jv)
                .zip(&y_bar)
                .map(|(((a, b), d), w)| w * (a - b - t * d))
                .sum::<f64>()
                .abs()
        };
        let mut ratios = vec![];
        let mut t = 0.1;
        let mut previous = remainder(&mut plant, t);
        for _ in 0..4 {
            t *= 0.5;
            let r = remainder(&mut plant, t);
            ratios.push(previous / r);
            previous = r;
        }
        // Second order: halving t divides the remainder by 4 (3.5..4.5 allows the third-order
        // term at the largest t).
        for r in &ratios {
            assert!(
                (3.5..4.5).contains(r),
                "seed {seed}: remainder ratios {ratios:?}"
            );
        }
    }
}

#[test]
fn vjp_and_jvp_satisfy_the_dot_product_identity() {
    for (seed, coupled) in [(31, false), (32, true), (33, false), (34, true)] {
        let case = random_case(seed, coupled);
        let mut plant = BeamlinePlant::from_config(&case.config).unwrap();
        let dims = plant.dims();
        let u = plant.nominal_input();
        let theta = plant.nominal_theta();
        let mut rng = Rng(seed + 7);
        let u_dot: Vec<f64> = (0..dims.nu).map(|_| rng.signed(0.1, 1.0)).collect();
        let theta_dot: Vec<f64> = (0..dims.ntheta)
            .map(|_| rng.signed(0.1, 1.0) * 1e-4)
            .collect();
        let y_bar: Vec<f64> = (0..dims.ny).map(|_| rng.signed(0.1, 1.0)).collect();
        let mut y_dot = vec![0.0; dims.ny];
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
        let lhs: f64 = y_bar.iter().zip(&y_dot).map(|(a, b)| a * b).sum();
        let rhs: f64 = u_bar.iter().zip(&u_dot).map(|(a, b)| a * b).sum::<f64>()
            + theta_bar
                .iter()
                .zip(&theta_dot)
                .map(|(a, b)| a * b)
                .sum::<f64>();
        let terms: f64 = y_bar.iter().zip(&y_dot).map(|(a, b)| (a * b).abs()).sum();
        assert!(
            (lhs - rhs).abs() <= 1e-10 * terms,
            "seed {seed}: ⟨ȳ, J v⟩ = {lhs} vs ⟨Jᵀȳ, v⟩ = {rhs}"
        );
    }
}

#[test]
fn a_vjp_served_from_a_kept_frame_equals_a_fresh_one() {
    let case = random_case(41, true);
    let mut warm = BeamlinePlant::from_config(&case.config).unwrap();
    let mut cold = warm.clone();
    let dims = warm.dims();
    let u = warm.nominal_input();
    let theta = warm.nominal_theta();
    let y_bar: Vec<f64> = (0..dims.ny).map(|i| (i as f64 * 0.37).sin()).collect();
    // Fill the frames with other points, then the point itself, then more others (fewer than
    // the frame count): the VJP at the point must come from its frame and match a cold plant.
    for k in 0..5 {
        let shifted: Vec<f64> = u.iter().map(|v| v * (1.0 + 1e-3 * k as f64)).collect();
        eval(&mut warm, &shifted, &theta);
    }
    let y_warm = eval(&mut warm, &u, &theta);
    let (mut a_u, mut a_t) = (vec![0.0; dims.nu], vec![0.0; dims.ntheta]);
    warm.step_vjp(&[], &u, &theta, &[], &y_bar, &mut [], &mut a_u, &mut a_t)
        .unwrap();
    let (mut b_u, mut b_t) = (vec![0.0; dims.nu], vec![0.0; dims.ntheta]);
    cold.step_vjp(&[], &u, &theta, &[], &y_bar, &mut [], &mut b_u, &mut b_t)
        .unwrap();
    assert_eq!(a_u, b_u);
    assert_eq!(a_t, b_t);
    assert_eq!(y_warm, eval(&mut cold, &u, &theta));
}

#[test]
fn magnet_maps_reused_across_theta_give_the_results_of_a_fresh_plant() {
    // The estimator pattern: the same inputs at a new θ every time. The second θ's propagation
    // reuses the element maps from the per-element memo and, the inputs being seen again, keeps
    // the record's linearisation; from then on the plant evaluates that, equal to a fresh
    // plant's propagation to rounding (see `linearised_records_match_the_propagation`).
    let case = random_case(51, false);
    let mut reused = BeamlinePlant::from_config(&case.config).unwrap();
    let dims = reused.dims();
    let u = reused.nominal_input();
    let theta0 = reused.nominal_theta();
    let y_bar: Vec<f64> = (0..dims.ny).map(|i| (i as f64 * 0.71).cos()).collect();
    for k in 0..40 {
        let theta: Vec<f64> = theta0
            .iter()
            .map(|t| t * (1.0 + 1e-3 * (k % 23) as f64))
            .collect();
        let y = eval(&mut reused, &u, &theta);
        let (mut a_u, mut a_t) = (vec![0.0; dims.nu], vec![0.0; dims.ntheta]);
        reused
            .step_vjp(&[], &u, &theta, &[], &y_bar, &mut [], &mut a_u, &mut a_t)
            .unwrap();
        let mut fresh = BeamlinePlant::from_config(&case.config).unwrap();
        let (mut b_u, mut b_t) = (vec![0.0; dims.nu], vec![0.0; dims.ntheta]);
        let y_fresh = eval(&mut fresh, &u, &theta);
        fresh
            .step_vjp(&[], &u, &theta, &[], &y_bar, &mut [], &mut b_u, &mut b_t)
            .unwrap();
        if k == 0 {
            assert_eq!(reused.linearised_records(), 0, "k = {k}");
            assert_eq!(y, y_fresh, "k = {k}");
            assert_eq!((&a_u, &a_t), (&b_u, &b_t), "k = {k}");
        } else {
            assert_eq!(reused.linearised_records(), 1, "k = {k}");
            assert_close(&y, &y_fresh, &format!("k = {k}: y"));
            assert_close(&a_u, &b_u, &format!("k = {k}: u_bar"));
            assert_close(&a_t, &b_t, &format!("k = {k}: theta_bar"));
        }
    }
}

/// Relative agreement of two results computed with differently associated products: 1e-13 of
/// the largest entry (a few hundred roundings of the ≈ 30 stages' products, with margin).
fn assert_close(a: &[f64], b: &[f64], what: &str) {
    let scale = max_abs(b).max(f64::MIN_POSITIVE);
    let worst = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs() / scale)
        .fold(0.0f64, f64::max);
    assert!(
        worst <= 1e-13,
        "{what}: relative difference {worst:.3e}\n{a:?}\n{b:?}"
    );
}

/// The case with some element keys moved to θ and some beam keys to u (inputs and parameters
/// mixed), and the positions in u and θ of the beam keys.
fn mixed(case: &Case) -> (Value, Vec<bool>, Vec<bool>) {
    let mut config = case.config.clone();
    let take = |v: &Value| -> Vec<String> {
        v.as_array()
            .unwrap()
            .iter()
            .map(|s| s.as_str().unwrap().to_string())
            .collect()
    };
    let (inputs, parameters) = (take(&config["inputs"]), take(&config["parameters"]));
    let (mut new_inputs, mut new_parameters) = (vec![], vec![]);
    for (i, p) in inputs.into_iter().enumerate() {
        if i % 3 == 1 {
            new_parameters.push(p);
        } else {
            new_inputs.push(p);
        }
    }
    for (i, p) in parameters.into_iter().enumerate() {
        if i % 3 == 2 {
            new_inputs.push(p);
        } else {
            new_parameters.push(p);
        }
    }
    let is_beam = |list: &[String]| list.iter().map(|p| p.starts_with("beam.")).collect();
    let (beam_u, beam_theta) = (is_beam(&new_inputs), is_beam(&new_parameters));
    config["inputs"] = json!(new_inputs);
    config["parameters"] = json!(new_parameters);
    (config, beam_u, beam_theta)
}

#[test]
fn linearised_records_match_the_propagation() {
    // Random lattices (decoupled and coupled planes), inputs and parameters mixed: a record seen
    // with two beams is linearised, and at further beams its outputs and VJP (every element and
    // beam key) equal a fresh plant's propagation to rounding. Moving an element key in θ is a
    // different record: served by the propagation, and equal to it.
    for seed in 0..8u64 {
        for coupled in [false, true] {
            let case = random_case(300 + seed, coupled);
            let (config, beam_u, beam_theta) = mixed(&case);
            let mut plant = BeamlinePlant::from_config(&config).unwrap();
            let dims = plant.dims();
            let u0 = plant.nominal_input();
            let theta0 = plant.nominal_theta();
            // Only the beam keys move between the record's evaluations.
            let at = |k: usize| {
                let f = 1.0 + 0.01 * k as f64;
                let u: Vec<f64> = u0
                    .iter()
                    .zip(&beam_u)
                    .map(|(v, b)| if *b { v * f } else { *v })
                    .collect();
                let t: Vec<f64> = theta0
                    .iter()
                    .zip(&beam_theta)
                    .map(|(v, b)| if *b { v * f } else { *v })
                    .collect();
                (u, t)
            };
            let y_bar: Vec<f64> = (0..dims.ny).map(|i| (i as f64 * 0.53).sin()).collect();
            let label = format!("seed {} coupled {coupled}", 300 + seed);
            let mut points = vec![];
            for k in 0..5 {
                points.push(at(k));
            }
            // θ with an element key moved (when θ has one): not the record's element values.
            if let Some(i) = beam_theta.iter().position(|b| !b) {
                let (u, mut t) = at(6);
                t[i] *= 1.0 + 1e-3;
                points.push((u, t));
            }
            for (k, (u, theta)) in points.iter().enumerate() {
                let y = eval(&mut plant, u, theta);
                let (mut a_u, mut a_t) = (vec![0.0; dims.nu], vec![0.0; dims.ntheta]);
                plant
                    .step_vjp(&[], u, theta, &[], &y_bar, &mut [], &mut a_u, &mut a_t)
                    .unwrap();
                if k >= 2 {
                    assert!(plant.linearised_records() >= 1, "{label}: no record kept");
                }
                // The θ-only VJP (what the estimator calls) skips the input keys' sensitivities
                // but gives the same θ̄, bit for bit.
                let (mut c_u, mut c_t) = (vec![0.0; dims.nu], vec![0.0; dims.ntheta]);
                plant
                    .step_vjp_theta(&[], u, theta, &[], &y_bar, &mut [], &mut c_u, &mut c_t)
                    .unwrap();
                let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&c_t), bits(&a_t), "{label} point {k}: θ-only θ̄");
                let mut fresh = BeamlinePlant::from_config(&config).unwrap();
                let y_fresh = eval(&mut fresh, u, theta);
                let (mut b_u, mut b_t) = (vec![0.0; dims.nu], vec![0.0; dims.ntheta]);
                fresh
                    .step_vjp(&[], u, theta, &[], &y_bar, &mut [], &mut b_u, &mut b_t)
                    .unwrap();
                assert_eq!(fresh.linearised_records(), 0);
                assert_close(&y, &y_fresh, &format!("{label} point {k}: y"));
                assert_close(&a_u, &b_u, &format!("{label} point {k}: u_bar"));
                assert_close(&a_t, &b_t, &format!("{label} point {k}: theta_bar"));
            }
            // A VJP at a linearised point after a propagated call elsewhere (which may replace
            // kept records and rewrites the beam) must not reuse the earlier call's record.
            let (u_a, theta_a) = &points[3];
            let (u_b, theta_b) = points.last().unwrap();
            eval(&mut plant, u_a, theta_a);
            let mut moved_u = u_b.clone();
            if let Some(i) = beam_u.iter().position(|b| !b) {
                moved_u[i] *= 1.0 + 2e-3;
            }
            eval(&mut plant, &moved_u, theta_b);
            let (mut a_u, mut a_t) = (vec![0.0; dims.nu], vec![0.0; dims.ntheta]);
            plant
                .step_vjp(&[], u_a, theta_a, &[], &y_bar, &mut [], &mut a_u, &mut a_t)
                .unwrap();
            let mut fresh = BeamlinePlant::from_config(&config).unwrap();
            let (mut b_u, mut b_t) = (vec![0.0; dims.nu], vec![0.0; dims.ntheta]);
            fresh
                .step_vjp(&[], u_a, theta_a, &[], &y_bar, &mut [], &mut b_u, &mut b_t)
                .unwrap();
            assert_close(&a_u, &b_u, &format!("{label} after a move: u_bar"));
            assert_close(&a_t, &b_t, &format!("{label} after a move: theta_bar"));
        }
    }
}

#[test]
fn record_batch_matches_the_plant_record_by_record() {
    // Random lattices (decoupled and coupled planes, sizes, centroids and moments measured), θ
    // the beam keys: the batch (`Plant::batch_prepare`) of a few records gives each record's
    // outputs, the summed θ̄ and the θ-Jacobian of the plant's own calls to rounding; its VJP
    // and Jacobian satisfy the dot-product identity and match central differences of its
    // outputs; and nothing evaluated in between (more records than the plant keeps) moves it.
    let mut checked = 0;
    for seed in 0..8u64 {
        for coupled in [false, true] {
            let case = random_case(500 + seed, coupled);
            let mut plant = BeamlinePlant::from_config(&case.config).unwrap();
            let dims = plant.dims();
            if dims.ntheta == 0 {
                continue;
            }
            let label = format!("seed {} coupled {coupled}", 500 + seed);
            let u0 = plant.nominal_input();
            let records: Vec<Vec<f64>> = (0..4)
                .map(|k| {
                    u0.iter()
                        .enumerate()
                        .map(|(i, v)| v * (1.0 + 0.01 * ((k * 7 + i) % 5) as f64))
                        .collect()
                })
                .collect();
            let theta: Vec<f64> = plant
                .nominal_theta()
                .iter()
                .enumerate()
                .map(|(i, v)| v * (1.0 + 0.03 * (i as f64 * 0.7).sin()))
                .collect();
            let n = records.len();
            let starts: Vec<&[f64]> = vec![&[]; n];
            let inputs: Vec<&[f64]> = records.iter().map(|u| u.as_slice()).collect();
            assert!(
                plant.batch_prepare(&starts, &inputs, &theta).unwrap(),
                "{label}: θ is beam keys only"
            );
            let ny = dims.ny;
            let mut y = vec![0.0; n * ny];
            plant.batch_outputs(&theta, &mut y).unwrap();
            let y_bar: Vec<f64> = (0..n * ny).map(|i| (i as f64 * 0.37).cos()).collect();
            let mut theta_bar = vec![0.0; dims.ntheta];
            plant
                .batch_vjp_theta(&theta, &y_bar, &mut theta_bar)
                .unwrap();
            let mut jacobian = vec![0.0; n * ny * dims.ntheta];
            plant.batch_jacobian_theta(&theta, &mut jacobian).unwrap();

            // Record by record on a fresh plant (every call propagates).
            let mut fresh = BeamlinePlant::from_config(&case.config).unwrap();
            fresh.set_record_linearisation(false);
            let mut summed = vec![0.0; dims.ntheta];
            let (mut j_u, mut j_theta) = (vec![0.0; ny * dims.nu], vec![0.0; ny * dims.ntheta]);
            for (k, u) in records.iter().enumerate() {
                let y_k = eval(&mut fresh, u, &theta);
                assert_close(
                    &y[k * ny..(k + 1) * ny],
                    &y_k,
                    &format!("{label} record {k}: y"),
                );
                let (mut u_bar, mut t_bar) = (vec![0.0; dims.nu], vec![0.0; dims.ntheta]);
                fresh
                    .step_vjp_theta(
                        &[],
                        u,
                        &theta,
                        &[],
                        &y_bar[k * ny..(k + 1) * ny],
                        &mut [],
                        &mut u_bar,
                        &mut t_bar,
                    )
                    .unwrap();
                summed.iter_mut().zip(&t_bar).for_each(|(s, t)| *s += t);
                fresh.jacobian(u, &theta, &mut j_u, &mut j_theta).unwrap();
                let rows = &jacobian[k * ny * dims.ntheta..(k + 1) * ny * dims.ntheta];
                assert_close(rows, &j_theta, &format!("{label} record {k}: ∂y/∂θ"));
            }
            assert_close(&theta_bar, &summed, &format!("{label}: θ̄"));

            // ⟨ȳ, J v⟩ = ⟨θ̄, v⟩, and J v against central differences of the batch's outputs.
            let v: Vec<f64> = (0..dims.ntheta)
                .map(|i| theta[i].abs().max(1e-6) * (1.3 * i as f64 + 0.4).sin())
                .collect();
            let jv: Vec<f64> = (0..n * ny)
                .map(|r| {
                    (0..dims.ntheta)
                        .map(|i| jacobian[r * dims.ntheta + i] * v[i])
                        .sum()
                })
                .collect();
            let lhs: f64 = y_bar.iter().zip(&jv).map(|(a, b)| a * b).sum();
            let rhs: f64 = theta_bar.iter().zip(&v).map(|(a, b)| a * b).sum();
            let scale = y_bar
                .iter()
                .zip(&jv)
                .map(|(a, b)| (a * b).abs())
                .sum::<f64>();
            assert!(
                (lhs - rhs).abs() <= 1e-12 * scale,
                "{label}: ⟨ȳ, Jv⟩ = {lhs:e}, ⟨θ̄, v⟩ = {rhs:e}"
            );
            let h = 1e-4;
            let shifted = |plant: &mut BeamlinePlant, sign: f64| {
                let t: Vec<f64> = theta
                    .iter()
                    .zip(&v)
                    .map(|(t, d)| t + sign * h * d)
                    .collect();
                let mut y = vec![0.0; n * ny];
                plant.batch_outputs(&t, &mut y).unwrap();
                y
            };
            let (plus, minus) = (shifted(&mut plant, 1.0), shifted(&mut plant, -1.0));
            let fd: Vec<f64> = plus
                .iter()
                .zip(&minus)
                .map(|(p, m)| (p - m) / (2.0 * h))
                .collect();
            let fd_scale = max_abs(&jv).max(f64::MIN_POSITIVE);
            let fd_gap = fd
                .iter()
                .zip(&jv)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            assert!(
                fd_gap <= 1e-6 * fd_scale,
                "{label}: J v vs central differences: {fd_gap:e} of {fd_scale:e}"
            );

            // More records evaluated in between than the plant keeps linearisations of: the
            // batch holds its own copy.
            for k in 0..70 {
                let u: Vec<f64> = u0.iter().map(|v| v * (1.0 + 1e-4 * k as f64)).collect();
                for _ in 0..2 {
                    eval(&mut plant, &u, &theta);
                }
            }
            let mut again = vec![0.0; n * ny];
            plant.batch_outputs(&theta, &mut again).unwrap();
            let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(
                bits(&again),
                bits(&y),
                "{label}: the batch after other calls"
            );
            checked += 1;
        }
    }
    assert!(checked >= 12, "only {checked} cases had beam parameters");
}
