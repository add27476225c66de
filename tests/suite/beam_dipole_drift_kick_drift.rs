//! The dipole's and rbend's `drift_kick_drift` (Cheetah 0.8.4's Bmad-X bend: linear edge kicks,
//! exact sector body, tilt) against Cheetah on the same particles (tests/data/beam/
//! particles_dipole_drift_kick_drift.json, scripts/fixtures/cheetah_dipole_drift_kick_drift.py):
//! tracked particles to 1e-12, the keys' derivative against torch's autograd of a projection,
//! the particles' derivative against central differences, and the JVP/VJP dot product.

use crate::common;
use diffmpc::beam::optics::Key;
use diffmpc::beam::particles::drift_kick_drift::{
    track_drift_kick_drift, track_drift_kick_drift_jvp, track_drift_kick_drift_vjp, Reference,
};
use diffmpc::beam::particles::{Particle, ParticleBeam, ParticleTracker, TrackingMethod};
use diffmpc::beam::{plant_from_config, Lattice};
use diffmpc::core::config::parse_json;
use diffmpc::Error;
use serde_json::{json, Value};

fn fixture() -> Value {
    let path = format!(
        "{}/tests/data/beam/particles_dipole_drift_kick_drift.json",
        env!("CARGO_MANIFEST_DIR")
    );
    parse_json(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn rows(v: &Value) -> Vec<Particle> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|row| {
            let r: Vec<f64> = row
                .as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap())
                .collect();
            let mut p = [1.0; 7];
            p[..r.len()].copy_from_slice(&r);
            p
        })
        .collect()
}

/// The fixture case as a one-bend line `E` (then a marker), at the fixture's energy.
fn lattice(case: &Value, energy_ev: f64) -> Lattice {
    lattice_with(case, energy_ev, true)
}

/// [`lattice`], without `fint_exit` unless `fint_exit` (it then follows `fint`).
fn lattice_with(case: &Value, energy_ev: f64, fint_exit: bool) -> Lattice {
    let mut element = json!({"name": "E", "type": case["type"]});
    for key in [
        "length",
        "angle",
        "e1",
        "e2",
        "fint",
        "fint_exit",
        "gap",
        "tilt",
    ] {
        if key != "fint_exit" || fint_exit {
            element[key] = case[key].clone();
        }
    }
    Lattice::from_config(&json!({
        "kind": "beamline",
        "species": "electron",
        "energy_ev": energy_ev,
        "beam": {"sigma_x": 1e-3, "sigma_px": 1e-3, "sigma_y": 1e-3, "sigma_py": 1e-3,
                 "sigma_tau": 1e-3, "sigma_p": 1e-3},
        "elements": [element, {"type": "marker", "name": "M"}],
        "inputs": ["E.angle"],
        "measurements": ["M.sigma_x"],
    }))
    .unwrap()
}

fn reference(lattice: &Lattice) -> Reference {
    Reference {
        energy_ev: lattice.rel.energy_ev,
        mass_ev: lattice.species.mass_ev,
        charge_e: lattice.species.charge_e,
    }
}

#[test]
fn dipole_and_rbend_drift_kick_drift_match_cheetah_to_1e_12() {
    let fixture = fixture();
    let energy_ev = fixture["energy_ev"].as_f64().unwrap();
    let incoming = rows(&fixture["particles"]);
    for (c, case) in fixture["cases"].as_array().unwrap().iter().enumerate() {
        let lattice = lattice(case, energy_ev);
        let mut tracker = ParticleTracker::new(&lattice);
        tracker
            .set_method(
                &lattice,
                "E",
                TrackingMethod::DriftKickDrift { num_steps: 1 },
            )
            .unwrap();
        let beam = ParticleBeam::new(incoming.clone(), &lattice.species).unwrap();
        let out = tracker.track(&lattice, &beam, |_, _| {}).unwrap();
        let theirs = rows(&case["particles_out"]);
        let spread: Vec<f64> = (0..6)
            .map(|k| theirs.iter().map(|p| p[k].abs()).fold(0.0, f64::max))
            .collect();
        let mut worst: f64 = 0.0;
        for (n, (a, b)) in out.particles.iter().zip(&theirs).enumerate() {
            for k in 0..6 {
                let err = (a[k] - b[k]).abs() / (b[k].abs() + spread[k]);
                worst = worst.max(err);
                assert!(
                    err <= 1e-12,
                    "case {c} ({}) particle {n}[{k}]: ours {}, Cheetah {} ({err:e})",
                    case["type"],
                    a[k],
                    b[k]
                );
            }
        }
        // The bend acts: the particles differ from a drift's by far more than the tolerance.
        assert!(out
            .particles
            .iter()
            .zip(&incoming)
            .any(|(a, b)| (a[1] - b[1]).abs() > 1e-3 * spread[1]));
        eprintln!("case {c} ({}): worst error {worst:e}", case["type"]);
    }
}

