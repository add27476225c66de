//! Aperture particle loss (issue 15) against Cheetah 0.8.4 on the same particles
//! (`tests/data/beam/particles_aperture.json`, made by `scripts/fixtures/cheetah_aperture.py`):
//! the survival set after every element exactly, the survival-weighted statistics to 1e-12; and
//! the derivatives with the survival set held fixed, against central differences.

use diffmpc::beam::lattice::Path;
use diffmpc::beam::optics::Key;
use diffmpc::beam::particles::statistics::moments_of;
use diffmpc::beam::particles::tracker::ParticleMeasurement;
use diffmpc::beam::particles::{Particle, ParticleBeam, ParticleTracker};
use diffmpc::beam::Lattice;
use diffmpc::core::config::parse_json;
use diffmpc::Error;
use serde_json::{json, Value};

fn read(path: &str) -> Value {
    let path = format!("{}/{path}", env!("CARGO_MANIFEST_DIR"));
    parse_json(&std::fs::read_to_string(&path).unwrap()).unwrap()
}

fn rows(v: &Value) -> Vec<Vec<f64>> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|r| match r {
            Value::Array(a) => a.iter().map(|x| x.as_f64().unwrap()).collect(),
            x => vec![x.as_f64().unwrap()],
        })
        .collect()
}

fn particles(v: &Value) -> Vec<Particle> {
    rows(v).into_iter().map(|r| r.try_into().unwrap()).collect()
}

/// The fixture's line as a lattice (a marker at the end for the measurements).
fn fixture_lattice(fixture: &Value) -> Lattice {
    let mut elements = fixture["elements"].as_array().unwrap().clone();
    elements.push(json!({"type": "marker", "name": "END"}));
    Lattice::from_config(&json!({
        "kind": "beamline",
        "species": "proton",
        "energy_ev": fixture["energy_ev"],
        "beam": {"sigma_x": 1e-3, "sigma_px": 1e-3, "sigma_y": 1e-3, "sigma_py": 1e-3,
                 "sigma_tau": 1e-3, "sigma_p": 1e-3},
        "elements": elements,
        "inputs": ["Q2.k1"],
        "measurements": ["END.sigma_x"],
    }))
    .unwrap()
}

#[test]
fn survival_and_weighted_statistics_match_cheetah() {
    let fixture = read("tests/data/beam/particles_aperture.json");
    let lattice = fixture_lattice(&fixture);
    let beam = ParticleBeam::new(particles(&fixture["particles"]), &lattice.species).unwrap();
    let tracker = ParticleTracker::new(&lattice);
    let mut seen = 0;
    let out = tracker
        .track_observing(&lattice, &beam, |i, xs, survival| {
            let name = &lattice.elements[i].name;
            let Some(expected) = fixture["outputs"].get(name) else {
                return;
            };
            seen += 1;
            let want: Vec<f64> = rows(&expected["survival"]).concat();
            assert_eq!(survival, &want[..], "{name}: survival set");
            let (mu, cov) = moments_of(xs, survival);
            let p = &expected["properties"];
            let get = |k: &str| p[k].as_f64().unwrap();
            let checks = [
                ("mu_x", mu[0]),
                ("mu_px", mu[1]),
                ("mu_y", mu[2]),
                ("mu_py", mu[3]),
                ("mu_p", mu[5]),
                ("sigma_x", cov[(0, 0)].sqrt()),
                ("sigma_px", cov[(1, 1)].sqrt()),
                ("sigma_y", cov[(2, 2)].sqrt()),
                ("sigma_py", cov[(3, 3)].sqrt()),
                ("sigma_p", cov[(5, 5)].sqrt()),
                ("cov_xpx", cov[(0, 1)]),
                ("cov_ypy", cov[(2, 3)]),
            ];
            for (key, got) in checks {
                let want = get(key);
                // Relative to the quantity's own scale (a centroid to its plane's size).
                let scale = match key {
                    "mu_x" => get("sigma_x"),
                    "mu_px" => get("sigma_px"),
                    "mu_y" => get("sigma_y"),
                    "mu_py" => get("sigma_py"),
                    "mu_p" => get("sigma_p"),
                    "cov_xpx" => get("sigma_x") * get("sigma_px"),
                    "cov_ypy" => get("sigma_y") * get("sigma_py"),
                    _ => want.abs(),
                };
                let err = (got - want).abs() / scale;
                assert!(
                    err <= 1e-12,
                    "{name}.{key}: {got:e} vs Cheetah {want:e} ({err:e})"
                );
            }
        })
        .unwrap();
    assert_eq!(seen, fixture["elements"].as_array().unwrap().len());
    // Lost particles keep their coordinates, as in Cheetah.
    let want = particles(&fixture["particles_out"]);
    for (n, (a, b)) in out.particles.iter().zip(&want).enumerate() {
        for k in 0..7 {
            assert!(
                (a[k] - b[k]).abs() <= 1e-12 * (b[k].abs() + 1e-3),
                "particle {n}[{k}]: {} vs {}",
                a[k],
                b[k]
            );
        }
    }
    let lost = out.survival.iter().filter(|w| **w == 0.0).count();
    assert!(lost > 100, "the fixture's apertures must cut: {lost} lost");
}

