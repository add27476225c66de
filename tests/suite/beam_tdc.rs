//! Cheetah 0.8.4's `TransverseDeflectingCavity` on particle beams (issue 15): tracking against
//! Cheetah itself on the same particles (`tests/data/beam/particles_tdc.json`, made by
//! `scripts/fixtures/cheetah_tdc.py`), key gradients against Cheetah's autograd, every
//! derivative against central differences and the VJP against the JVP; and the moment beam's
//! refusal.

use diffmpc::beam::lattice::Path;
use diffmpc::beam::optics::Key;
use diffmpc::beam::particles::drift_kick_drift::{
    track_drift_kick_drift, track_drift_kick_drift_jvp, track_drift_kick_drift_vjp, Reference,
};
use diffmpc::beam::particles::tracker::ParticleMeasurement;
use diffmpc::beam::particles::{Particle, ParticleBeam, ParticleTracker, TrackingMethod};
use diffmpc::beam::{plant_from_config, BeamlinePlant, Lattice};
use diffmpc::core::config::parse_json;
use diffmpc::core::plant::Plant;
use serde_json::{json, Value};

use crate::common::{self, Rng};

fn read(path: &str) -> Value {
    let path = format!("{}/{path}", env!("CARGO_MANIFEST_DIR"));
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
    parse_json(&text).unwrap()
}

fn fixture() -> Value {
    read("tests/data/beam/particles_tdc.json")
}

fn particles(v: &Value) -> Vec<Particle> {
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
            r.try_into().unwrap()
        })
        .collect()
}

/// The cavity keys of a fixture case as a diffmpc element object.
fn tdc_element(case: &Value, name: &str) -> Value {
    let mut e = json!({"type": "transverse_deflecting_cavity", "name": name});
    for key in [
        "length",
        "voltage",
        "phase",
        "frequency",
        "tilt",
        "misalignment",
        "num_steps",
    ] {
        if let Some(v) = case.get(key) {
            e[key] = v.clone();
        }
    }
    e
}

fn particle_beam_keys() -> Value {
    json!({"kind": "particles", "count": 400, "seed": 7,
           "sigma_x": 5e-4, "sigma_px": 2e-4, "sigma_y": 4e-4, "sigma_py": 1.5e-4,
           "sigma_tau": 1e-4, "sigma_p": 2e-3, "mu_x": 1e-4, "mu_py": 1e-5,
           "cov_x_px": 2e-8, "cov_tau_p": 5e-8})
}

/// A particle-beam lattice of `elements` (the beam keys matter only to the plant tests).
fn config(
    species: &str,
    energy_ev: f64,
    elements: Value,
    inputs: Value,
    measurements: Value,
) -> Value {
    json!({
        "kind": "beamline",
        "species": species,
        "energy_ev": energy_ev,
        "beam": particle_beam_keys(),
        "elements": elements,
        "inputs": inputs,
        "measurements": measurements,
    })
}

fn single(case: &Value) -> Lattice {
    let config = config(
        case["species"].as_str().unwrap(),
        case["energy_ev"].as_f64().unwrap(),
        json!([tdc_element(case, "TDC"), {"type": "marker", "name": "M"}]),
        json!(["TDC.voltage"]),
        json!(["M.sigma_x"]),
    );
    Lattice::from_config(&config).unwrap()
}

fn reference(lattice: &Lattice) -> Reference {
    Reference {
        energy_ev: lattice.rel.energy_ev,
        mass_ev: lattice.species.mass_ev,
        charge_e: lattice.species.charge_e,
    }
}

/// The largest |coordinate k| over `ps`, per coordinate: the floor of a relative comparison
/// (a coordinate near zero is compared at the scale of its spread).
fn spread(ps: &[Particle]) -> [f64; 6] {
    std::array::from_fn(|k| ps.iter().map(|p| p[k].abs()).fold(0.0, f64::max))
}

/// Worst |a − b| / (|b| + spread) over every particle and coordinate.
fn worst_error(ours: &[Particle], theirs: &[Particle]) -> f64 {
    let s = spread(theirs);
    let mut worst: f64 = 0.0;
    for (a, b) in ours.iter().zip(theirs) {
        for k in 0..6 {
            worst = worst.max((a[k] - b[k]).abs() / (b[k].abs() + s[k]));
        }
        assert_eq!(a[6], 1.0);
    }
    worst
}

