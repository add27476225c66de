//! The elements added for Cheetah's remaining classes (undulator, combined corrector, custom
//! transfer map, aperture, misaligned screens), and the classes the moment plant refuses:
//!
//! - maps and every key's dR/d(key) against Cheetah 0.8.4 (`tests/data/beam/cheetah_elements.json`,
//!   Cheetah's first-order maps and their torch-autograd Jacobians at seeded random settings, for
//!   a proton and an electron beam; generator `scripts/fixtures/cheetah_elements.py`);
//! - dR/d(key) against central differences, including the undulator's ω → 0 regime;
//! - the plant's JVP/VJP through a line of them against central differences, the Taylor
//!   remainder's order and the dot-product identity;
//! - config errors for maps the plant cannot carry and for refused element types.

use diffmpc::beam::element::{Element, Key};
use diffmpc::beam::species::{Relativistic, Species};
use diffmpc::beam::{BeamlinePlant, Lattice, Map7};
use diffmpc::core::config::{parse_json, ConfigObject};
use diffmpc::Plant;

use crate::support::beam_jacobian;
use beam_jacobian::{check_against_central_differences, eval};
use serde_json::{json, Value};

fn read(path: &str) -> Value {
    let path = format!("{}/{path}", env!("CARGO_MANIFEST_DIR"));
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
    parse_json(&text).unwrap()
}

fn matrix(v: &Value) -> Map7 {
    Map7::from_fn(|i, j| v[i][j].as_f64().unwrap())
}

fn species(name: &str) -> Species {
    match name {
        "proton" => Species::PROTON,
        "electron" => Species::ELECTRON,
        other => panic!("{other}"),
    }
}

fn element(config: &Value) -> Element {
    let mut obj = ConfigObject::new("X", config).unwrap();
    obj.str("name").unwrap();
    let type_name = obj.required_str("type").unwrap();
    let e = Element::from_config(type_name, &mut obj).unwrap();
    obj.finish().unwrap();
    e
}

