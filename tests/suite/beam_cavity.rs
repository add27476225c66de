//! The cavity (issue 15): energy as a tracked quantity.
//!
//! - the map and dR/d(length, voltage, phase, frequency, E) against Cheetah 0.8.4's
//!   `first_order_transfer_map` and its torch-autograd Jacobian, and the moments and energy
//!   after `Cavity.track` with their Jacobian in the four keys (`tests/data/beam/cheetah_cavity.json`,
//!   generator `scripts/fixtures/cheetah_cavity.py`: standing and traveling wave, protons and
//!   electrons, on crest, off crest, decelerating, voltages from 50 kV to 30 MV);
//! - drift–quad–cavity–drift–quad–screen lines: moments and energy after every element against
//!   Cheetah's ParameterBeam, and the screen moments' Jacobian in the cavity keys and both k1
//!   (through the downstream energy) against autograd;
//! - every element's dR/dE against central differences in the energy;
//! - the plant through a cavity followed by energy-dependent elements (dipole dispersion,
//!   undulator, solenoid): JVP columns vs central differences, VJP rows vs JVP, Taylor order 2,
//!   the dot-product identity; and the moments' reference (Lattice::track) equals the plant.

use diffmpc::beam::element::{Element, Key};
use diffmpc::beam::species::{Relativistic, Species};
use diffmpc::beam::tracking;
use diffmpc::beam::{BeamlinePlant, Lattice, Map7, Vec7};
use diffmpc::core::config::{parse_json, ConfigObject};
use diffmpc::Plant;

use crate::support::beam_jacobian;
use beam_jacobian::{check_against_central_differences, eval};
use serde_json::{json, Value};

fn fixture() -> Value {
    let path = format!(
        "{}/tests/data/beam/cheetah_cavity.json",
        env!("CARGO_MANIFEST_DIR")
    );
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
    parse_json(&text).unwrap()
}

fn matrix(v: &Value) -> Map7 {
    Map7::from_fn(|i, j| v[i][j].as_f64().unwrap())
}