fn label(case: &Value) -> String {
    format!(
        "{} V {} phase {} f {} tilt {}",
        case["species"], case["voltage"], case["phase"], case["frequency"], case["tilt"]
    )
}

#[test]
fn the_cavity_alone_matches_cheetah_to_1e_12_on_every_setting() {
    let fixture = fixture();
    let incoming = particles(&fixture["particles"]);
    for case in fixture["cases"].as_array().unwrap() {
        let lattice = single(case);
        let tracker = ParticleTracker::new(&lattice);
        // Cheetah's only method for the element is the default here too.
        assert!(matches!(
            tracker.methods[0],
            TrackingMethod::DriftKickDrift { .. }
        ));
        let beam = ParticleBeam::new(incoming.clone(), &lattice.species).unwrap();
        let out = tracker.track(&lattice, &beam, |_, _| {}).unwrap();
        let theirs = particles(&case["particles_out"]);
        let worst = worst_error(&out.particles, &theirs);
        eprintln!("{}: worst error {worst:e}", label(case));
        assert!(worst <= 1e-12, "{}: worst error {worst:e}", label(case));
        // The reference energy passes unchanged (Cheetah 0.8.4 returns the incoming one).
        assert_eq!(case["energy_out_ev"], case["energy_ev"]);
    }
}

/// The keys of a cavity, and where each sits in Cheetah's gradient.
const KEYS: [(Key, &str); 7] = [
    (Key::Length, "length"),
    (Key::Voltage, "voltage"),
    (Key::Phase, "phase"),
    (Key::Frequency, "frequency"),
    (Key::Tilt, "tilt"),
    (Key::MisalignmentX, "misalignment_x"),
    (Key::MisalignmentY, "misalignment_y"),
];

#[test]
fn key_gradients_match_cheetah_autograd() {
    let fixture = fixture();
    let incoming = particles(&fixture["particles"]);
    let weights = fixture["weights"].as_array().unwrap();
    for case in fixture["cases"].as_array().unwrap() {
        let lattice = single(case);
        let element = &lattice.elements[0].element;
        let mut bar = bar_weights(weights);
        let key_bar =
            track_drift_kick_drift_vjp(element, &reference(&lattice), 1, &incoming, &mut bar);
        let keys = element.optics().keys();
        // Relative to the gradient, floored at the loss's own scale Σ |W x'| per unit of the
        // key's typical scale (a key moved by that scale moves the loss by about that much):
        // the floor of a gradient that is 0 analytically (the misalignment of an untilted
        // cavity: −1 + 1 per particle, where autograd's sum leaves a residue of ~1e-11).
        let out = particles(&case["particles_out"]);
        let loss_scale: f64 = bar_weights(weights)
            .iter()
            .zip(&out)
            .map(|(w, x)| (0..6).map(|k| (w[k] * x[k]).abs()).sum::<f64>())
            .sum();
        let mut worst: f64 = 0.0;
        for (key, name) in KEYS {
            let ours = key_bar[keys.iter().position(|k| *k == key).unwrap()];
            let theirs = case["gradient"][name].as_f64().unwrap();
            let floor = loss_scale / key_scale(key);
            let err = (ours - theirs).abs() / (theirs.abs() + floor);
            worst = worst.max(err);
            assert!(
                err <= 1e-12,
                "{}: d/d{name}: ours {ours:e}, Cheetah {theirs:e} (error {err:e})",
                label(case)
            );
        }
        eprintln!("{}: worst key-gradient error {worst:e}", label(case));
    }
}

fn bar_weights(weights: &[Value]) -> Vec<Particle> {
    weights
        .iter()
        .map(|w| std::array::from_fn(|k| if k < 6 { w[k].as_f64().unwrap() } else { 0.0 }))
        .collect()
}

fn line_lattice(fixture: &Value) -> Lattice {
    let line = &fixture["line"];
    let elements: Vec<Value> = line["elements"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| {
            if e["type"] == "transverse_deflecting_cavity" {
                tdc_element(e, "TDC")
            } else {
                e.clone()
            }
        })
        .collect();
    let config = config(
        line["species"].as_str().unwrap(),
        line["energy_ev"].as_f64().unwrap(),
        Value::Array(elements),
        json!(["TDC.voltage"]),
        json!(["SCR.sigma_x", "SCR.sigma_y", "SCR.mu_x", "SCR.mu_y"]),
    );
    Lattice::from_config(&config).unwrap()
}

