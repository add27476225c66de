//! Dipole (and rbend) `second_order` tracking against Cheetah 0.8.4 on the same particles
//! (`tests/data/beam/particles_dipole_second_order.json`, made by
//! `scripts/fixtures/cheetah_dipole_second_order.py`): T and the tracked particles to 1e-12;
//! dT/d(key) of every dipole key and the tracker's VJP against central differences.

use diffmpc::beam::lattice::Path;
use diffmpc::beam::optics::Key;
use diffmpc::beam::particles::second_order::{
    second_order_tensor, second_order_tensor_derivative, Tensor7,
};
use diffmpc::beam::particles::tracker::ParticleMeasurement;
use diffmpc::beam::particles::{Particle, ParticleBeam, ParticleTracker, TrackingMethod};
use diffmpc::beam::Lattice;
use diffmpc::core::config::parse_json;
use serde_json::{json, Value};

const KEYS: [&str; 9] = [
    "length",
    "angle",
    "k1",
    "e1",
    "e2",
    "fint",
    "fint_exit",
    "gap",
    "tilt",
];

fn fixture() -> Value {
    let path = format!(
        "{}/tests/data/beam/particles_dipole_second_order.json",
        env!("CARGO_MANIFEST_DIR")
    );
    parse_json(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn particles(v: &Value) -> Vec<Particle> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|r| {
            let r: Vec<f64> = r
                .as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap())
                .collect();
            r.try_into().unwrap()
        })
        .collect()
}

fn tensor(v: &Value) -> Tensor7 {
    std::array::from_fn(|i| {
        std::array::from_fn(|j| std::array::from_fn(|k| v[i][j][k].as_f64().unwrap()))
    })
}

/// The case's bend B, a drift and a marker M.
fn lattice(case: &Value, energy_ev: f64) -> Lattice {
    let mut element = json!({"name": "B", "type": if case["rbend"].as_bool().unwrap() { "rbend" } else { "dipole" }});
    for k in KEYS {
        element[k] = case[k].clone();
    }
    Lattice::from_config(&json!({
        "kind": "beamline",
        "species": "proton",
        "energy_ev": energy_ev,
        "beam": {"sigma_x": 1e-3, "sigma_px": 1e-3, "sigma_y": 1e-3, "sigma_py": 1e-3,
                 "sigma_tau": 1e-3, "sigma_p": 1e-3},
        "elements": [element, {"type": "drift", "name": "D", "length": 0.4},
                     {"type": "marker", "name": "M"}],
        "inputs": ["B.angle"],
        "measurements": ["M.sigma_x"],
    }))
    .unwrap()
}

fn max_abs(t: &Tensor7) -> f64 {
    t.iter()
        .flatten()
        .flatten()
        .fold(0.0f64, |m, v| m.max(v.abs()))
}

#[test]
fn maps_and_tracked_particles_match_cheetah_to_1e_12() {
    let f = fixture();
    let energy_ev = f["energy_ev"].as_f64().unwrap();
    let incoming = particles(&f["particles"]);
    for (c, case) in f["cases"].as_array().unwrap().iter().enumerate() {
        let lattice = lattice(case, energy_ev);
        let t = second_order_tensor(&lattice.elements[0].element, &lattice.rel);
        let want = tensor(&case["T"]);
        let mut worst: f64 = 0.0;
        for i in 0..7 {
            let scale = max_abs(&[want[i]; 7]);
            for j in 0..7 {
                for k in 0..7 {
                    let err = (t[i][j][k] - want[i][j][k]).abs() / scale.max(1e-300);
                    worst = worst.max(err);
                    assert!(
                        err <= 1e-12,
                        "case {c}: T[{i}][{j}][{k}] = {:e} vs Cheetah {:e} ({err:e} of row {i}'s scale)",
                        t[i][j][k],
                        want[i][j][k]
                    );
                }
            }
        }
        assert!(max_abs(&want) > 0.0);
        eprintln!("case {c}: T within {worst:.1e} of Cheetah (of each row's scale)");
        let mut tracker = ParticleTracker::new(&lattice);
        tracker
            .set_method(&lattice, "B", TrackingMethod::SecondOrder)
            .unwrap();
        let mut one = lattice.clone();
        one.elements.truncate(1);
        let mut t1 = tracker.clone();
        t1.methods.truncate(1);
        t1.checkpoint_every = 1;
        let beam = ParticleBeam::new(incoming.clone(), &lattice.species).unwrap();
        let out = t1.track(&one, &beam, |_, _| {}).unwrap();
        let want = particles(&case["particles_out"]);
        for k in 0..6 {
            let scale = want.iter().fold(0.0f64, |m, p| m.max(p[k].abs()));
            for (n, (a, b)) in out.particles.iter().zip(&want).enumerate() {
                let err = (a[k] - b[k]).abs() / scale;
                assert!(
                    err <= 1e-12,
                    "case {c}, particle {n}[{k}]: {} vs {} ({err:e})",
                    a[k],
                    b[k]
                );
            }
        }
    }
}