#[test]
fn derivatives_hold_the_survival_set_fixed_and_match_central_differences() {
    let fixture = read("tests/data/beam/particles_aperture.json");
    let lattice = fixture_lattice(&fixture);
    let beam = ParticleBeam::new(particles(&fixture["particles"]), &lattice.species).unwrap();
    let tracker = ParticleTracker::new(&lattice);
    let measurements: Vec<ParticleMeasurement> = [
        "END.sigma_x",
        "END.sigma_y",
        "END.mu_x",
        "END.emittance_y",
        "D4.cov_x_px",
    ]
    .iter()
    .map(|t| ParticleMeasurement::parse(&lattice, t).unwrap())
    .collect();
    let q = |name: &str, key| Path::Element {
        index: lattice.element_index(name).unwrap(),
        key,
    };
    // Q1 sits before every aperture (it moves particles across their edges), Q2 after the first.
    let paths = [q("Q1", Key::K1), q("Q2", Key::K1), q("D3", Key::Length)];
    let y = tracker.measure(&lattice, &beam, &measurements).unwrap();
    let y_bar: Vec<f64> = y
        .iter()
        .enumerate()
        .map(|(i, v)| (1.0 + i as f64) / v)
        .collect();
    let grad = tracker
        .measure_vjp(&lattice, &beam, &measurements, &y_bar, &paths)
        .unwrap();
    let survival_at = |l: &Lattice| tracker.track(l, &beam, |_, _| {}).unwrap().survival;
    let reference = survival_at(&lattice);
    for (path, g) in paths.iter().zip(&grad.paths) {
        let value = lattice.get(path);
        let h = 1e-7 * value.abs();
        let at = |v: f64| {
            let mut l = lattice.clone();
            l.set(path, v);
            // Small enough that no particle crosses an edge: the derivative is of a fixed set.
            assert_eq!(
                survival_at(&l),
                reference,
                "{}: a step crossed an edge",
                lattice.path_name(path)
            );
            let y = tracker.measure(&l, &beam, &measurements).unwrap();
            y.iter().zip(&y_bar).map(|(a, b)| a * b).sum::<f64>()
        };
        let fd = (at(value + h) - at(value - h)) / (2.0 * h);
        let err = (g - fd).abs() / g.abs().max(fd.abs());
        assert!(
            err <= 1e-6,
            "{}: VJP {g:e} vs central differences {fd:e} ({err:e})",
            lattice.path_name(path)
        );
    }
    // ⟨ȳ, J ẋ⟩ = ⟨Jᵀ ȳ, ẋ⟩ over keys and incoming particles, lost ones included (their
    // cotangents are 0: they weigh nothing in any statistic after the aperture).
    let path_dots = [0.3, -0.7, 0.2];
    let particle_dots: Vec<Particle> = beam
        .particles
        .iter()
        .enumerate()
        .map(|(n, _)| {
            std::array::from_fn(|k| {
                if k < 6 {
                    ((n * 7 + k) as f64).sin() * 1e-4
                } else {
                    0.0
                }
            })
        })
        .collect();
    let y_dot = tracker
        .measure_jvp(
            &lattice,
            &beam,
            &measurements,
            &paths,
            &path_dots,
            &particle_dots,
        )
        .unwrap();
    let lhs: f64 = y_bar.iter().zip(&y_dot).map(|(a, b)| a * b).sum();
    let mut rhs: f64 = grad.paths.iter().zip(&path_dots).map(|(a, b)| a * b).sum();
    for (b, d) in grad.particles.iter().zip(&particle_dots) {
        rhs += (0..6).map(|k| b[k] * d[k]).sum::<f64>();
    }
    assert!(
        (lhs - rhs).abs() <= 1e-12 * lhs.abs(),
        "⟨ȳ, Jẋ⟩ = {lhs:e}, ⟨Jᵀȳ, ẋ⟩ = {rhs:e}"
    );
    // Every measurement sits after the last aperture: a particle lost anywhere has no share.
    assert!(reference.iter().filter(|w| **w == 0.0).count() > 100);
    for (n, b) in grad.particles.iter().enumerate() {
        if reference[n] == 0.0 {
            assert!(
                b.iter().all(|v| *v == 0.0),
                "lost particle {n} has cotangent {b:?}"
            );
        }
    }
}