#[test]
fn a_drift_quadrupole_tdc_drift_screen_line_matches_cheetah_after_every_element() {
    let fixture = fixture();
    let lattice = line_lattice(&fixture);
    let tracker = ParticleTracker::new(&lattice);
    let beam = ParticleBeam::new(particles(&fixture["particles"]), &lattice.species).unwrap();
    let outputs = &fixture["line"]["outputs"];
    let mut seen = 0;
    tracker
        .track(&lattice, &beam, |i, ps| {
            let name = &lattice.elements[i].name;
            let theirs = particles(&outputs[name]["particles"]);
            let worst = worst_error(ps, &theirs);
            eprintln!("after {name}: worst error {worst:e}");
            assert!(worst <= 1e-12, "after {name}: worst error {worst:e}");
            seen += 1;
        })
        .unwrap();
    assert_eq!(seen, 5);
    // The screen reads what Cheetah's screen reads (survival-weighted statistics).
    let read = &fixture["line"]["screen_read"];
    for (quantity, key) in [
        ("sigma_x", "sigma_x"),
        ("sigma_y", "sigma_y"),
        ("mu_x", "mu_x"),
        ("mu_y", "mu_y"),
        ("sigma_px", "sigma_px"),
        ("emittance_x", "emittance_x"),
        ("normalized_emittance_y", "normalized_emittance_y"),
    ] {
        let m = ParticleMeasurement::parse(&lattice, &format!("SCR.{quantity}")).unwrap();
        let ours = tracker.measure(&lattice, &beam, &[m]).unwrap()[0];
        let theirs = read[key].as_f64().unwrap();
        let err = (ours - theirs).abs() / theirs.abs();
        assert!(
            err <= 1e-12,
            "SCR.{quantity}: ours {ours:e}, Cheetah {theirs:e} ({err:e})"
        );
    }
}

/// A random point of the cavity's keys (phase near the zero crossing, tilt and misalignment
/// non-zero) and a random direction in particles and keys.
fn random_case(rng: &mut Rng) -> Value {
    json!({
        "species": "electron",
        "energy_ev": rng.uniform(5e7, 2e8),
        "length": rng.uniform(0.3, 1.2),
        "voltage": rng.uniform(-3e6, 3e6),
        "phase": rng.uniform(-0.05, 0.05),
        "frequency": rng.uniform(1e9, 1.2e10),
        "tilt": rng.uniform(-0.6, 0.6),
        "misalignment": [rng.uniform(-4e-4, 4e-4), rng.uniform(-4e-4, 4e-4)],
    })
}

fn key_scale(key: Key) -> f64 {
    match key {
        Key::Length => 0.1,
        Key::Voltage => 1e5,
        Key::Phase => 1e-2,
        Key::Frequency => 1e8,
        Key::Tilt => 0.05,
        _ => 1e-4,
    }
}