fn vector(v: &Value) -> Vec7 {
    Vec7::from_fn(|i, _| v[i].as_f64().unwrap())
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

fn cavity_config(case: &Value) -> Value {
    let k = &case["keys"];
    json!({"type": "cavity", "name": "C", "length": k["length"], "voltage": k["voltage"],
           "phase": k["phase"], "frequency": k["frequency"], "cavity_type": case["cavity_type"]})
}

/// The worst relative error of a τ-row/column derivative entry against Cheetah's autograd
/// seen by [`assert_close`] (see [`TAU_TOLERANCE`]).
static WORST_TAU: std::sync::Mutex<f64> = std::sync::Mutex::new(0.0);

/// Entries in τ's row or column (R55, and the moments' τ entries through R55, T566, T556, T555)
/// are where Cheetah's float64 expressions cancel: R55's numerator is O(dγ²), T566's, T556's and
/// T555's O(dγ), O(dγ²), O(dγ³), each divided by the same power of dγ. diffmpc evaluates the
/// same quotients with the powers of dγ cancelled exactly (src/beam/cavity.rs), and is checked
/// against 60-digit values (`r55_exact`, `tau_exact` from mpmath in the generator) to 1e-12:
/// measured 2.4e-15 (R55 derivatives) and 2.0e-13 (mean τ derivatives, column scale). Against
/// Cheetah's own float64 numbers those entries then differ by Cheetah's rounding: measured worst
/// 6.7e-6 of the matrix scale for derivatives (d cov[4][4]/df, 150 MeV electrons off crest; e.g.
/// alone[8] d μτ/dV at 60 digits 4.0351362224832808e-12, ours 4.035136222483273e-12, Cheetah
/// 4.03513620645217e-12) and 9.2e-9 for values (R55 of alone[8]: Cheetah 0.9977486470542786,
/// 60 digits and ours 0.9977486470990358). Every other entry is held to 1e-12 against Cheetah.
const TAU_TOLERANCE: f64 = 1e-5;
const TAU_VALUE_TOLERANCE: f64 = 2e-8;

/// |a − b| ≤ tol · scale for every entry, scale = max |b| over the matrix (or 1e-300); with
/// `tau`, entries in τ's row or column (index 4) are held to [`TAU_TOLERANCE`] instead.
fn assert_close_tau(a: &Map7, b: &Map7, tol: f64, tau: bool, what: &str) -> f64 {
    let scale = b.iter().fold(0.0f64, |m, x| m.max(x.abs())).max(1e-300);
    let (mut err, mut at) = (0.0f64, (0, 0));
    for i in 0..7 {
        for j in 0..7 {
            let e = (a[(i, j)] - b[(i, j)]).abs() / scale;
            if tau && (i == 4 || j == 4) {
                {
                    let mut w = WORST_TAU.lock().unwrap_or_else(|p| p.into_inner());
                    *w = w.max(e);
                }
                assert!(
                    e <= TAU_TOLERANCE,
                    "{what}: τ entry ({i}, {j}): relative error {e:e}: ours {} vs cheetah {}",
                    a[(i, j)],
                    b[(i, j)]
                );
                continue;
            }
            if e > err {
                (err, at) = (e, (i, j));
            }
        }
    }
    assert!(
        err <= tol,
        "{what}: relative error {err:e} at {at:?}: ours {} vs cheetah {} (scale {scale:e})",
        a[at],
        b[at]
    );
    err
}

/// Moments compared entry by entry on their natural scale: mu_i against σ_i (and 1 for the
/// affine 1), cov_ij against σ_i σ_j of the reference.
fn assert_moments(
    mu: &Vec7,
    cov: &Map7,
    mu_ref: &Vec7,
    cov_ref: &Map7,
    tol: f64,
    what: &str,
) -> f64 {
    // Cheetah's cavity sets C44 to T566 C55² + … (not a variance): |C44| and |C_ij| keep the
    // scale meaningful.
    let sigma = |i: usize| {
        if i == 6 {
            1.0
        } else {
            cov_ref[(i, i)].abs().sqrt()
        }
    };
    let mut worst = 0.0f64;
    for i in 0..7 {
        let e = (mu[i] - mu_ref[i]).abs() / sigma(i).max(mu_ref[i].abs()).max(1e-300);
        let tol_i = if i == 4 {
            tol.max(TAU_VALUE_TOLERANCE)
        } else {
            tol
        };
        assert!(
            e <= tol_i,
            "{what}: mu[{i}] {} vs {} ({e:e})",
            mu[i],
            mu_ref[i]
        );
        worst = worst.max(e);
        for j in 0..7 {
            let s = (sigma(i) * sigma(j)).max(cov_ref[(i, j)].abs()).max(1e-300);
            let e = (cov[(i, j)] - cov_ref[(i, j)]).abs() / s;
            let tol_ij = if i == 4 || j == 4 {
                tol.max(TAU_VALUE_TOLERANCE)
            } else {
                tol
            };
            assert!(
                e <= tol_ij,
                "{what}: cov[{i}][{j}] {} vs {} ({e:e})",
                cov[(i, j)],
                cov_ref[(i, j)]
            );
            worst = worst.max(e);
        }
    }
    worst
}

fn beam_config(case: &Value) -> Value {
    case["beam"].clone()
}

#[test]
fn cavity_maps_and_their_derivatives_match_cheetah_to_1e_12() {
    let data = fixture();
    let mut worst = 0.0f64;
    let mut worst_r55 = 0.0f64;
    let mut kinds = std::collections::HashSet::new();
    for (n, case) in data["alone"].as_array().unwrap().iter().enumerate() {
        let e = element(&cavity_config(case));
        let rel = Relativistic::new(
            case["energy_ev"].as_f64().unwrap(),
            &species(case["species"].as_str().unwrap()),
        )
        .unwrap();
        let what = format!("alone[{n}] {} {}", case["cavity_type"], case["regime"]);
        kinds.insert((case["cavity_type"].to_string(), case["regime"].to_string()));
        let optics = e.optics();
        worst = worst.max(assert_close_tau(
            &optics.map(&rel),
            &matrix(&case["map"]),
            1e-12,
            true,
            &what,
        ));
        let exact = &case["r55_exact"];
        let standing = !exact.is_null();
        if standing {
            let r55 = optics.map(&rel)[(4, 4)];
            let want = exact["value"].as_f64().unwrap();
            assert!(
                (r55 - want).abs() <= 1e-14 * want.abs(),
                "{what}: R55 {r55} vs {want}"
            );
        }
        let mut check = |ours: Map7, name: &str| {
            let want = matrix(&case["map_derivatives"][name]);
            worst = worst.max(assert_close_tau(
                &ours,
                &want,
                1e-12,
                standing,
                &format!("{what} dR/d{name}"),
            ));
            if standing {
                // R55's derivative against the 60-digit value.
                let want = exact[name].as_f64().unwrap();
                let got = ours[(4, 4)];
                // On a proton's crest (φ = 180°) R55 − 1 ∝ tan φ is 0 at 60 digits, but float64
                // tan φ is −1.2e-16: the derivatives other than the phase's are then
                // O(1e-16 · (dR55/dφ) / key), which the floor allows.
                let value = match name {
                    "energy" => case["energy_ev"].as_f64().unwrap() - rel.mass_ev,
                    key => case["keys"][key].as_f64().unwrap(),
                };
                let d_phi = exact["phase"].as_f64().unwrap() * 180.0 / std::f64::consts::PI;
                let floor = if want == 0.0 {
                    1e-14 * (d_phi / value).abs()
                } else {
                    0.0
                };
                assert!(
                    (got - want).abs() <= 1e-12 * want.abs() + floor,
                    "{what}: dR55/d{name} {got} vs {want} (60 digits)"
                );
                if want != 0.0 {
                    worst_r55 = worst_r55.max((got - want).abs() / want.abs());
                }
            }
        };
        for key in [Key::Length, Key::Voltage, Key::Phase, Key::Frequency] {
            check(optics.map_derivative(&rel, key), key.name());
        }
        check(optics.map_energy_derivative(&rel), "energy");
    }
    eprintln!("worst dR55 error vs 60 digits: {worst_r55:e}");
    assert_eq!(kinds.len(), 6, "both cavity types in all three regimes");
    eprintln!("worst cavity map/derivative error vs Cheetah: {worst:e}");
}

fn alone_lattice(case: &Value) -> Lattice {
    Lattice::from_config(&json!({
        "kind": "beamline", "species": case["species"], "energy_ev": case["energy_ev"],
        "beam": beam_config(case),
        "elements": [cavity_config(case)],
        "inputs": ["C.length", "C.voltage", "C.phase", "C.frequency"],
        "measurements": ["C.sigma_x"],
    }))
    .unwrap()
}

#[test]
fn a_cavity_tracks_moments_and_energy_as_cheetah_with_the_same_jacobian() {
    let data = fixture();
    let (mut worst, mut worst_jacobian, mut worst_exact) = (0.0f64, 0.0f64, 0.0f64);
    for (n, case) in data["alone"].as_array().unwrap().iter().enumerate() {
        let what = format!("alone[{n}] {} {}", case["cavity_type"], case["regime"]);
        let lattice = alone_lattice(case);
        let t = lattice.track_energy().unwrap();
        let (mu_ref, cov_ref) = (vector(&case["out_mu"]), matrix(&case["out_cov"]));
        worst = worst.max(assert_moments(
            &t.mu[1], &t.cov[1], &mu_ref, &cov_ref, 1e-12, &what,
        ));
        let e_ref = case["out_energy"].as_f64().unwrap();
        assert!(
            (t.rel[1].energy_ev - e_ref).abs() <= 1e-15 * e_ref,
            "{what}: energy"
        );
        // d(mu, cov, E)/d(key) by the forward sweep against Cheetah's autograd.
        for key in [Key::Length, Key::Voltage, Key::Phase, Key::Frequency] {
            let dots = vec![vec![(key, 1.0)]];
            let s = tracking::tangent_states(&lattice, &t, &dots, &(Vec7::zeros(), Map7::zeros()));
            let (mu_d, cov_d, e_d) = s[0];
            let col = &case["out_jacobian"][key.name()];
            let want: Vec<f64> = col
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap())
                .collect();
            let mu_w = Vec7::from_fn(|i, _| want[i]);
            let cov_w = Map7::from_fn(|i, j| want[7 + 7 * i + j]);
            let w = &format!("{what} d/d{}", key.name());
            worst_jacobian = worst_jacobian.max(assert_close_tau(
                &Map7::from_fn(|i, j| if j == 0 { mu_d[i] } else { 0.0 }),
                &Map7::from_fn(|i, j| if j == 0 { mu_w[i] } else { 0.0 }),
                1e-12,
                true,
                &format!("{w} mu"),
            ));
            worst_jacobian = worst_jacobian.max(assert_close_tau(
                &cov_d,
                &cov_w,
                1e-12,
                true,
                &format!("{w} cov"),
            ));
            let exact = &case["tau_exact"];
            if !exact.is_null() {
                let mu_scale = mu_w.iter().fold(0.0f64, |m, x| m.max(x.abs()));
                let cov_scale = cov_w.iter().fold(0.0f64, |m, x| m.max(x.abs()));
                for (got, what_exact, scale) in [
                    (mu_d[4], "mu_tau", mu_scale),
                    (cov_d[(4, 4)], "cov_tau_tau", cov_scale),
                ] {
                    let want = exact[what_exact][key.name()].as_f64().unwrap();
                    let err = (got - want).abs() / scale.max(1e-300);
                    // Relative to the column's scale, as every comparison here: an entry far
                    // below it (d μτ/df on crest, 1e-21 beside d μp/df) keeps the cancellation
                    // of Cheetah's T55x expressions, which this code evaluates as they are.
                    let floor = 1e-12 * scale;
                    assert!(
                        (got - want).abs() <= 1e-12 * want.abs() + floor,
                        "{w}: {what_exact} derivative {got} vs {want} at 60 digits ({err:e})"
                    );
                    worst_exact = worst_exact.max(err);
                }
            }
            let e_w = want[56];
            assert!(
                (e_d - e_w).abs() <= 1e-12 * e_w.abs().max(1e-300) + 1e-300,
                "{w} energy: {e_d} vs {e_w}"
            );
        }
    }
    eprintln!(
        "worst moments error {worst:e}, worst Jacobian error {worst_jacobian:e} vs Cheetah (τ entries {:e}); τ moments' derivatives vs 60 digits {worst_exact:e}",
        *WORST_TAU.lock().unwrap_or_else(|p| p.into_inner())
    );
}