#[test]
fn an_aperture_that_leaves_fewer_than_two_particles_is_an_error_naming_it() {
    let fixture = read("tests/data/beam/particles_aperture.json");
    let mut config_elements = fixture["elements"].as_array().unwrap().clone();
    config_elements[2]["x_max"] = json!(1e-9);
    let mut f = fixture.clone();
    f["elements"] = Value::Array(config_elements);
    let lattice = fixture_lattice(&f);
    let beam = ParticleBeam::new(particles(&fixture["particles"]), &lattice.species).unwrap();
    let tracker = ParticleTracker::new(&lattice);
    match tracker.track(&lattice, &beam, |_, _| {}) {
        Err(Error::InvalidArgument(m)) => {
            assert!(m.contains("A1") && m.contains("survivors"), "{m}")
        }
        other => panic!("expected an error naming A1, got {other:?}"),
    }
}

#[test]
fn a_particle_plant_loses_particles_at_an_aperture_the_moment_beam_passes() {
    // The IPF line with a tight aperture after Q1: the moment beam ignores it (Cheetah's
    // ParameterBeam), the particle beam's sizes downstream shrink.
    let mut config = read("data/ipf/plant.json");
    let elements = config["elements"].as_array_mut().unwrap();
    elements.insert(
        2,
        json!({"type": "aperture", "name": "AP", "x_max": 4e-3, "y_max": 4e-3, "shape": "elliptical"}),
    );
    let moment = diffmpc::beam::plant_from_config(&config).unwrap();
    config["beam"]["kind"] = json!("particles");
    config["beam"]["count"] = json!(4000);
    let mut particle = diffmpc::beam::plant_from_config(&config).unwrap();
    let mut moment = moment;
    let (u, theta) = (moment.nominal_input(), moment.nominal_theta());
    let (mut ym, mut yp) = (vec![0.0; 8], vec![0.0; 8]);
    moment.step(&[], &u, &theta, &mut [], &mut ym).unwrap();
    particle.step(&[], &u, &theta, &mut [], &mut yp).unwrap();
    assert!(
        yp[0] < 0.9 * ym[0],
        "σx at DIAG_A: {} (particles) vs {} (moments)",
        yp[0],
        ym[0]
    );
}