#[test]
fn the_particle_jacobian_matches_central_differences_at_random_points() {
    let fixture = fixture();
    let incoming: Vec<Particle> = particles(&fixture["particles"])[..60].to_vec();
    let mut rng = Rng(0x7dc);
    for trial in 0..4 {
        let case = random_case(&mut rng);
        let lattice = single(&case);
        let element = &lattice.elements[0].element;
        let reference = reference(&lattice);
        let s = spread(&incoming);
        let direction: Vec<Particle> = (0..incoming.len())
            .map(|_| {
                std::array::from_fn(|k| {
                    if k < 6 {
                        rng.uniform(-1.0, 1.0) * s[k]
                    } else {
                        0.0
                    }
                })
            })
            .collect();
        let key_dots: Vec<(Key, f64)> = KEYS
            .iter()
            .map(|(k, _)| (*k, rng.uniform(-1.0, 1.0) * key_scale(*k)))
            .collect();
        let mut tangent = direction.clone();
        track_drift_kick_drift_jvp(element, &reference, 1, &key_dots, &incoming, &mut tangent);
        // Central differences along the same direction, h relative to the direction's scale:
        // truncation ~h² (the map is smooth on this scale: the direction moves the RF phase by
        // ~1e-2 rad), rounding ~1e-16 |x'|/h where a tangent component is small beside its
        // coordinate (px after a kick).
        let h = 1e-4;
        let moved = |sign: f64| {
            let mut l = lattice.clone();
            for &(key, d) in &key_dots {
                let index = 0;
                let path = Path::Element { index, key };
                let v = l.get(&path);
                l.set(&path, v + sign * h * d);
            }
            let mut ps: Vec<Particle> = incoming
                .iter()
                .zip(&direction)
                .map(|(p, d)| std::array::from_fn(|k| p[k] + sign * h * d[k]))
                .collect();
            track_drift_kick_drift(&l.elements[0].element, &reference, 1, &mut ps).unwrap();
            ps
        };
        let (plus, minus) = (moved(1.0), moved(-1.0));
        let fd: Vec<[f64; 6]> = plus
            .iter()
            .zip(&minus)
            .map(|(a, b)| std::array::from_fn(|k| (a[k] - b[k]) / (2.0 * h)))
            .collect();
        let t_spread: [f64; 6] =
            std::array::from_fn(|k| fd.iter().map(|p| p[k].abs()).fold(0.0, f64::max));
        let mut worst: f64 = 0.0;
        for (n, (a, b)) in tangent.iter().zip(&fd).enumerate() {
            for k in 0..6 {
                // Relative to the tangent's spread in that coordinate (the τ tangent of a
                // particle near the crossing is ~0 itself).
                let err = (a[k] - b[k]).abs() / (b[k].abs() + 1e-3 * t_spread[k]);
                worst = worst.max(err);
                assert!(
                    err <= 1e-6,
                    "trial {trial} particle {n}[{k}]: JVP {:e}, central difference {:e} ({err:e})",
                    a[k],
                    b[k]
                );
            }
        }
        eprintln!("trial {trial}: worst JVP vs central difference {worst:e}");

        // ⟨x̄', J ẋ⟩ = ⟨Jᵀ x̄', ẋ⟩ for a random cotangent.
        let mut bar: Vec<Particle> = (0..incoming.len())
            .map(|_| {
                std::array::from_fn(|k| {
                    if k < 6 {
                        rng.uniform(-1.0, 1.0) / s[k]
                    } else {
                        0.0
                    }
                })
            })
            .collect();
        let lhs: f64 = bar
            .iter()
            .zip(&tangent)
            .map(|(b, t)| (0..6).map(|k| b[k] * t[k]).sum::<f64>())
            .sum();
        let key_bar = track_drift_kick_drift_vjp(element, &reference, 1, &incoming, &mut bar);
        let keys = element.optics().keys();
        let rhs: f64 = bar
            .iter()
            .zip(&direction)
            .map(|(b, d)| (0..6).map(|k| b[k] * d[k]).sum::<f64>())
            .sum::<f64>()
            + key_dots
                .iter()
                .map(|(key, d)| key_bar[keys.iter().position(|k| k == key).unwrap()] * d)
                .sum::<f64>();
        let err = (lhs - rhs).abs() / lhs.abs().max(rhs.abs());
        assert!(
            err <= 1e-12,
            "trial {trial}: ⟨x̄', Jẋ⟩ {lhs:e} vs ⟨Jᵀx̄', ẋ⟩ {rhs:e} ({err:e})"
        );
    }
}

/// The Cheetah line as a particle plant with every cavity key and Q1.k1 as inputs and beam keys
/// as parameters, read at the screen.
fn plant_config() -> Value {
    let fixture = fixture();
    let line = &fixture["line"];
    let elements: Vec<Value> = line["elements"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| {
            if e["type"] == "transverse_deflecting_cavity" {
                tdc_element(e, "TDC")
            } else {
                e.clone()
            }
        })
        .collect();
    let mut c = config(
        "electron",
        line["energy_ev"].as_f64().unwrap(),
        Value::Array(elements),
        json!([
            "TDC.voltage",
            "TDC.phase",
            "TDC.frequency",
            "TDC.length",
            "TDC.tilt",
            "TDC.misalignment_x",
            "TDC.misalignment_y",
            "Q1.k1"
        ]),
        json!([
            "SCR.sigma_x",
            "SCR.sigma_y",
            "SCR.mu_x",
            "SCR.mu_y",
            "SCR.cov_x_px",
            "SCR.sigma_py"
        ]),
    );
    c["beam"]["count"] = json!(300);
    c["parameters"] = json!(["beam.sigma_tau", "beam.mu_x", "beam.cov_tau_p"]);
    c
}