fn line_config(case: &Value) -> Value {
    json!({
        "kind": "beamline", "species": case["species"], "energy_ev": case["energy_ev"],
        "beam": beam_config(case),
        "elements": [
            {"type": "drift", "name": "D1", "length": case["drift_lengths"][0]},
            {"type": "quadrupole", "name": "Q1", "length": 0.2, "k1": case["k1"][0]},
            cavity_config(case),
            {"type": "drift", "name": "D2", "length": case["drift_lengths"][1]},
            {"type": "quadrupole", "name": "Q2", "length": 0.25, "k1": case["k1"][1]},
            {"type": "screen", "name": "SCR"}
        ],
        "inputs": ["C.length", "C.voltage", "C.phase", "C.frequency", "Q1.k1", "Q2.k1"],
        "measurements": ["SCR.sigma_x", "SCR.sigma_y", "SCR.mu_x", "SCR.cov_x_px", "Q1.sigma_x"],
    })
}

#[test]
fn lines_with_a_cavity_match_cheetah_after_every_element_and_in_their_jacobian() {
    let data = fixture();
    let (mut worst, mut worst_jacobian) = (0.0f64, 0.0f64);
    for (n, case) in data["lines"].as_array().unwrap().iter().enumerate() {
        let what = format!("lines[{n}] {} {}", case["cavity_type"], case["regime"]);
        let lattice = Lattice::from_config(&line_config(case)).unwrap();
        let t = lattice.track_energy().unwrap();
        for (e, after) in case["after"].as_array().unwrap().iter().enumerate() {
            let w = format!("{what} after element {e}");
            worst = worst.max(assert_moments(
                &t.mu[e + 1],
                &t.cov[e + 1],
                &vector(&after["mu"]),
                &matrix(&after["cov"]),
                1e-12,
                &w,
            ));
            let e_ref = after["energy"].as_f64().unwrap();
            assert!(
                (t.rel[e + 1].energy_ev - e_ref).abs() <= 1e-15 * e_ref,
                "{w}: energy"
            );
        }
        let screen = 5;
        for (name, element, key) in [
            ("C.length", 2, Key::Length),
            ("C.voltage", 2, Key::Voltage),
            ("C.phase", 2, Key::Phase),
            ("C.frequency", 2, Key::Frequency),
            ("Q1.k1", 1, Key::K1),
            ("Q2.k1", 4, Key::K1),
        ] {
            let mut dots = vec![vec![]; 6];
            dots[element] = vec![(key, 1.0)];
            let s = tracking::tangent_states(&lattice, &t, &dots, &(Vec7::zeros(), Map7::zeros()));
            let (mu_d, cov_d, e_d) = s[screen];
            let want: Vec<f64> = case["screen_jacobian"][name]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap())
                .collect();
            let w = format!("{what} d(screen)/d{name}");
            worst_jacobian = worst_jacobian.max(assert_close_tau(
                &Map7::from_fn(|i, j| if j == 0 { mu_d[i] } else { 0.0 }),
                &Map7::from_fn(|i, j| if j == 0 { want[i] } else { 0.0 }),
                1e-12,
                true,
                &format!("{w} mu"),
            ));
            worst_jacobian = worst_jacobian.max(assert_close_tau(
                &cov_d,
                &Map7::from_fn(|i, j| want[7 + 7 * i + j]),
                1e-12,
                true,
                &format!("{w} cov"),
            ));
            assert!(
                (e_d - want[56]).abs() <= 1e-12 * want[56].abs() + 1e-300,
                "{w} energy: {e_d} vs {}",
                want[56]
            );
        }
    }
    eprintln!(
        "lines: worst moments error {worst:e}, worst Jacobian error {worst_jacobian:e} (τ entries {:e})",
        *WORST_TAU.lock().unwrap_or_else(|p| p.into_inner())
    );
}