fn element_error(config: &Value) -> String {
    let mut obj = ConfigObject::new("X", config).unwrap();
    let type_name = obj.required_str("type").unwrap();
    match Element::from_config(type_name, &mut obj) {
        Ok(_) => panic!("{config} was accepted"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn new_element_maps_and_jacobians_match_cheetah_to_1e_12() {
    let reference = read("tests/data/beam/cheetah_elements.json");
    let mut worst: f64 = 0.0;
    let mut types = std::collections::BTreeSet::new();
    for case in reference["cases"].as_array().unwrap() {
        let type_name = case["type"].as_str().unwrap();
        types.insert(type_name.to_string());
        let mut config = json!({"type": type_name});
        for (k, v) in case["keys"].as_object().unwrap() {
            config[k] = v.clone();
        }
        if let Some(m) = case.get("map") {
            config["map"] = m.clone();
        }
        if let Some(extra) = case.get("config") {
            for (k, v) in extra.as_object().unwrap() {
                config[k] = v.clone();
            }
        }
        let e = element(&config);
        let rel = Relativistic::new(
            case["energy_ev"].as_f64().unwrap(),
            &species(case["species"].as_str().unwrap()),
        )
        .unwrap();
        // Entries are O(1) (or O(L) ≤ 4 m): 1e-12 absolute, scaled by the entry when larger, is
        // the bound; the measured worst case is printed.
        let check = |ours: &Map7, theirs: &Map7, what: &str, worst: &mut f64| {
            for i in 0..7 {
                for j in 0..7 {
                    let err = (ours[(i, j)] - theirs[(i, j)]).abs() / theirs[(i, j)].abs().max(1.0);
                    *worst = worst.max(err);
                    assert!(
                        err <= 1e-12,
                        "{type_name} {what}[{i}][{j}]: ours {} Cheetah {} ({config})",
                        ours[(i, j)],
                        theirs[(i, j)]
                    );
                }
            }
        };
        check(&e.optics().map(&rel), &matrix(&case["R"]), "R", &mut worst);
        let derivatives = case["dR"].as_object().unwrap();
        let keys: Vec<&str> = e.optics().keys().iter().map(|k| k.name()).collect();
        assert_eq!(
            derivatives.len(),
            keys.len(),
            "{type_name}: one Jacobian per key"
        );
        for (key, d) in derivatives {
            let k = Key::from_name(key).unwrap();
            check(
                &e.optics().map_derivative(&rel, k),
                &matrix(d),
                &format!("dR/d{key}"),
                &mut worst,
            );
        }
    }
    for t in [
        "undulator",
        "combined_corrector",
        "custom_transfer_map",
        "aperture",
    ] {
        assert!(types.contains(t), "no Cheetah case for {t}");
    }
    eprintln!("worst map/Jacobian error vs Cheetah: {worst:e}");
}

/// SplitMix64, so failures reproduce.
struct Rng(u64);

impl Rng {
    fn uniform(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }
    fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }
}

/// A map the plant can carry: e_p row, τ feeding only τ, x–y coupling.
fn random_custom_map(rng: &mut Rng) -> Value {
    let mut m = [[0.0f64; 7]; 7];
    for (i, row) in m.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    for row in m.iter_mut().take(4) {
        for j in [0, 1, 2, 3, 5] {
            row[j] += rng.range(-0.3, 0.3);
        }
        row[6] = rng.range(-1e-3, 1e-3);
    }
    for entry in m[4].iter_mut().take(6) {
        *entry += rng.range(-0.3, 0.3);
    }
    json!(m)
}

#[test]
fn new_element_map_derivatives_match_central_differences() {
    let mut rng = Rng(5);
    for (sp, energy) in [("proton", 1.038e9), ("electron", 5e7)] {
        let rel = Relativistic::new(energy, &species(sp)).unwrap();
        let mut configs = vec![];
        for _ in 0..4 {
            configs.push(json!({"type": "undulator", "length": rng.range(0.5, 3.0),
                "period": rng.range(0.02, 0.1), "kx": rng.range(-3.0, 3.0), "ky": rng.range(-3.0, 3.0)}));
            configs.push(json!({"type": "combined_corrector", "length": rng.range(0.0, 0.5),
                "horizontal_angle": rng.range(-0.01, 0.01), "vertical_angle": rng.range(-0.01, 0.01)}));
        }
        // ω L ≈ 1e-4 (inside the series branch of d/dω sin(ωL)/ω) and ω = 0 exactly.
        configs.push(
            json!({"type": "undulator", "length": 1.0, "period": 0.05, "kx": 1e-6, "ky": 0.0}),
        );
        configs.push(
            json!({"type": "custom_transfer_map", "length": 0.4, "map": random_custom_map(&mut rng)}),
        );
        for config in configs {
            let base = element(&config);
            for &key in base.optics().keys() {
                let analytic = base.optics().map_derivative(&rel, key);
                let value = base.optics().get(key);
                // The undulators here focus at up to ~600 rad/m (100 MeV protons): a step of
                // 1e-7 keeps the truncation (omega h)^2 small. The weak one's period derivative
                // is ~1e-6, so its period step is larger, to keep the roundoff below that.
                let weak_period = config["ky"] == 0.0 && key == Key::Period;
                let relative = match (config["type"] == "undulator", weak_period) {
                    (true, true) => 1e-4,
                    (true, false) => 1e-7,
                    _ => 1e-6,
                };
                let h = relative * value.abs().max(if key == Key::Period { 0.01 } else { 1.0 });
                let mut plus = base.clone();
                plus.optics_mut().set(key, value + h);
                let mut minus = base.clone();
                minus.optics_mut().set(key, value - h);
                let fd = (plus.optics().map(&rel) - minus.optics().map(&rel)) / (2.0 * h);
                let scale = analytic.amax().max(fd.amax());
                let err = (analytic - fd).amax();
                // Truncation ~(omega h)^2/6 <= 1e-8 of the scale, roundoff ~1e-16 |R| / h.
                assert!(
                    err <= 1e-7 * scale + 1e-9,
                    "{sp} {config} dR/d{}: |Δ| {err:e} (scale {scale:e})\nanalytic {analytic}\nfd {fd}",
                    key.name()
                );
            }
        }
    }
}

const QUANTITIES: [&str; 10] = [
    "sigma_x", "sigma_px", "sigma_y", "sigma_py", "mu_x", "mu_px", "mu_y", "mu_py", "cov_x_px",
    "cov_y_py",
];

/// A line through every new element, every key of them an input, beam keys as parameters.
fn line(coupled: bool) -> Value {
    let mut rng = Rng(if coupled { 17 } else { 18 });
    let custom = if coupled {
        random_custom_map(&mut rng)
    } else {
        // Decoupled: only (x, px, p) ↔ (x, px, p) and (y, py) ↔ (y, py) entries.
        json!([
            [0.9, 1.1, 0.0, 0.0, 0.0, 0.2, 1e-4],
            [-0.1, 0.98, 0.0, 0.0, 0.0, 0.01, -2e-5],
            [0.0, 0.0, 1.05, 0.7, 0.0, 0.0, 3e-5],
            [0.0, 0.0, 0.02, 0.96, 0.0, 0.0, 0.0],
            [0.1, 0.2, 0.0, 0.0, 1.0, -0.5, 0.0],
            [0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
        ])
    };
    let mut measurements = vec![];
    for at in ["SCR", "M"] {
        for q in QUANTITIES {
            measurements.push(format!("{at}.{q}"));
        }
    }
    json!({
        "kind": "beamline", "species": "electron", "energy_ev": 8e7,
        "beam": {"sigma_x": 1e-3, "sigma_px": 2e-4, "sigma_y": 8e-4, "sigma_py": 1.5e-4,
                 "sigma_tau": 1e-4, "sigma_p": 1e-3, "mu_x": 2e-4, "mu_px": -1e-5,
                 "mu_y": -1e-4, "mu_py": 2e-5, "mu_p": 1e-4, "cov_x_px": 5e-8},
        "elements": [
            {"type": "drift", "name": "D1", "length": 0.5},
            {"type": "undulator", "name": "U", "length": 1.5, "period": 0.03,
             "kx": rng.range(0.5, 2.0), "ky": rng.range(0.2, 1.0)},
            {"type": "quadrupole", "name": "Q", "length": 0.2, "k1": 4.0},
            {"type": "combined_corrector", "name": "C", "length": 0.1,
             "horizontal_angle": 1e-3, "vertical_angle": -5e-4},
            {"type": "custom_transfer_map", "name": "T", "length": 0.3, "map": custom},
            {"type": "aperture", "name": "A", "x_max": 1e-3, "y_max": 1e-3},
            {"type": "screen", "name": "SCR", "misalignment": [1e-4, -3e-4]},
            {"type": "drift", "name": "D2", "length": 1.0},
            {"type": "marker", "name": "M"}
        ],
        "inputs": ["U.length", "U.period", "U.kx", "U.ky", "C.length", "C.horizontal_angle",
                   "C.vertical_angle", "T.length", "Q.k1"],
        "parameters": ["beam.sigma_x", "beam.sigma_py", "beam.mu_x", "beam.mu_py", "beam.cov_x_px"],
        "measurements": measurements,
    })
}

fn step_for(value: f64, name: &str) -> f64 {
    let scale = if name.starts_with("beam.cov") {
        1e-7
    } else if name.starts_with("beam.") || name.contains("angle") {
        1e-3
    } else if name.ends_with("period") {
        1e-2
    } else {
        1.0
    };
    1e-5 * value.abs().max(scale)
}

#[test]
fn plant_gradients_through_the_new_elements_match_central_differences() {
    for coupled in [false, true] {
        let mut plant = BeamlinePlant::from_config(&line(coupled)).unwrap();
        assert_eq!(plant.planes_decoupled(), !coupled);
        check_against_central_differences(&mut plant, step_for, &format!("coupled {coupled}"));
    }
}

#[test]
fn taylor_remainder_through_the_new_elements_shrinks_at_second_order() {
    for coupled in [false, true] {
        let mut plant = BeamlinePlant::from_config(&line(coupled)).unwrap();
        let dims = plant.dims();
        let names: Vec<String> = plant
            .input_names()
            .into_iter()
            .chain(plant.parameter_names())
            .collect();
        let (u, theta) = (plant.nominal_input(), plant.nominal_theta());
        let x: Vec<f64> = u.iter().chain(&theta).copied().collect();
        let mut rng = Rng(3);
        let v: Vec<f64> = x
            .iter()
            .zip(&names)
            .map(|(xk, n)| rng.range(0.5, 1.0) * step_for(*xk, n) * 1e3)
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
        let w: Vec<f64> = (0..dims.ny).map(|_| rng.range(-1.0, 1.0)).collect();
        let mut remainder = |t: f64| -> f64 {
            let xt: Vec<f64> = x.iter().zip(&v).map(|(a, b)| a + t * b).collect();
            let yt = eval(&mut plant, &xt[..dims.nu], &xt[dims.nu..]);
            yt.iter()
                .zip(&y0)
                .zip(&jv)
                .zip(&w)
                .map(|(((a, b), d), wi)| wi * (a - b - t * d))
                .sum::<f64>()
                .abs()
        };
        let mut t = 0.1;
        let mut previous = remainder(t);
        let mut ratios = vec![];
        for _ in 0..4 {
            t *= 0.5;
            let r = remainder(t);
            ratios.push(previous / r);
            previous = r;
        }
        // Second order: halving t quarters the remainder (3.5..4.5 allows the cubic term).
        assert!(
            ratios.iter().all(|r| (3.5..4.5).contains(r)),
            "coupled {coupled}: remainder ratios {ratios:?}"
        );
    }
}

#[test]
fn vjp_and_jvp_through_the_new_elements_satisfy_the_dot_product_identity() {
    for coupled in [false, true] {
        let mut plant = BeamlinePlant::from_config(&line(coupled)).unwrap();
        let dims = plant.dims();
        let (u, theta) = (plant.nominal_input(), plant.nominal_theta());
        let mut rng = Rng(9);
        let u_dot: Vec<f64> = (0..dims.nu).map(|_| rng.range(-1.0, 1.0)).collect();
        let theta_dot: Vec<f64> = (0..dims.ntheta).map(|_| rng.range(-1e-4, 1e-4)).collect();
        let y_bar: Vec<f64> = (0..dims.ny).map(|_| rng.range(-1.0, 1.0)).collect();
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
        let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(p, q)| p * q).sum::<f64>();
        let lhs = dot(&y_bar, &y_dot);
        let rhs = dot(&u_bar, &u_dot) + dot(&theta_bar, &theta_dot);
        let terms: f64 = y_bar.iter().zip(&y_dot).map(|(a, b)| (a * b).abs()).sum();
        assert!(
            (lhs - rhs).abs() <= 1e-10 * terms,
            "coupled {coupled}: ⟨ȳ, J v⟩ = {lhs} vs ⟨Jᵀȳ, v⟩ = {rhs}"
        );
    }
}

#[test]
fn the_fast_plant_equals_the_plain_propagation_with_screen_offsets() {
    for coupled in [false, true] {
        let config = line(coupled);
        let mut plant = BeamlinePlant::from_config(&config).unwrap();
        let (u, theta) = (plant.nominal_input(), plant.nominal_theta());
        let y = eval(&mut plant, &u, &theta);
        let lattice = Lattice::from_config(&config).unwrap();
        let tracked = lattice.track().unwrap();
        let plain = lattice.measure(&tracked);
        for (i, (a, b)) in y.iter().zip(&plain).enumerate() {
            assert!(
                (a - b).abs() <= 1e-13 * b.abs().max(1e-6),
                "coupled {coupled}: y[{i}] fast {a} vs plain {b}"
            );
        }
        // SCR is misaligned by (1e-4, −3e-4): its centroid readings are the beam's less that,
        // its sizes are the beam's; the beam passing on is not shifted (M reads raw).
        let scr = lattice.element_index("SCR").unwrap();
        let (mu, cov) = &tracked[scr];
        assert_eq!(y[4], mu[0] - 1e-4);
        assert_eq!(y[6], mu[2] + 3e-4);
        assert_eq!(y[0], cov[(0, 0)].sqrt());
        let m = lattice.element_index("M").unwrap();
        assert_eq!(y[14], tracked[m].0[0]);
    }
}

#[test]
fn custom_maps_the_moment_plant_cannot_carry_are_config_errors() {
    let identity: Vec<Vec<f64>> = (0..7)
        .map(|i| (0..7).map(|j| if i == j { 1.0 } else { 0.0 }).collect())
        .collect();
    let with = |i: usize, j: usize, v: f64| {
        let mut m = identity.clone();
        m[i][j] = v;
        json!({"type": "custom_transfer_map", "map": m})
    };
    let energy_change = element_error(&with(5, 4, 0.1));
    assert!(energy_change.contains("row 5"), "{energy_change}");
    let tau_feeds_x = element_error(&with(0, 4, 0.1));
    assert!(tau_feeds_x.contains("R[0][4]"), "{tau_feeds_x}");
    let not_affine = element_error(&with(6, 0, 0.1));
    assert!(not_affine.contains("row 6"), "{not_affine}");
    let not_square = element_error(&json!({"type": "custom_transfer_map", "map": [[1.0]]}));
    assert!(not_square.contains("7×7"), "{not_square}");
    // τ may feed τ, and the τ row may read anything.
    element(&with(4, 4, 0.5));
    element(&with(4, 1, 0.5));
}

#[test]
fn space_charge_is_refused_with_a_reason() {
    // (A transverse deflecting cavity is an element; the moment beam refuses it: beam_tdc.rs.)
    let e = element_error(&json!({"type": "space_charge_kick", "length": 1.0}));
    assert!(
        e.contains("space_charge_kick") && e.contains("particle beams"),
        "{e}"
    );
}

#[test]
fn an_undulator_needs_a_positive_period() {
    let e = element_error(&json!({"type": "undulator", "length": 1.0, "period": 0.0}));
    assert!(e.contains("period") && e.contains("> 0"), "{e}");
}

#[test]
fn an_aperture_is_the_identity_on_moments_and_checks_its_limits() {
    let a = element(&json!({"type": "aperture", "x_max": 1e-3, "shape": "elliptical"}));
    let rel = Relativistic::new(1.038e9, &Species::PROTON).unwrap();
    assert_eq!(a.optics().map(&rel), Map7::identity());
    assert!(a.optics().keys().is_empty());
    let e = element_error(&json!({"type": "aperture", "y_max": -1.0}));
    assert!(e.contains("y_max"), "{e}");
    let e = element_error(&json!({"type": "aperture", "shape": "round"}));
    assert!(e.contains("shape"), "{e}");
}