fn eval(plant: &mut dyn Plant, u: &[f64], theta: &[f64]) -> Vec<f64> {
    let mut y = vec![0.0; plant.dims().ny];
    plant.step(&[], u, theta, &mut [], &mut y).unwrap();
    y
}

#[test]
fn particle_plant_gradients_through_the_cavity_match_central_differences_and_jvp_vjp_agree() {
    let mut plant = plant_from_config(&plant_config()).unwrap();
    let dims = plant.dims();
    let mut rng = Rng(15);
    // A random point near the nominal one (every key moved, none at a special value).
    let u: Vec<f64> = plant
        .nominal_input()
        .iter()
        .map(|v| v * (1.0 + 0.1 * rng.uniform(-1.0, 1.0)))
        .collect();
    let theta: Vec<f64> = plant
        .nominal_theta()
        .iter()
        .map(|v| v * (1.0 + 0.1 * rng.uniform(-1.0, 1.0)))
        .collect();
    let y = eval(plant.as_mut(), &u, &theta);
    let mut columns: Vec<Vec<f64>> = vec![];
    for k in 0..dims.nu + dims.ntheta {
        let (mut u_dot, mut theta_dot) = (vec![0.0; dims.nu], vec![0.0; dims.ntheta]);
        let value = if k < dims.nu {
            u[k]
        } else {
            theta[k - dims.nu]
        };
        let h = 1e-5 * value.abs();
        let (mut up, mut tp, mut um, mut tm) = (u.clone(), theta.clone(), u.clone(), theta.clone());
        if k < dims.nu {
            u_dot[k] = 1.0;
            up[k] += h;
            um[k] -= h;
        } else {
            theta_dot[k - dims.nu] = 1.0;
            tp[k - dims.nu] += h;
            tm[k - dims.nu] -= h;
        }
        let plus = eval(plant.as_mut(), &up, &tp);
        let minus = eval(plant.as_mut(), &um, &tm);
        let mut jvp = vec![0.0; dims.ny];
        plant
            .step_jvp(&[], &u, &theta, &[], &u_dot, &theta_dot, &mut [], &mut jvp)
            .unwrap();
        for i in 0..dims.ny {
            let fd = (plus[i] - minus[i]) / (2.0 * h);
            // Relative to the output's scale per unit of this key's scale.
            let scale = y[i].abs() / value.abs() + jvp[i].abs();
            let err = (jvp[i] - fd).abs() / scale;
            assert!(
                err <= 1e-6,
                "dy[{i}]/d(key {k}): JVP {} vs central differences {fd} ({err:e})",
                jvp[i]
            );
        }
        columns.push(jvp);
    }
    for _ in 0..3 {
        let y_bar = rng.vector(dims.ny, -1.0, 1.0);
        let x_dot = rng.vector(dims.nu + dims.ntheta, -1.0, 1.0);
        common::assert_vjp_agrees_with_jvp(plant.as_mut(), &u, &theta, &columns, &y_bar, &x_dot);
    }
}