#[test]
fn every_element_map_energy_derivative_matches_central_differences() {
    let configs = [
        json!({"type": "drift", "length": 1.3}),
        json!({"type": "quadrupole", "length": 0.3, "k1": 4.0, "tilt": 0.1, "misalignment": [1e-3, -2e-3]}),
        json!({"type": "dipole", "length": 0.8, "angle": 0.2, "k1": 0.3, "e1": 0.05, "e2": -0.04,
               "fint": 0.4, "gap": 0.02, "tilt": 0.05}),
        json!({"type": "rbend", "length": 0.8, "angle": 0.2}),
        json!({"type": "horizontal_corrector", "length": 0.1, "angle": 1e-3}),
        json!({"type": "combined_corrector", "length": 0.1, "horizontal_angle": 1e-3}),
        json!({"type": "solenoid", "length": 0.5, "k": 1.2, "misalignment": [1e-3, 2e-3]}),
        json!({"type": "sextupole", "length": 0.2, "k2": 5.0}),
        json!({"type": "undulator", "length": 1.5, "period": 0.03, "kx": 1.2, "ky": 0.4}),
        json!({"type": "cavity", "length": 1.0, "voltage": 2e7, "phase": 20.0, "frequency": 1.3e9}),
        json!({"type": "cavity", "length": 1.0, "voltage": 2e7, "phase": -30.0, "frequency": 3e9,
               "cavity_type": "traveling_wave"}),
        json!({"type": "marker"}),
    ];
    for sp in [Species::ELECTRON, Species::PROTON] {
        let energy = if sp == Species::ELECTRON {
            8e7
        } else {
            sp.mass_ev + 1e8
        };
        for config in &configs {
            let e = element(config);
            let rel = Relativistic::new(energy, &sp).unwrap();
            let d = e.optics().map_energy_derivative(&rel);
            let h = 1e-6 * (energy - sp.mass_ev);
            let plus = e.optics().map(&Relativistic::new(energy + h, &sp).unwrap());
            let minus = e.optics().map(&Relativistic::new(energy - h, &sp).unwrap());
            let fd = (plus - minus) / (2.0 * h);
            let scale = fd.iter().fold(0.0f64, |m, x| m.max(x.abs()));
            let err = (d - fd).iter().fold(0.0f64, |m, x| m.max(x.abs()));
            assert!(
                err <= 1e-6 * scale + 1e-300,
                "{config}: dR/dE {d} vs central difference {fd} (|Δ| {err:e})"
            );
            if !matches!(e, Element::Marker(_)) {
                assert!(scale > 0.0, "{config}: the map does not read the energy?");
            }
        }
    }
}

