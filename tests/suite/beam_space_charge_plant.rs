//! Space charge in a particle-beam plant's config (issue 15): `space_charge_kick` elements in the
//! line (Cheetah's `SpaceChargeKick` features) and `beam.total_charge_c`. The plant against a
//! direct `ParticleTracker` + `SpaceChargeKick` call, its derivatives through the kicks (central
//! differences, JVP/VJP dot products), a Cheetah lattice JSON with a `SpaceChargeKick` imported
//! onto the same thing, and the config errors.

use crate::common;
use diffmpc::beam::moments::beam_moments;
use diffmpc::beam::particles::plant::ParticlePlant;
use diffmpc::beam::particles::sampling::{block, cholesky, sample};
use diffmpc::beam::particles::space_charge::SpaceChargeKick;
use diffmpc::beam::particles::tracker::ParticleMeasurement;
use diffmpc::beam::particles::{ParticleBeam, ParticleTracker};
use diffmpc::beam::{plant_from_config, Lattice};
use diffmpc::{Error, Plant};
use serde_json::{json, Value};

const COUNT: usize = 500;
const CHARGE: f64 = 1e-9;

/// 10 MeV electrons, 1 nC in 500 particles: space charge moves the momenta by a sizeable share
/// of their spread over the line. Two kicks on a coarse 8×8×8 grid (the second with other
/// extents), a measurement at a kick (its exit, after the kick) and at the end.
fn config() -> Value {
    json!({
        "kind": "beamline",
        "species": "electron",
        "energy_ev": 1e7,
        "beam": {"kind": "particles", "count": COUNT, "seed": 3, "total_charge_c": CHARGE,
                 "sigma_x": 1e-3, "sigma_px": 1e-3, "sigma_y": 0.8e-3, "sigma_py": 1.2e-3,
                 "sigma_tau": 1e-3, "sigma_p": 1e-3, "cov_x_px": 2e-7},
        "elements": [
            {"type": "drift", "name": "D1", "length": 0.3},
            {"type": "space_charge_kick", "name": "SC1", "effect_length": 0.3,
             "grid_shape": [8, 8, 8]},
            {"type": "quadrupole", "name": "Q", "length": 0.1, "k1": 4.0},
            {"type": "drift", "name": "D2", "length": 0.5},
            {"type": "space_charge_kick", "name": "SC2", "effect_length": 0.5,
             "grid_shape": [8, 8, 8], "grid_extent_x": 3.5, "grid_extent_y": 3.0,
             "grid_extent_tau": 4.0},
            {"type": "marker", "name": "M"}
        ],
        "inputs": ["Q.k1", "D2.length"],
        "parameters": ["beam.sigma_x", "beam.mu_x", "beam.cov_x_px", "beam.sigma_tau"],
        "measurements": ["SC1.sigma_px", "M.sigma_x", "M.sigma_y", "M.mu_px", "M.sigma_py",
                         "M.cov_x_px"]
    })
}

/// The two kicks of [`config`], as the Rust API spells them.
fn kicks() -> Vec<(usize, SpaceChargeKick)> {
    vec![
        (
            1,
            SpaceChargeKick {
                effect_length_m: 0.3,
                grid_shape: [8, 8, 8],
                grid_extent_sigmas: [3.0, 3.0, 3.0],
            },
        ),
        (
            4,
            SpaceChargeKick {
                effect_length_m: 0.5,
                grid_shape: [8, 8, 8],
                grid_extent_sigmas: [3.5, 3.0, 4.0],
            },
        ),
    ]
}

fn eval(plant: &mut dyn Plant, u: &[f64], theta: &[f64]) -> Vec<f64> {
    let mut y = vec![0.0; plant.dims().ny];
    plant.step(&[], u, theta, &mut [], &mut y).unwrap();
    y
}

fn vjp(plant: &mut dyn Plant, u: &[f64], theta: &[f64], y_bar: &[f64]) -> (Vec<f64>, Vec<f64>) {
    let dims = plant.dims();
    let (mut u_bar, mut theta_bar) = (vec![0.0; dims.nu], vec![0.0; dims.ntheta]);
    plant
        .step_vjp(
            &[],
            u,
            theta,
            &[],
            y_bar,
            &mut [],
            &mut u_bar,
            &mut theta_bar,
        )
        .unwrap();
    (u_bar, theta_bar)
}

fn jvp(
    plant: &mut dyn Plant,
    u: &[f64],
    theta: &[f64],
    u_dot: &[f64],
    theta_dot: &[f64],
) -> Vec<f64> {
    let mut y_dot = vec![0.0; plant.dims().ny];
    plant
        .step_jvp(&[], u, theta, &[], u_dot, theta_dot, &mut [], &mut y_dot)
        .unwrap();
    y_dot
}