#[test]
fn the_keys_derivative_matches_cheetahs_autograd() {
    let fixture = fixture();
    let energy_ev = fixture["energy_ev"].as_f64().unwrap();
    let incoming = rows(&fixture["particles"]);
    let weights = rows(&fixture["weights"]);
    let mut worst: f64 = 0.0;
    for (c, case) in fixture["cases"].as_array().unwrap().iter().enumerate() {
        let lattice = lattice(case, energy_ev);
        let element = &lattice.elements[0].element;
        let mut bar: Vec<Particle> = weights
            .iter()
            .map(|w| std::array::from_fn(|k| if k < 6 { w[k] } else { 0.0 }))
            .collect();
        let key_bar =
            track_drift_kick_drift_vjp(element, &reference(&lattice), 1, &incoming, &mut bar);
        let keys = element.optics().keys();
        let theirs = &case["projection_gradient"];
        let scale = theirs
            .as_object()
            .unwrap()
            .values()
            .map(|v| v.as_f64().unwrap().abs())
            .fold(0.0, f64::max);
        for (name, key) in [
            ("length", Key::Length),
            ("angle", Key::Angle),
            ("e1", Key::E1),
            ("e2", Key::E2),
            ("fint", Key::Fint),
            ("fint_exit", Key::FintExit),
            ("gap", Key::Gap),
            ("tilt", Key::Tilt),
        ] {
            let ours = key_bar[keys.iter().position(|k| *k == key).unwrap()];
            let expected = theirs[name].as_f64().unwrap();
            let err = (ours - expected).abs() / (expected.abs() + 1e-6 * scale);
            worst = worst.max(err);
            assert!(
                err <= 1e-10,
                "case {c} ({}) ∂s/∂{name}: ours {ours:e}, Cheetah's autograd {expected:e} ({err:e})",
                case["type"]
            );
        }
        // k1 is not read by Cheetah's bend body (refused when non-zero): its cotangent is 0.
        assert_eq!(
            key_bar[keys.iter().position(|k| *k == Key::K1).unwrap()],
            0.0
        );
    }
    eprintln!("key gradients vs Cheetah's autograd: worst relative error {worst:e}");
}