/// A cavity followed by elements whose transverse maps read the energy (dispersion, undulator
/// focusing, solenoid), so x and y see the energy gain and its derivative.
fn plant_line(kind: &str) -> Value {
    let mut measurements = vec![];
    for at in ["B", "SCR"] {
        for q in [
            "sigma_x", "sigma_px", "sigma_y", "sigma_py", "mu_x", "mu_px", "mu_y", "mu_py",
            "cov_x_px", "cov_y_py",
        ] {
            measurements.push(format!("{at}.{q}"));
        }
    }
    json!({
        "kind": "beamline", "species": "electron", "energy_ev": 8e7,
        "beam": {"sigma_x": 1e-3, "sigma_px": 2e-4, "sigma_y": 8e-4, "sigma_py": 1.5e-4,
                 "sigma_tau": 3e-4, "sigma_p": 1e-3, "mu_x": 2e-4, "mu_px": -1e-5,
                 "mu_y": -1e-4, "mu_py": 2e-5, "mu_tau": 1e-4, "mu_p": 2e-4,
                 "cov_x_px": 5e-8, "cov_tau_p": 6e-8, "cov_x_p": 1e-7},
        "elements": [
            {"type": "drift", "name": "D1", "length": 0.5},
            {"type": "quadrupole", "name": "Q1", "length": 0.2, "k1": 3.0},
            {"type": "cavity", "name": "C", "length": 1.0, "voltage": 3e7, "phase": 25.0,
             "frequency": 1.3e9, "cavity_type": kind},
            {"type": "dipole", "name": "B", "length": 0.6, "angle": 0.15, "e1": 0.03},
            {"type": "undulator", "name": "U", "length": 1.0, "period": 0.03, "kx": 1.0, "ky": 0.5},
            {"type": "solenoid", "name": "S", "length": 0.4, "k": 0.8},
            {"type": "quadrupole", "name": "Q2", "length": 0.25, "k1": -2.0},
            {"type": "screen", "name": "SCR"}
        ],
        "inputs": ["C.voltage", "C.phase", "C.frequency", "C.length", "Q1.k1", "Q2.k1", "B.angle"],
        "parameters": ["beam.sigma_p", "beam.mu_p", "beam.mu_tau", "beam.cov_tau_p", "beam.sigma_x"],
        "measurements": measurements,
    })
}