#[test]
fn tensor_derivatives_match_central_differences_for_every_key() {
    let f = fixture();
    let energy_ev = f["energy_ev"].as_f64().unwrap();
    for (c, case) in f["cases"].as_array().unwrap().iter().enumerate() {
        let lattice = lattice(case, energy_ev);
        let element = &lattice.elements[0].element;
        for name in KEYS {
            let key = Key::from_name(name).unwrap();
            let d = second_order_tensor_derivative(element, &lattice.rel, key);
            let value = element.optics().get(key);
            let h = 1e-6 * value.abs().max(0.1);
            let at = |v: f64| {
                let mut e = element.clone();
                e.optics_mut().set(key, v);
                second_order_tensor(&e, &lattice.rel)
            };
            let (plus, minus) = (at(value + h), at(value - h));
            let fd: Tensor7 = std::array::from_fn(|i| {
                std::array::from_fn(|j| {
                    std::array::from_fn(|k| (plus[i][j][k] - minus[i][j][k]) / (2.0 * h))
                })
            });
            let scale = max_abs(&fd).max(max_abs(&d)).max(1e-12);
            for i in 0..7 {
                for j in 0..7 {
                    for k in 0..7 {
                        let err = (d[i][j][k] - fd[i][j][k]).abs() / scale;
                        assert!(
                            err <= 1e-6,
                            "case {c}, d/d{name}: T[{i}][{j}][{k}] {:e} vs central differences {:e}",
                            d[i][j][k],
                            fd[i][j][k]
                        );
                    }
                }
            }
        }
    }
}

#[test]
fn tracking_gradients_through_a_second_order_bend_match_central_differences() {
    let f = fixture();
    let energy_ev = f["energy_ev"].as_f64().unwrap();
    let case = &f["cases"][3]; // combined function, faces, fringe, tilt
    let lattice = lattice(case, energy_ev);
    let mut tracker = ParticleTracker::new(&lattice);
    tracker
        .set_method(&lattice, "B", TrackingMethod::SecondOrder)
        .unwrap();
    let beam = ParticleBeam::new(particles(&f["particles"]), &lattice.species).unwrap();
    let m: Vec<ParticleMeasurement> = ["M.sigma_x", "M.sigma_y", "M.mu_x", "M.cov_x_px"]
        .iter()
        .map(|t| ParticleMeasurement::parse(&lattice, t).unwrap())
        .collect();
    let y = tracker.measure(&lattice, &beam, &m).unwrap();
    let y_bar: Vec<f64> = y
        .iter()
        .enumerate()
        .map(|(i, v)| (1.0 + i as f64) / v)
        .collect();
    let paths: Vec<Path> = KEYS
        .iter()
        .map(|k| Path::Element {
            index: 0,
            key: Key::from_name(k).unwrap(),
        })
        .collect();
    let grad = tracker
        .measure_vjp(&lattice, &beam, &m, &y_bar, &paths)
        .unwrap();
    for (path, g) in paths.iter().zip(&grad.paths) {
        let value = lattice.get(path);
        let h = 1e-6 * value.abs().max(0.1);
        let at = |v: f64| {
            let mut l = lattice.clone();
            l.set(path, v);
            let y = tracker.measure(&l, &beam, &m).unwrap();
            y.iter().zip(&y_bar).map(|(a, b)| a * b).sum::<f64>()
        };
        let fd = (at(value + h) - at(value - h)) / (2.0 * h);
        let err = (g - fd).abs() / g.abs().max(fd.abs()).max(1e-6);
        assert!(
            err <= 1e-6,
            "{}: VJP {g:e} vs central differences {fd:e} ({err:e})",
            lattice.path_name(path)
        );
    }
}