#[test]
fn particle_derivatives_match_central_differences_and_jvp_vjp_agree() {
    let fixture = fixture();
    let energy_ev = fixture["energy_ev"].as_f64().unwrap();
    let incoming = rows(&fixture["particles"]);
    let mut rng = common::Rng(7);
    let (mut worst_fd, mut worst_dot): (f64, f64) = (0.0, 0.0);
    // Each case as given, and with fint_exit following fint (one tangent moving both faces).
    for (case, fint_exit) in fixture["cases"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|c| [(c, true), (c, false)])
    {
        let lattice = lattice_with(case, energy_ev, fint_exit);
        let element = &lattice.elements[0].element;
        let reference = reference(&lattice);
        let spread: [f64; 6] = [1e-3, 1e-3, 1e-3, 8e-4, 5e-4, 2e-3];
        let v: Vec<Particle> = incoming
            .iter()
            .map(|_| {
                std::array::from_fn(|k| {
                    if k < 6 {
                        rng.uniform(-1.0, 1.0) * spread[k]
                    } else {
                        0.0
                    }
                })
            })
            .collect();
        let keys = element.optics().keys();
        let key_dots: Vec<(Key, f64)> = keys
            .iter()
            .filter(|k| **k != Key::K1)
            .map(|k| (*k, rng.uniform(-1.0, 1.0) * 1e-2))
            .collect();
        let mut jv = v.clone();
        track_drift_kick_drift_jvp(element, &reference, 1, &key_dots, &incoming, &mut jv);
        // Central differences along (v, key tangents) together.
        let shifted = |h: f64| {
            let mut l = lattice.clone();
            let optics = l.elements[0].element.optics_mut();
            for &(key, d) in &key_dots {
                let value = optics.get(key);
                optics.set(key, value + h * d);
            }
            let mut x: Vec<Particle> = incoming
                .iter()
                .zip(&v)
                .map(|(p, d)| std::array::from_fn(|k| p[k] + h * d[k]))
                .collect();
            track_drift_kick_drift(&l.elements[0].element, &reference, 1, &mut x).unwrap();
            x
        };
        // Rounding of the differences, not truncation, limits smaller steps.
        let h = 1e-5;
        let (plus, minus) = (shifted(h), shifted(-h));
        for k in 0..6 {
            let fd: Vec<f64> = plus
                .iter()
                .zip(&minus)
                .map(|(a, b)| (a[k] - b[k]) / (2.0 * h))
                .collect();
            let scale = fd.iter().fold(0.0_f64, |m, x| m.max(x.abs()));
            for (n, (a, b)) in jv.iter().zip(&fd).enumerate() {
                let err = (a[k] - b).abs() / scale;
                worst_fd = worst_fd.max(err);
                assert!(
                    err <= 1e-6,
                    "{} particle {n}[{k}]: JVP {:e}, central difference {b:e} ({err:e})",
                    case["type"],
                    a[k]
                );
            }
        }
        // ⟨ȳ, J v⟩ = ⟨Jᵀ ȳ, v⟩ over particles and keys.
        let y_bar: Vec<Particle> = incoming
            .iter()
            .map(|_| {
                std::array::from_fn(|k| {
                    if k < 6 {
                        rng.uniform(-1.0, 1.0) / spread[k]
                    } else {
                        0.0
                    }
                })
            })
            .collect();
        let mut back = y_bar.clone();
        let key_bar = track_drift_kick_drift_vjp(element, &reference, 1, &incoming, &mut back);
        let dot = |a: &[Particle], b: &[Particle]| -> (f64, f64) {
            a.iter().zip(b).fold((0.0, 0.0), |(s, m), (p, q)| {
                let t: f64 = (0..6).map(|k| p[k] * q[k]).sum();
                let u: f64 = (0..6).map(|k| (p[k] * q[k]).abs()).sum();
                (s + t, m + u)
            })
        };
        let (lhs, magnitude) = dot(&y_bar, &jv);
        let mut rhs = dot(&back, &v).0;
        for &(key, d) in &key_dots {
            rhs += key_bar[keys.iter().position(|k| *k == key).unwrap()] * d;
        }
        let err = (lhs - rhs).abs() / magnitude;
        worst_dot = worst_dot.max(err);
        assert!(
            err <= 1e-12,
            "{}: ⟨ȳ, Jv⟩ = {lhs:e}, ⟨Jᵀȳ, v⟩ = {rhs:e} ({err:e})",
            case["type"]
        );
    }
    eprintln!(
        "JVP vs central differences: worst {worst_fd:e}; dot-product identity: worst {worst_dot:e}"
    );
}

#[test]
fn a_particle_plant_tracks_its_bends_with_drift_kick_drift_and_refuses_k1() {
    let path = format!("{}/data/ipf/plant.json", env!("CARGO_MANIFEST_DIR"));
    let mut config = parse_json(&std::fs::read_to_string(path).unwrap()).unwrap();
    let beam = config["beam"].as_object_mut().unwrap();
    beam.insert("kind".into(), json!("particles"));
    beam.insert("count".into(), json!(300));
    beam.insert("tracking".into(), json!("drift_kick_drift"));
    let lattice = Lattice::from_config(&config).unwrap();
    let plant = diffmpc::beam::particles::plant::ParticlePlant::new(lattice.clone()).unwrap();
    let b1 = lattice.element_index("B1").unwrap();
    assert_eq!(
        plant.tracker().methods[b1],
        TrackingMethod::DriftKickDrift { num_steps: 1 }
    );
    let mut plant = plant_from_config(&config).unwrap();
    let (u, theta) = (plant.nominal_input(), plant.nominal_theta());
    let mut y = vec![0.0; plant.dims().ny];
    plant.step(&[], &u, &theta, &mut [], &mut y).unwrap();
    assert!(y.iter().all(|v| v.is_finite()));
    // A combined-function bend: Cheetah's bend body would drop k1; refused, naming the element.
    let mut with_k1 = config.clone();
    with_k1["beam"].as_object_mut().unwrap().remove("tracking");
    with_k1["beam"]["tracking_elements"] = json!({"B1": "drift_kick_drift"});
    with_k1["elements"][b1]["k1"] = json!(0.4);
    match plant_from_config(&with_k1) {
        Err(Error::Config(m)) => assert!(m.contains("B1") && m.contains("k1"), "{m}"),
        other => panic!("expected a config error, got {:?}", other.map(|_| ())),
    }
}