fn step_for(value: f64, name: &str) -> f64 {
    let scale = if name.starts_with("beam.cov") {
        1e-7
    } else if name.starts_with("beam.") || name.contains("angle") {
        1e-3
    } else if name.ends_with("voltage") {
        1e6
    } else if name.ends_with("frequency") {
        1e8
    } else {
        1.0
    };
    1e-5 * value.abs().max(scale)
}

#[test]
fn plant_gradients_through_a_cavity_match_central_differences() {
    for kind in ["standing_wave", "traveling_wave"] {
        let mut plant = BeamlinePlant::from_config(&plant_line(kind)).unwrap();
        assert!(plant.carries_energy());
        check_against_central_differences(&mut plant, step_for, kind);
    }
}

#[test]
fn vjp_and_jvp_through_a_cavity_satisfy_the_dot_product_identity_and_taylor_order_2() {
    for kind in ["standing_wave", "traveling_wave"] {
        let mut plant = BeamlinePlant::from_config(&plant_line(kind)).unwrap();
        let dims = plant.dims();
        let names: Vec<String> = plant
            .input_names()
            .into_iter()
            .chain(plant.parameter_names())
            .collect();
        let (u, theta) = (plant.nominal_input(), plant.nominal_theta());
        let x: Vec<f64> = u.iter().chain(&theta).copied().collect();
        let mut seed = 0x5eed_u64;
        let mut uniform = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((seed >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
        };
        let v: Vec<f64> = x
            .iter()
            .zip(&names)
            .map(|(xk, n)| (0.5 + 0.5 * uniform().abs()) * step_for(*xk, n) * 1e3)
            .collect();
        let y_bar: Vec<f64> = (0..dims.ny).map(|_| uniform()).collect();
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
        let lhs = dot(&y_bar, &jv);
        let rhs = dot(&u_bar, &v[..dims.nu]) + dot(&theta_bar, &v[dims.nu..]);
        let terms: f64 = y_bar.iter().zip(&jv).map(|(a, b)| (a * b).abs()).sum();
        assert!(
            (lhs - rhs).abs() <= 1e-12 * terms,
            "{kind}: ⟨ȳ, J v⟩ = {lhs} vs ⟨Jᵀȳ, v⟩ = {rhs} (relative {:e})",
            (lhs - rhs).abs() / terms
        );
        // Taylor: |w·(y(x + t v) − y(x) − t J v)| falls by 4 per halving of t.
        let y0 = eval(&mut plant, &u, &theta);
        let mut remainder = |t: f64| -> f64 {
            let xt: Vec<f64> = x.iter().zip(&v).map(|(a, b)| a + t * b).collect();
            let yt = eval(&mut plant, &xt[..dims.nu], &xt[dims.nu..]);
            yt.iter()
                .zip(&y0)
                .zip(&jv)
                .zip(&y_bar)
                .map(|(((a, b), d), w)| w * (a - b - t * d))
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
        assert!(
            ratios.iter().all(|r| (3.5..4.5).contains(r)),
            "{kind}: remainder ratios {ratios:?}"
        );
    }
}

#[test]
fn the_plant_through_a_cavity_equals_the_reference_propagation_and_its_jacobian() {
    let config = plant_line("standing_wave");
    let mut plant = BeamlinePlant::from_config(&config).unwrap();
    let (u, theta) = (plant.nominal_input(), plant.nominal_theta());
    let y = eval(&mut plant, &u, &theta);
    let lattice = Lattice::from_config(&config).unwrap();
    let plain = lattice.measure(&lattice.track().unwrap());
    assert_eq!(y, plain);
    // The energy at the screen is the entrance energy plus the cavity's gain, −q V cos φ.
    let t = lattice.track_energy().unwrap();
    let gain = 3e7 * 25f64.to_radians().cos();
    assert!((t.rel.last().unwrap().energy_ev - (8e7 + gain)).abs() < 1e-7);
    // The Jacobian rows equal the VJPs.
    let dims = plant.dims();
    let mut j_u = vec![0.0; dims.ny * dims.nu];
    let mut j_theta = vec![0.0; dims.ny * dims.ntheta];
    plant.jacobian(&u, &theta, &mut j_u, &mut j_theta).unwrap();
    for i in [0, 7, 13] {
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
        assert_eq!(&j_u[i * dims.nu..(i + 1) * dims.nu], &u_bar[..]);
        assert_eq!(
            &j_theta[i * dims.ntheta..(i + 1) * dims.ntheta],
            &theta_bar[..]
        );
    }
}

#[test]
fn a_zero_voltage_cavity_is_its_first_order_map_as_in_cheetah() {
    // Cheetah skips inactive elements' track: R alone, energy and τ/p untouched beyond R.
    let mut config = plant_line("standing_wave");
    config["elements"][2]["voltage"] = json!(0.0);
    let lattice = Lattice::from_config(&config).unwrap();
    let t = lattice.track_energy().unwrap();
    let c = &lattice.elements[2].element;
    let r = c.optics().map(&t.rel[2]);
    assert_eq!(t.mu[3], r * t.mu[2]);
    assert_eq!(t.rel[3], t.rel[2]);
}

#[test]
fn cavity_config_errors_name_the_key() {
    let error = |config: Value| -> String {
        let mut obj = ConfigObject::new("X", &config).unwrap();
        let type_name = obj.required_str("type").unwrap();
        match Element::from_config(type_name, &mut obj) {
            Ok(_) => panic!("{config} was accepted"),
            Err(e) => e.to_string(),
        }
    };
    let e = error(json!({"type": "cavity", "length": 0.0, "voltage": 1e6}));
    assert!(e.contains("length") && e.contains("> 0"), "{e}");
    let e = error(json!({"type": "cavity", "length": 1.0, "cavity_type": "sideways"}));
    assert!(
        e.contains("cavity_type") && e.contains("standing_wave"),
        "{e}"
    );
    // A decelerating cavity that would stop the beam is a runtime error naming it.
    let mut config = plant_line("standing_wave");
    config["elements"][2]["voltage"] = json!(1e9);
    config["elements"][2]["phase"] = json!(180.0);
    let mut plant = BeamlinePlant::from_config(&config).unwrap();
    let (u, theta) = (plant.nominal_input(), plant.nominal_theta());
    let mut y = vec![0.0; plant.dims().ny];
    let e = plant
        .step(&[], &u, &theta, &mut [], &mut y)
        .unwrap_err()
        .to_string();
    assert!(e.contains("cavity C") && e.contains("rest energy"), "{e}");
}

#[test]
fn cheetah_json_and_elegant_rfca_cavities_import_and_track_as_cheetah() {
    // tests/data/beam/cavity.lte read by Cheetah's Segment.from_elegant (RFCA, RFCW: phase −90°)
    // and written by to_lattice_json; both files read here must track as Cheetah did.
    let data = fixture();
    let imported = &data["imported"];
    let dir = format!("{}/tests/data/beam", env!("CARGO_MANIFEST_DIR"));
    // Cheetah lower-cases Elegant's names; diffmpc's Elegant reader keeps them as written.
    for (lattice, q1, q2) in [
        (
            json!({"format": "cheetah_json", "file": format!("{dir}/cavity_cheetah_lattice.json")}),
            "q1",
            "q2",
        ),
        (
            json!({"format": "elegant", "file": format!("{dir}/cavity.lte"), "line": "CAVLINE"}),
            "Q1",
            "Q2",
        ),
    ] {
        let config = json!({
            "kind": "beamline", "species": "electron", "energy_ev": imported["energy_ev"],
            "beam": imported["beam"], "lattice": lattice,
            "inputs": [format!("{q1}.k1")], "measurements": [format!("{q2}.sigma_x")],
        });
        let format = config["lattice"]["format"].as_str().unwrap().to_string();
        let lattice = Lattice::from_config(&config).unwrap_or_else(|e| panic!("{format}: {e}"));
        let t = lattice.track_energy().unwrap();
        let after = imported["after"].as_array().unwrap();
        assert_eq!(lattice.elements.len(), after.len());
        for (e, a) in after.iter().enumerate() {
            let w = format!("{format} after {}", a["name"]);
            assert_eq!(
                lattice.elements[e].name.to_lowercase(),
                a["name"].as_str().unwrap(),
                "{w}"
            );
            assert_moments(
                &t.mu[e + 1],
                &t.cov[e + 1],
                &vector(&a["mu"]),
                &matrix(&a["cov"]),
                1e-12,
                &w,
            );
            let e_ref = a["energy"].as_f64().unwrap();
            assert!(
                (t.rel[e + 1].energy_ev - e_ref).abs() <= 1e-15 * e_ref,
                "{w}: energy"
            );
        }
        // Elegant's 80° is 10° before Cheetah's crest: the gain is V cos 10°.
        let gain = t.rel[3].energy_ev - t.rel[2].energy_ev;
        assert!(
            (gain - 2.5e7 * 10f64.to_radians().cos()).abs() < 1e-6,
            "{gain}"
        );
    }
}