fn config_error(config: &Value) -> String {
    match plant_from_config(config) {
        Ok(_) => panic!("{config} was accepted"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn the_moment_beam_refuses_the_cavity_with_a_reason_and_the_particle_beam_keeps_its_method() {
    let case = json!({"species": "electron", "energy_ev": 1e8, "length": 0.5, "voltage": 1e6,
                      "phase": 0.0, "frequency": 3e9});
    let mut c = config(
        "electron",
        1e8,
        json!([tdc_element(&case, "T1"), {"type": "marker", "name": "M"}]),
        json!(["T1.voltage"]),
        json!(["M.sigma_x"]),
    );
    // Moment beam: a config error naming the element and saying why.
    let mut moments = c.clone();
    moments["beam"] = json!({"sigma_x": 1e-3, "sigma_px": 1e-4, "sigma_y": 1e-3,
                             "sigma_py": 1e-4, "sigma_tau": 1e-4, "sigma_p": 1e-3});
    let e = config_error(&moments);
    assert!(
        e.contains("elements[0] (T1)") && e.contains("particle beams") && e.contains("kind"),
        "{e}"
    );
    // A lattice read for particles and handed to the moment plant, or propagated as moments.
    let mut lattice = Lattice::from_config(&c).unwrap();
    lattice.particle_beam = None;
    let e = BeamlinePlant::new(lattice.clone()).unwrap_err().to_string();
    assert!(e.contains("T1") && e.contains("particle beams"), "{e}");
    let e = lattice.track().unwrap_err().to_string();
    assert!(e.contains("T1") && e.contains("particle beams"), "{e}");

    // Particle beam: no linear method, asked per element or by set_method.
    let lattice = Lattice::from_config(&c).unwrap();
    let mut tracker = ParticleTracker::new(&lattice);
    let e = tracker
        .set_method(&lattice, "T1", TrackingMethod::Linear)
        .unwrap_err()
        .to_string();
    assert!(e.contains("T1") && e.contains("linear"), "{e}");
    let e = tracker
        .set_method(&lattice, "T1", TrackingMethod::SecondOrder)
        .unwrap_err()
        .to_string();
    assert!(e.contains("T1") && e.contains("second-order"), "{e}");
    c["beam"]["tracking_elements"] = json!({"T1": "linear"});
    let e = config_error(&c);
    assert!(
        e.contains("tracking_elements.T1") && e.contains("linear"),
        "{e}"
    );
    // A line-wide "linear" leaves the cavity its own method (as for every element without it).
    c["beam"]["tracking_elements"] = json!({});
    c["beam"]["tracking"] = json!("linear");
    let plant = plant_from_config(&c).unwrap();
    let mut y = vec![0.0; 1];
    let mut plant = plant;
    plant.step(&[], &[1e6], &[], &mut [], &mut y).unwrap();
    assert!(y[0].is_finite() && y[0] > 0.0);
    // Keys are checked.
    let mut bad = c.clone();
    bad["elements"][0]["num_steps"] = json!(0);
    assert!(config_error(&bad).contains("num_steps"));
    let mut bad = c.clone();
    bad["elements"][0]["length"] = json!(-1.0);
    assert!(config_error(&bad).contains("length"));
    let mut bad = c.clone();
    bad["elements"][0]["gradient"] = json!(1.0);
    assert!(config_error(&bad).contains("gradient"));
}

#[test]
fn a_cheetah_lattice_json_cavity_imports_and_tracks_as_the_same_element() {
    let fixture = fixture();
    let direct = line_lattice(&fixture);
    let e = &fixture["line"]["elements"][2];
    let doc = json!({
        "version": "cheetah-0.8", "title": "t", "info": "", "root": "cell",
        "elements": {
            "D1": ["Drift", {"length": 0.6, "tracking_method": "linear"}],
            "Q1": ["Quadrupole", {"length": 0.2, "k1": 4.2, "misalignment": [0.0, 0.0],
                                   "tilt": 0.0, "num_steps": 1, "tracking_method": "linear"}],
            "TDC": ["TransverseDeflectingCavity", {
                "length": e["length"], "voltage": e["voltage"], "phase": e["phase"],
                "frequency": e["frequency"], "misalignment": e["misalignment"],
                "tilt": e["tilt"], "num_steps": 1, "tracking_method": "drift_kick_drift"}],
            "D2": ["Drift", {"length": 2.5}],
            "SCR": ["Screen", {"is_active": true}],
        },
        "lattices": {"cell": ["D1", "Q1", "sub"], "sub": ["TDC", "D2", "SCR"]},
    });
    let mut c = config(
        "electron",
        fixture["line"]["energy_ev"].as_f64().unwrap(),
        json!(null),
        json!(["TDC.voltage"]),
        json!(["SCR.sigma_x", "SCR.sigma_y", "SCR.mu_x", "SCR.mu_y"]),
    );
    c.as_object_mut().unwrap().remove("elements");
    c["lattice"] = json!({"format": "cheetah_json", "json": doc});
    let imported = Lattice::from_config(&c).unwrap();
    assert_eq!(imported.elements, direct.elements);
    // On a moment beam the import names the line and the element.
    c["beam"] = json!({"sigma_x": 1e-3, "sigma_px": 1e-4, "sigma_y": 1e-3,
                       "sigma_py": 1e-4, "sigma_tau": 1e-4, "sigma_p": 1e-3});
    let e = config_error(&c);
    assert!(
        e.contains("cell > sub") && e.contains("TDC") && e.contains("particle beams"),
        "{e}"
    );
}