/// The plant's incoming particles as a direct caller builds them: μ + L z with the plant's own z,
/// Q/N per particle.
fn incoming(plant: &ParticlePlant) -> ParticleBeam {
    let lattice = plant.lattice();
    let (mu, cov) = beam_moments(&lattice.beam);
    let particles = sample(&mu, &cholesky(&block(&cov)).unwrap(), plant.normals());
    let mut beam = ParticleBeam::new(particles, &lattice.species).unwrap();
    beam.charges_c = vec![CHARGE / COUNT as f64; COUNT];
    beam
}

fn relative(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(a, b)| (a - b).abs() / b.abs().max(f64::MIN_POSITIVE))
        .fold(0.0, f64::max)
}

#[test]
fn the_plant_equals_a_direct_tracker_with_the_kicks_to_1e_14() {
    let lattice = Lattice::from_config(&config()).unwrap();
    assert_eq!(
        lattice.particle_beam.as_ref().unwrap().space_charge,
        kicks()
    );
    assert_eq!(lattice.elements[1].element.type_name(), "space_charge_kick");
    let mut plant = ParticlePlant::new(lattice.clone()).unwrap();
    assert_eq!(plant.tracker().space_charge, kicks());
    let (u, theta) = (plant.nominal_input(), plant.nominal_theta());
    let y = eval(&mut plant, &u, &theta);

    let mut tracker = ParticleTracker::new(&lattice);
    tracker.space_charge = kicks();
    let beam = incoming(&plant);
    let measurements = ParticleMeasurement::from_lattice(&lattice);
    let direct = tracker.measure(&lattice, &beam, &measurements).unwrap();
    let err = relative(&y, &direct);
    eprintln!("plant vs direct tracker: {err:e}");
    assert!(err <= 1e-14, "{y:?} vs {direct:?} ({err:e})");

    // The element keys' gradient equals the tracker's own reverse sweep.
    let y_bar: Vec<f64> = y
        .iter()
        .enumerate()
        .map(|(i, v)| (i as f64 - 2.5) / v)
        .collect();
    let (u_bar, _) = vjp(&mut plant, &u, &theta, &y_bar);
    let direct_bar = tracker
        .measure_vjp(&lattice, &beam, &measurements, &y_bar, &lattice.inputs)
        .unwrap();
    let err = relative(&u_bar, &direct_bar.paths);
    assert!(
        err <= 1e-14,
        "{u_bar:?} vs {:?} ({err:e})",
        direct_bar.paths
    );

    // The kicks act: without them (or with Cheetah's default charge, the species' −e per
    // macro-particle, 500 e in all) the sizes differ by far more than rounding; with +1 nC the
    // bunch is pushed apart (Cheetah's sign convention: the kick uses the charges as given).
    let without = {
        let mut t = tracker.clone();
        t.space_charge.clear();
        t.measure(&lattice, &beam, &measurements).unwrap()
    };
    let mut default_charge = config();
    default_charge["beam"]
        .as_object_mut()
        .unwrap()
        .remove("total_charge_c");
    let tiny = eval(
        plant_from_config(&default_charge).unwrap().as_mut(),
        &u,
        &theta,
    );
    eprintln!(
        "σ_px at SC1: {:e} with 1 nC, {:e} without kicks",
        y[0], without[0]
    );
    assert!(y[0] > without[0] * 1.01, "{} vs {}", y[0], without[0]);
    assert!(y[1] > without[1] * 1.001, "{} vs {}", y[1], without[1]);
    assert!(relative(&tiny, &without) < 1e-6 && relative(&tiny, &without) > 0.0);
}

#[test]
fn gradients_through_the_kicks_match_central_differences_and_jvp_vjp_agree() {
    let mut plant = plant_from_config(&config()).unwrap();
    let dims = plant.dims();
    let (u0, theta0) = (plant.nominal_input(), plant.nominal_theta());
    // Off the nominal point (random relative moves of a few per cent; μ_x from 0 to ~0.1 σ).
    let mut rng = common::Rng(41);
    let u: Vec<f64> = u0
        .iter()
        .map(|v| v * (1.0 + rng.uniform(-0.05, 0.05)))
        .collect();
    let theta: Vec<f64> = theta0
        .iter()
        .map(|v| {
            if *v == 0.0 {
                rng.uniform(-1e-4, 1e-4)
            } else {
                v * (1.0 + rng.uniform(-0.05, 0.05))
            }
        })
        .collect();
    let y = eval(plant.as_mut(), &u, &theta);
    let mut columns: Vec<Vec<f64>> = vec![];
    let mut worst: f64 = 0.0;
    for k in 0..dims.nu + dims.ntheta {
        let (mut u_dot, mut theta_dot) = (vec![0.0; dims.nu], vec![0.0; dims.ntheta]);
        let value = if k < dims.nu {
            u[k]
        } else {
            theta[k - dims.nu]
        };
        // Small steps: a particle crossing a CIC cell boundary is a kink (space_charge.rs).
        let h = 1e-6 * value.abs();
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
        let column = jvp(plant.as_mut(), &u, &theta, &u_dot, &theta_dot);
        for i in 0..dims.ny {
            let fd = (plus[i] - minus[i]) / (2.0 * h);
            // Relative to the output's scale per unit of this key's scale.
            let scale = y[i].abs() / value.abs() + column[i].abs();
            let err = (column[i] - fd).abs() / scale;
            worst = worst.max(err);
            assert!(
                err <= 1e-6,
                "dy[{i}]/d(key {k}): JVP {} vs central differences {fd} ({err:e})",
                column[i]
            );
        }
        columns.push(column);
    }
    eprintln!("JVP vs central differences: worst {worst:e}");
    // The beam keys' columns are not negligible (the grid follows the beam: differentiated).
    assert!(columns[dims.nu]
        .iter()
        .zip(&y)
        .any(|(c, y)| (c * theta[0] / y).abs() > 0.1));
    for seed in 0..3 {
        let mut rng = common::Rng(100 + seed);
        let y_bar: Vec<f64> = y.iter().map(|v| rng.uniform(-1.0, 1.0) / v).collect();
        let x_dot: Vec<f64> = u
            .iter()
            .chain(&theta)
            .map(|v| rng.uniform(-1.0, 1.0) * v.abs().max(1e-4))
            .collect();
        let (u_dot, theta_dot) = x_dot.split_at(dims.nu);
        let y_dot = jvp(plant.as_mut(), &u, &theta, u_dot, theta_dot);
        let (u_bar, theta_bar) = vjp(plant.as_mut(), &u, &theta, &y_bar);
        let lhs = common::dot(&y_bar, &y_dot);
        let rhs = common::dot(&u_bar, u_dot) + common::dot(&theta_bar, theta_dot);
        let magnitude: f64 = y_bar.iter().zip(&y_dot).map(|(a, b)| (a * b).abs()).sum();
        let err = (lhs - rhs).abs() / magnitude;
        eprintln!("seed {seed}: dot-product identity {err:e}");
        assert!(
            err <= 1e-12,
            "⟨ȳ, Jẋ⟩ = {lhs:e}, ⟨Jᵀȳ, ẋ⟩ = {rhs:e} ({err:e})"
        );
        // Every VJP entry against ⟨ȳ, column⟩.
        let bars: Vec<f64> = u_bar.iter().chain(&theta_bar).copied().collect();
        for (k, column) in columns.iter().enumerate() {
            let row = common::dot(&y_bar, column);
            let scale: f64 = y_bar.iter().zip(column).map(|(a, b)| (a * b).abs()).sum();
            assert!(
                (bars[k] - row).abs() <= 1e-12 * scale,
                "key {k}: VJP {} vs ⟨ȳ, column⟩ {row}",
                bars[k]
            );
        }
    }
}

/// [`config`]'s line as Cheetah 0.8.4's `Segment.to_lattice_json` writes it (the format of
/// `Segment([Drift(...), SpaceChargeKick(...), ...]).to_lattice_json(path)`, checked against a
/// file it wrote), nested in a sub-segment.
fn cheetah_lattice() -> Value {
    json!({
        "version": "cheetah-0.8", "title": "line", "info": "This is a placeholder lattice description",
        "root": "line",
        "elements": {
            "D1": ["Drift", {"tracking_method": "linear", "length": 0.3, "metadata": {}}],
            "SC1": ["SpaceChargeKick", {"effect_length": 0.3, "grid_shape": [8, 8, 8],
                    "grid_extent_x": 3.0, "grid_extent_y": 3.0, "grid_extent_tau": 3.0,
                    "metadata": {}}],
            "Q": ["Quadrupole", {"tracking_method": "linear", "length": 0.1, "k1": 4.0,
                  "misalignment": [0.0, 0.0], "tilt": 0.0, "num_steps": 1, "metadata": {}}],
            "D2": ["Drift", {"tracking_method": "linear", "length": 0.5, "metadata": {}}],
            "SC2": ["SpaceChargeKick", {"effect_length": 0.5, "grid_shape": [8, 8, 8],
                    "grid_extent_x": 3.5, "grid_extent_y": 3.0, "grid_extent_tau": 4.0,
                    "metadata": {}}],
            "M": ["Marker", {"metadata": {}}]
        },
        "lattices": {"line": ["D1", "tail"], "tail": ["SC1", "Q", "D2", "SC2", "M"]}
    })
}

#[test]
fn a_cheetah_space_charge_kick_imports_onto_the_same_kick() {
    let mut imported = config();
    let top = imported.as_object_mut().unwrap();
    top.remove("elements");
    top.insert(
        "lattice".into(),
        json!({"format": "cheetah_json", "json": cheetah_lattice()}),
    );
    let lattice = Lattice::from_config(&imported).unwrap();
    assert_eq!(
        lattice.particle_beam.as_ref().unwrap().space_charge,
        kicks()
    );
    let mut a = plant_from_config(&imported).unwrap();
    let mut b = plant_from_config(&config()).unwrap();
    let (u, theta) = (b.nominal_input(), b.nominal_theta());
    assert_eq!(eval(a.as_mut(), &u, &theta), eval(b.as_mut(), &u, &theta));
    // On a moment beam the import is refused with the reason, naming the element and the line.
    let mut moments = imported.clone();
    for key in ["kind", "count", "seed", "total_charge_c"] {
        moments["beam"].as_object_mut().unwrap().remove(key);
    }
    let m = match plant_from_config(&moments) {
        Err(Error::Config(m)) => m,
        other => panic!("expected a config error, got {:?}", other.map(|_| ())),
    };
    assert!(
        m.contains("SC1") && m.contains("line > tail") && m.contains("particle beams"),
        "{m}"
    );
}

#[test]
fn space_charge_config_errors_name_the_key() {
    let message = |config: Value| match plant_from_config(&config) {
        Err(Error::Config(m)) => m,
        Err(other) => panic!("expected a config error, got {other:?}"),
        Ok(_) => panic!("expected a config error"),
    };
    let with_kick = |kick: Value| {
        let mut c = config();
        let mut object = json!({"type": "space_charge_kick", "name": "SCX"});
        for (k, v) in kick.as_object().unwrap() {
            object[k] = v.clone();
        }
        c["elements"].as_array_mut().unwrap().insert(0, object);
        c
    };
    let cases = [
        (json!({}), "effect_length"),
        (json!({"effect_length": -0.1}), "effect_length"),
        (
            json!({"effect_length": 0.1, "grid_shape": [8, 8]}),
            "grid_shape",
        ),
        (
            json!({"effect_length": 0.1, "grid_shape": [8, 2, 8]}),
            "at least 3",
        ),
        (
            json!({"effect_length": 0.1, "grid_shape": [4096, 4096, 4096]}),
            "128³",
        ),
        (
            json!({"effect_length": 0.1, "grid_shape": [u64::MAX, u64::MAX, 8]}),
            "grid_shape",
        ),
        (
            json!({"effect_length": 0.1, "grid_extent_y": 0.0}),
            "grid_extent_y",
        ),
        (
            json!({"effect_length": 0.1, "length": 0.1}),
            "unknown key \"length\"",
        ),
    ];
    for (kick, expected) in cases {
        let m = message(with_kick(kick.clone()));
        assert!(m.contains(expected) && m.contains("SCX"), "{kick}: {m}");
    }
    // A moment beam refuses the element and has no total_charge_c.
    let mut c = with_kick(json!({"effect_length": 0.1}));
    for key in ["kind", "count", "seed", "total_charge_c"] {
        c["beam"].as_object_mut().unwrap().remove(key);
    }
    let m = message(c.clone());
    assert!(
        m.contains("space_charge_kick") && m.contains("particle beams"),
        "{m}"
    );
    let mut c = config();
    for key in ["kind", "count", "seed"] {
        c["beam"].as_object_mut().unwrap().remove(key);
    }
    c["elements"] = json!([{"type": "marker", "name": "M"}]);
    c["inputs"] = json!(["beam.sigma_x"]);
    c["parameters"] = json!([]);
    c["measurements"] = json!(["M.sigma_x"]);
    let m = message(c);
    assert!(m.contains("unknown key \"total_charge_c\""), "{m}");
    let mut c = config();
    c["beam"]["total_charge_c"] = json!("1 nC");
    assert!(message(c).contains("beam.total_charge_c"));
}
