//! Particle beams (issue 15): tracking through the elements' own maps, against the moment beam
//! and against Cheetah 0.8.4 on the same particles (`tests/data/beam/particles_*.json`, made by
//! `scripts/fixtures/cheetah_particles.py`), and the reverse sweep against central differences.

use diffmpc::beam::lattice::Path;
use diffmpc::beam::optics::Key;
use diffmpc::beam::particles::histogram::Screen;
use diffmpc::beam::particles::statistics::{moments, ParticleQuantity};
use diffmpc::beam::particles::tracker::ParticleMeasurement;
use diffmpc::beam::particles::{Particle, ParticleBeam, ParticleTracker, TrackingMethod};
use diffmpc::beam::{Lattice, Map7};
use diffmpc::core::config::parse_json;
use serde_json::{json, Value};

fn read(path: &str) -> Value {
    let path = format!("{}/{path}", env!("CARGO_MANIFEST_DIR"));
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
    parse_json(&text).unwrap()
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

fn ipf_lattice() -> Lattice {
    Lattice::from_config(&read("data/ipf/plant.json")).unwrap()
}

/// The product of every element map, exit to entrance.
fn line_map(lattice: &Lattice) -> Map7 {
    lattice
        .maps()
        .iter()
        .fold(Map7::identity(), |acc, r| r * acc)
}

#[test]
fn tracked_sample_covariance_transforms_as_r_sigma_rt_to_1e_12() {
    let lattice = ipf_lattice();
    let (mu, cov) = diffmpc::beam::moments::beam_moments(&lattice.beam);
    let beam = ParticleBeam::gaussian(&mu, &cov, 2000, 11, &lattice.species).unwrap();
    let tracker = ParticleTracker::new(&lattice);
    let out = tracker.track(&lattice, &beam, |_, _| {}).unwrap();
    let (mu0, cov0) = moments(&beam);
    let (mu1, cov1) = moments(&out);
    let r = line_map(&lattice);
    let (mu_expected, cov_expected) = (r * mu0, r * cov0 * r.transpose());
    // Relative to the size of each entry's scale √(Σii Σjj): the estimator is bilinear in the
    // particles, so R Σ Rᵀ holds exactly up to rounding of two summation orders.
    for i in 0..6 {
        let scale_i = cov_expected[(i, i)].sqrt();
        assert!(
            (mu1[i] - mu_expected[i]).abs() <= 1e-12 * (mu_expected[i].abs() + scale_i),
            "mu[{i}]: {} vs {}",
            mu1[i],
            mu_expected[i]
        );
        for j in 0..6 {
            let scale = scale_i * cov_expected[(j, j)].sqrt();
            let err = (cov1[(i, j)] - cov_expected[(i, j)]).abs() / scale;
            assert!(err <= 1e-12, "cov[{i}][{j}]: relative error {err:e}");
        }
    }
}

#[test]
fn tracked_sizes_match_the_moment_beam_to_sampling_error() {
    let lattice = ipf_lattice();
    let (mu, cov) = diffmpc::beam::moments::beam_moments(&lattice.beam);
    let n = 50_000;
    let beam = ParticleBeam::gaussian(&mu, &cov, n, 2026, &lattice.species).unwrap();
    let tracker = ParticleTracker::new(&lattice);
    let measurements = ParticleMeasurement::from_lattice(&lattice);
    let y = tracker.measure(&lattice, &beam, &measurements).unwrap();
    let expected = lattice.measure(&lattice.track().unwrap());
    // The sample standard deviation of a Gaussian has relative standard error 1/√(2(N−1)); each
    // size is a fixed linear combination of the Gaussian initial coordinates, so the same holds.
    // 5 standard errors: a false alarm once in ~10⁶ runs, but a wrong map (or a missed 1/β) is off
    // by far more.
    let bound = 5.0 / (2.0 * (n as f64 - 1.0)).sqrt();
    for (k, (a, b)) in y.iter().zip(&expected).enumerate() {
        let rel = (a - b).abs() / b;
        assert!(
            rel <= bound,
            "y[{k}]: particles {a}, moments {b}, rel {rel:e} > {bound:e}"
        );
    }
}

fn fixture_ipf() -> (Value, Lattice, ParticleBeam) {
    let fixture = read("tests/data/beam/particles_ipf_linear.json");
    let mut config = read("data/ipf/plant.json");
    config["elements"] = fixture["elements"].clone();
    let lattice = Lattice::from_config(&config).unwrap();
    assert_eq!(
        lattice.rel.energy_ev,
        fixture["energy_ev"].as_f64().unwrap()
    );
    let beam = ParticleBeam::new(particles(&fixture["particles"]), &lattice.species).unwrap();
    (fixture, lattice, beam)
}

/// |a − b| ≤ tol · (|b| + floor): relative, with a floor for coordinates near zero.
fn assert_close(what: &str, a: f64, b: f64, tol: f64, floor: f64) {
    let err = (a - b).abs() / (b.abs() + floor);
    assert!(err <= tol, "{what}: ours {a}, Cheetah {b} (error {err:e})");
}

#[test]
fn ipf_particles_and_their_properties_match_cheetah_to_1e_12() {
    let (fixture, lattice, beam) = fixture_ipf();
    let tracker = ParticleTracker::new(&lattice);
    let mut seen = 0;
    let mut worst_kappa: f64 = 0.0;
    let outputs = fixture["outputs"].as_object().unwrap();
    tracker
        .track(&lattice, &beam, |i, ours| {
            let name = &lattice.elements[i].name;
            let Some(out) = outputs.get(name) else { return };
            seen += 1;
            let theirs = particles(&out["particles"]);
            // Per coordinate, relative to that coordinate's spread in the beam (a particle near
            // the axis has no meaningful relative error of its own).
            let spread: Vec<f64> = (0..6)
                .map(|k| theirs.iter().map(|p| p[k].abs()).fold(0.0, f64::max))
                .collect();
            for (n, (a, b)) in ours.iter().zip(&theirs).enumerate() {
                for k in 0..7 {
                    let floor = if k < 6 { spread[k] } else { 1.0 };
                    assert_close(
                        &format!("{name} particle {n}[{k}]"),
                        a[k],
                        b[k],
                        1e-12,
                        floor,
                    );
                }
            }
            let tracked = ParticleBeam {
                particles: ours.to_vec(),
                ..beam.clone()
            };
            let (mu, cov) = moments(&tracked);
            for (key, value) in out["properties"].as_object().unwrap() {
                let quantity = match key.as_str() {
                    "cov_xpx" => ParticleQuantity::from_name("cov_x_px"),
                    "cov_ypy" => ParticleQuantity::from_name("cov_y_py"),
                    k => ParticleQuantity::from_name(k),
                };
                let ours = match key.as_str() {
                    "mu_tau" => mu[4],
                    "mu_p" => mu[5],
                    "sigma_tau" => cov[(4, 4)].sqrt(),
                    "sigma_p" => cov[(5, 5)].sqrt(),
                    "cov_xp" => cov[(0, 5)],
                    "cov_yp" => cov[(2, 5)],
                    _ => quantity
                        .unwrap_or_else(|| panic!("no quantity {key}"))
                        .evaluate(&mu, &cov, &lattice.rel),
                };
                let theirs = value.as_f64().unwrap();
                // Centroids are small differences of large sums: relative to the beam size.
                let floor = if key.starts_with("mu_") {
                    cov[(0, 0)].sqrt().min(cov[(2, 2)].sqrt())
                } else {
                    0.0
                };
                // An emittance is √D, D = σ_u² σ_pu² − cov² (dispersion-corrected or not): the
                // subtraction amplifies the ~1e-16 relative differences of the two codes'
                // moment sums by κ² (κ = σ_u σ_pu / ε), so the bound is 1e-14 κ², and
                // 1e-12 where that is tighter.
                let tol = if key.contains("emittance") {
                    let (a, b) = if key.ends_with('x') { (0, 1) } else { (2, 3) };
                    let kappa = (cov[(a, a)] * cov[(b, b)]).sqrt() / theirs;
                    worst_kappa = worst_kappa.max(kappa);
                    1e-12_f64.max(1e-14 * kappa * kappa)
                } else {
                    1e-12
                };
                assert_close(&format!("{name}.{key}"), ours, theirs, tol, floor);
            }
        })
        .unwrap();
    assert_eq!(seen, 4, "the four diagnostics of the IPF line");
    eprintln!("largest emittance conditioning σ_u σ_pu / ε: {worst_kappa:.1}");
}

#[test]
fn screen_histogram_matches_cheetah_exactly() {
    let (fixture, lattice, beam) = fixture_ipf();
    let out = ParticleTracker::new(&lattice)
        .track(&lattice, &beam, |_, _| {})
        .unwrap();
    let s = &fixture["screen_at_end"];
    let pair = |v: &Value| [v[0].as_f64().unwrap(), v[1].as_f64().unwrap()];
    let screen = Screen {
        resolution: [
            s["resolution"][0].as_u64().unwrap() as usize,
            s["resolution"][1].as_u64().unwrap() as usize,
        ],
        pixel_size_m: pair(&s["pixel_size"]),
        binning: s["binning"].as_u64().unwrap() as usize,
        misalignment_m: pair(&s["misalignment"]),
    };
    let image = screen.histogram(&out).unwrap();
    let theirs: Vec<Vec<f64>> = s["image"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| {
            r.as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap())
                .collect()
        })
        .collect();
    let [width, height] = screen.effective_resolution();
    assert_eq!((theirs.len(), theirs[0].len()), (height, width));
    for (row, line) in theirs.iter().enumerate() {
        for (col, &t) in line.iter().enumerate() {
            // Counts of equal charges: the sums are exact up to the order of additions.
            assert_close(
                &format!("pixel ({row}, {col})"),
                image[row * width + col],
                t,
                1e-14,
                1e-30,
            );
        }
    }
}

fn single_element_lattice(element: &Value, energy_ev: f64) -> Lattice {
    let mut element = element.clone();
    let object = element.as_object_mut().unwrap();
    object.retain(|k, _| {
        ["type", "length", "k1", "k2", "tilt", "misalignment"].contains(&k.as_str())
    });
    object.insert("name".into(), json!("E"));
    let config = json!({
        "kind": "beamline",
        "species": "proton",
        "energy_ev": energy_ev,
        "beam": {"sigma_x": 1e-3, "sigma_px": 1e-3, "sigma_y": 1e-3, "sigma_py": 1e-3,
                 "sigma_tau": 1e-3, "sigma_p": 1e-3},
        "elements": [element, {"type": "marker", "name": "M"}],
        "inputs": ["E.length"],
        "measurements": ["M.sigma_x"],
    });
    Lattice::from_config(&config).unwrap()
}

#[test]
fn second_order_maps_and_tracking_match_cheetah_to_1e_12() {
    let fixture = read("tests/data/beam/particles_second_order.json");
    let energy_ev = fixture["energy_ev"].as_f64().unwrap();
    let incoming = particles(&fixture["particles"]);
    for case in fixture["cases"].as_array().unwrap() {
        let lattice = single_element_lattice(case, energy_ev);
        let element = &lattice.elements[0].element;
        let label = format!(
            "{} k1 {} k2 {} tilt {}",
            case["type"], case["k1"], case["k2"], case["tilt"]
        );
        let t = diffmpc::beam::particles::second_order::second_order_tensor(element, &lattice.rel);
        let theirs_t = &case["T"];
        let t_scale = (0..7)
            .flat_map(|i| (0..7).flat_map(move |j| (0..7).map(move |k| (i, j, k))))
            .map(|(i, j, k)| theirs_t[i][j][k].as_f64().unwrap().abs())
            .fold(0.0, f64::max);
        for i in 0..7 {
            for j in 0..7 {
                for k in 0..7 {
                    let b = theirs_t[i][j][k].as_f64().unwrap();
                    // Entry-wise, relative to the entry, floored at 1e-3 of the tensor's largest
                    // entry (the einsum's cancellations leave ~1e-17 residues where Cheetah has 0).
                    assert_close(
                        &format!("{label} T[{i}][{j}][{k}]"),
                        t[i][j][k],
                        b,
                        1e-12,
                        1e-3 * t_scale,
                    );
                }
            }
        }
        let mut tracker = ParticleTracker::new(&lattice);
        tracker
            .set_method(&lattice, "E", TrackingMethod::SecondOrder)
            .unwrap();
        let beam = ParticleBeam::new(incoming.clone(), &lattice.species).unwrap();
        let out = tracker.track(&lattice, &beam, |_, _| {}).unwrap();
        let theirs = particles(&case["particles_out"]);
        let spread: Vec<f64> = (0..6)
            .map(|k| theirs.iter().map(|p| p[k].abs()).fold(0.0, f64::max))
            .collect();
        for (n, (a, b)) in out.particles.iter().zip(&theirs).enumerate() {
            for k in 0..6 {
                assert_close(
                    &format!("{label} particle {n}[{k}]"),
                    a[k],
                    b[k],
                    1e-12,
                    spread[k],
                );
            }
        }
    }
}

#[test]
fn drift_kick_drift_tracking_matches_cheetah_to_1e_12() {
    let fixture = read("tests/data/beam/particles_drift_kick_drift.json");
    let energy_ev = fixture["energy_ev"].as_f64().unwrap();
    let incoming = particles(&fixture["particles"]);
    for case in fixture["cases"].as_array().unwrap() {
        let lattice = single_element_lattice(case, energy_ev);
        let num_steps = case["num_steps"].as_u64().unwrap_or(1) as usize;
        let mut tracker = ParticleTracker::new(&lattice);
        tracker
            .set_method(&lattice, "E", TrackingMethod::DriftKickDrift { num_steps })
            .unwrap();
        let beam = ParticleBeam::new(incoming.clone(), &lattice.species).unwrap();
        let out = tracker.track(&lattice, &beam, |_, _| {}).unwrap();
        let theirs = particles(&case["particles_out"]);
        let spread: Vec<f64> = (0..6)
            .map(|k| theirs.iter().map(|p| p[k].abs()).fold(0.0, f64::max))
            .collect();
        let label = format!("{} (num_steps {num_steps})", case["type"]);
        let mut worst: f64 = 0.0;
        for (n, (a, b)) in out.particles.iter().zip(&theirs).enumerate() {
            for k in 0..6 {
                worst = worst.max((a[k] - b[k]).abs() / (b[k].abs() + spread[k]));
                assert_close(
                    &format!("{label} particle {n}[{k}]"),
                    a[k],
                    b[k],
                    1e-12,
                    spread[k],
                );
            }
        }
        eprintln!("{label}: worst error {worst:e}");
    }
}

#[test]
fn drift_kick_drift_is_refused_where_it_is_not_implemented() {
    let lattice =
        single_element_lattice(&json!({"type": "sextupole", "length": 0.2, "k2": 5.0}), 1e9);
    let mut tracker = ParticleTracker::new(&lattice);
    let err = tracker
        .set_method(
            &lattice,
            "E",
            TrackingMethod::DriftKickDrift { num_steps: 1 },
        )
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("element E") && err.contains("sextupole"),
        "{err}"
    );
    // A method set directly on the public field is checked when tracking.
    tracker.methods[0] = TrackingMethod::DriftKickDrift { num_steps: 1 };
    let beam = ParticleBeam::new(
        vec![[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]; 3],
        &lattice.species,
    )
    .unwrap();
    assert!(tracker.track(&lattice, &beam, |_, _| {}).is_err());
}

#[test]
fn a_sextupole_tracks_at_second_order_by_default_as_in_cheetah() {
    let lattice =
        single_element_lattice(&json!({"type": "sextupole", "length": 0.2, "k2": 5.0}), 1e9);
    let tracker = ParticleTracker::new(&lattice);
    assert_eq!(tracker.methods[0], TrackingMethod::SecondOrder);
    let mut tracker = tracker;
    let err = tracker
        .set_method(&lattice, "M", TrackingMethod::SecondOrder)
        .unwrap_err()
        .to_string();
    assert!(err.contains("element M") && err.contains("marker"), "{err}");
}

// ---------------------------------------------------------------- gradients

/// A line with every tracking path: a drift, a tilted misaligned quadrupole and a sextupole at
/// second order, a quadrupole and a drift with drift_kick_drift, a linear sector bend, read at
/// two markers.
fn gradient_lattice() -> Lattice {
    let config = json!({
        "kind": "beamline",
        "species": "proton",
        "kinetic_energy_ev": 1e8,
        "beam": {"sigma_x": 2e-3, "sigma_px": 1e-3, "sigma_y": 1.5e-3, "sigma_py": 8e-4,
                 "sigma_tau": 1e-3, "sigma_p": 2e-3, "mu_x": 3e-4, "cov_x_p": 1e-6},
        "elements": [
            {"type": "drift", "name": "D1", "length": 0.8},
            {"type": "quadrupole", "name": "Q1", "length": 0.3, "k1": 3.1, "tilt": 0.15,
             "misalignment": [2e-4, -1e-4]},
            {"type": "sextupole", "name": "S1", "length": 0.25, "k2": 120.0, "tilt": -0.2,
             "misalignment": [-3e-4, 2e-4]},
            {"type": "marker", "name": "M1"},
            {"type": "quadrupole", "name": "Q2", "length": 0.3, "k1": -2.2, "tilt": 0.1,
             "misalignment": [1e-4, 2e-4]},
            {"type": "dipole", "name": "B1", "length": 1.0, "angle": 0.2, "e1": 0.05},
            {"type": "drift", "name": "D2", "length": 1.1},
            {"type": "marker", "name": "M2"},
        ],
        "inputs": ["Q1.k1"],
        "measurements": ["M2.sigma_x"],
    });
    Lattice::from_config(&config).unwrap()
}

fn gradient_setup() -> (
    Lattice,
    ParticleTracker,
    ParticleBeam,
    Vec<ParticleMeasurement>,
    Vec<Path>,
) {
    let lattice = gradient_lattice();
    let mut tracker = ParticleTracker::new(&lattice);
    tracker
        .set_method(&lattice, "Q1", TrackingMethod::SecondOrder)
        .unwrap();
    tracker
        .set_method(&lattice, "D1", TrackingMethod::SecondOrder)
        .unwrap();
    tracker
        .set_method(
            &lattice,
            "Q2",
            TrackingMethod::DriftKickDrift { num_steps: 2 },
        )
        .unwrap();
    tracker
        .set_method(
            &lattice,
            "D2",
            TrackingMethod::DriftKickDrift { num_steps: 1 },
        )
        .unwrap();
    let (mu, cov) = diffmpc::beam::moments::beam_moments(&lattice.beam);
    let beam = ParticleBeam::gaussian(&mu, &cov, 400, 5, &lattice.species).unwrap();
    let measurements: Vec<ParticleMeasurement> = [
        "M1.sigma_x",
        "M1.mu_y",
        "M1.emittance_x",
        "M2.sigma_x",
        "M2.sigma_y",
        "M2.mu_x",
        "M2.cov_x_px",
        "M2.normalized_emittance_y",
        "M2.projected_emittance_x",
    ]
    .iter()
    .map(|t| ParticleMeasurement::parse(&lattice, t).unwrap())
    .collect();
    let mut paths = vec![];
    for (index, e) in lattice.elements.iter().enumerate() {
        for &key in e.element.optics().keys() {
            paths.push(Path::Element { index, key });
        }
    }
    (lattice, tracker, beam, measurements, paths)
}

/// Fixed pseudo-random numbers in (−1, 1) (the tests need reproducible random points).
fn noise(seed: u64, n: usize) -> Vec<f64> {
    let mut s = seed;
    (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
        })
        .collect()
}

/// L = ⟨ȳ, y⟩ for a fixed ȳ.
fn loss(
    lattice: &Lattice,
    tracker: &ParticleTracker,
    beam: &ParticleBeam,
    m: &[ParticleMeasurement],
    y_bar: &[f64],
) -> f64 {
    let y = tracker.measure(lattice, beam, m).unwrap();
    y.iter().zip(y_bar).map(|(a, b)| a * b).sum()
}

fn y_bar(
    lattice: &Lattice,
    tracker: &ParticleTracker,
    beam: &ParticleBeam,
    m: &[ParticleMeasurement],
) -> Vec<f64> {
    // ȳ scaled by 1/y so every measurement weighs alike whatever its unit.
    let y = tracker.measure(lattice, beam, m).unwrap();
    y.iter()
        .zip(noise(3, y.len()))
        .map(|(y, r)| r / y.abs())
        .collect()
}

#[test]
fn key_gradients_match_central_differences() {
    let (lattice, tracker, beam, m, paths) = gradient_setup();
    let yb = y_bar(&lattice, &tracker, &beam, &m);
    let grad = tracker
        .measure_vjp(&lattice, &beam, &m, &yb, &paths)
        .unwrap();
    for (path, &g) in paths.iter().zip(&grad.paths) {
        let value = lattice.get(path);
        // Steps of 1e-6 of the key's value, floored at 1e-6 of a typical magnitude of that key
        // (1 mm offsets, 0.1 for strengths, angles and lengths) so a key that sits at 0 still
        // moves far above rounding.
        let typical = match path {
            Path::Element {
                key: Key::MisalignmentX | Key::MisalignmentY,
                ..
            } => 1e-3,
            _ => 0.1,
        };
        let h = 1e-6 * value.abs().max(typical);
        let at = |v: f64| {
            let mut l = lattice.clone();
            l.set(path, v);
            loss(&l, &tracker, &beam, &m, &yb)
        };
        let fd = (at(value + h) - at(value - h)) / (2.0 * h);
        let name = lattice.path_name(path);
        // Central differences at h ~ 1e-6 relative: truncation ~h², rounding ~1e-16/h; 1e-6
        // relative (of the larger of the two, floored for keys with ~zero effect).
        let err = (g - fd).abs() / g.abs().max(fd.abs()).max(1e-6);
        assert!(
            err <= 1e-6,
            "{name}: VJP {g:e}, central difference {fd:e} (error {err:e})"
        );
    }
}

#[test]
fn particle_gradients_pass_the_taylor_test_at_second_order() {
    let (lattice, tracker, beam, m, paths) = gradient_setup();
    let yb = y_bar(&lattice, &tracker, &beam, &m);
    let grad = tracker
        .measure_vjp(&lattice, &beam, &m, &yb, &paths)
        .unwrap();
    // A random direction in particle space, scaled per coordinate by the beam's spread.
    let (_, cov) = moments(&beam);
    let r = noise(9, beam.len() * 6);
    let direction: Vec<Particle> = (0..beam.len())
        .map(|n| {
            let mut d = [0.0; 7];
            for k in 0..6 {
                d[k] = r[6 * n + k] * cov[(k, k)].sqrt();
            }
            d
        })
        .collect();
    let slope: f64 = grad
        .particles
        .iter()
        .zip(&direction)
        .map(|(g, d)| g.iter().zip(d).map(|(a, b)| a * b).sum::<f64>())
        .sum();
    let l0 = loss(&lattice, &tracker, &beam, &m, &yb);
    let remainder = |h: f64| {
        let mut moved = beam.clone();
        for (p, d) in moved.particles.iter_mut().zip(&direction) {
            for k in 0..6 {
                p[k] += h * d[k];
            }
        }
        (loss(&lattice, &tracker, &moved, &m, &yb) - l0 - h * slope).abs()
    };
    // |L(x + h d) − L(x) − h ∇L·d| = O(h²): halving h divides it by ~4 (order ≈ 2), where it
    // would stay O(h) (ratio 2) with a wrong gradient.
    let hs = [1e-2, 5e-3, 2.5e-3];
    let rs: Vec<f64> = hs.iter().map(|&h| remainder(h)).collect();
    for w in rs.windows(2) {
        let order = (w[0] / w[1]).log2();
        assert!(
            (order - 2.0).abs() < 0.3,
            "Taylor remainders {rs:?}: order {order}"
        );
    }
    // And the directional derivative itself against a central difference.
    let h = 1e-5;
    let mut plus = beam.clone();
    let mut minus = beam.clone();
    for ((p, q), d) in plus
        .particles
        .iter_mut()
        .zip(minus.particles.iter_mut())
        .zip(&direction)
    {
        for k in 0..6 {
            p[k] += h * d[k];
            q[k] -= h * d[k];
        }
    }
    let fd = (loss(&lattice, &tracker, &plus, &m, &yb) - loss(&lattice, &tracker, &minus, &m, &yb))
        / (2.0 * h);
    let err = (fd - slope).abs() / slope.abs();
    assert!(
        err <= 1e-6,
        "∇L·d {slope:e} vs central difference {fd:e} ({err:e})"
    );
}

#[test]
fn checkpoint_interval_changes_no_bit_of_the_gradient() {
    let (lattice, mut tracker, beam, m, paths) = gradient_setup();
    let yb = y_bar(&lattice, &tracker, &beam, &m);
    let mut results = vec![];
    for k in [1, 3, lattice.elements.len()] {
        tracker.checkpoint_every = k;
        results.push(
            tracker
                .measure_vjp(&lattice, &beam, &m, &yb, &paths)
                .unwrap(),
        );
    }
    assert_eq!(results[0], results[1]);
    assert_eq!(results[0], results[2]);
}

#[test]
fn beam_paths_are_refused_with_a_reason() {
    let (lattice, tracker, beam, m, _) = gradient_setup();
    let path = Path::Beam(diffmpc::beam::moments::BeamKey::Sigma(0));
    let err = tracker
        .measure_vjp(&lattice, &beam, &m, &vec![1.0; m.len()], &[path])
        .unwrap_err()
        .to_string();
    assert!(err.contains("beam.sigma_x"), "{err}");
}

#[test]
fn vjp_and_jvp_satisfy_the_dot_product_identity() {
    let (lattice, tracker, beam, m, paths) = gradient_setup();
    let yb = y_bar(&lattice, &tracker, &beam, &m);
    let grad = tracker
        .measure_vjp(&lattice, &beam, &m, &yb, &paths)
        .unwrap();
    let key_dots: Vec<f64> = noise(21, paths.len())
        .iter()
        .zip(&paths)
        .map(|(r, p)| r * lattice.get(p).abs().max(1e-3))
        .collect();
    let r = noise(22, beam.len() * 7);
    let particle_dots: Vec<Particle> = (0..beam.len())
        .map(|n| std::array::from_fn(|k| if k < 6 { r[7 * n + k] * 1e-3 } else { 0.0 }))
        .collect();
    let y_dot = tracker
        .measure_jvp(&lattice, &beam, &m, &paths, &key_dots, &particle_dots)
        .unwrap();
    let lhs: f64 = yb.iter().zip(&y_dot).map(|(a, b)| a * b).sum();
    let rhs: f64 = grad
        .paths
        .iter()
        .zip(&key_dots)
        .map(|(a, b)| a * b)
        .sum::<f64>()
        + grad
            .particles
            .iter()
            .zip(&particle_dots)
            .map(|(g, d)| g.iter().zip(d).map(|(a, b)| a * b).sum::<f64>())
            .sum::<f64>();
    // Two independent sweeps (tangents forward, cotangents backward) of the same linearisation:
    // equal up to the rounding of ~10⁴-term sums.
    let err = (lhs - rhs).abs() / lhs.abs().max(rhs.abs());
    assert!(
        err <= 1e-11,
        "⟨ȳ, J v⟩ = {lhs:e}, ⟨Jᵀȳ, v⟩ = {rhs:e} (error {err:e})"
    );
}

#[test]
fn space_charge_kick_matches_cheetah_on_the_same_particles_and_grid() {
    use diffmpc::beam::particles::space_charge::SpaceChargeKick;
    use diffmpc::beam::species::{Relativistic, Species};
    let fixture = read("tests/data/beam/particles_space_charge.json");
    let species = Species::ELECTRON;
    assert_eq!(
        species.mass_ev,
        fixture["electron_mass_ev"].as_f64().unwrap()
    );
    let rel = Relativistic::new(fixture["energy_ev"].as_f64().unwrap(), &species).unwrap();
    let incoming = particles(&fixture["particles"]);
    let mut beam = ParticleBeam::new(incoming.clone(), &species).unwrap();
    beam.charges_c = fixture["charges_c"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    let s = &fixture["settings"];
    let kick = SpaceChargeKick {
        effect_length_m: s["effect_length"].as_f64().unwrap(),
        grid_shape: std::array::from_fn(|k| s["grid_shape"][k].as_u64().unwrap() as usize),
        grid_extent_sigmas: [
            s["grid_extent_x"].as_f64().unwrap(),
            s["grid_extent_y"].as_f64().unwrap(),
            s["grid_extent_tau"].as_f64().unwrap(),
        ],
    };
    kick.apply(&mut beam, &rel, &species).unwrap();
    let theirs = particles(&fixture["particles_out"]);
    // The kick Δ = out − in of each momentum, relative to the largest kick of that coordinate:
    // the two codes sum the deposit and the FFTs in different orders (rounding ~1e-16 of the
    // field, grown by the 32³-point transforms; measured 7.3e-13), so the 1e-12 is
    // taken relative to the largest kick (a kick is ~20 % of the momentum spread here).
    let mut worst: f64 = 0.0;
    for k in [1, 3, 5] {
        let scale = theirs
            .iter()
            .zip(&incoming)
            .map(|(t, i)| (t[k] - i[k]).abs())
            .fold(0.0, f64::max);
        assert!(scale > 0.0);
        for (n, ((a, b), i)) in beam
            .particles
            .iter()
            .zip(&theirs)
            .zip(&incoming)
            .enumerate()
        {
            let err = ((a[k] - i[k]) - (b[k] - i[k])).abs() / scale;
            worst = worst.max(err);
            assert!(
                err <= 1e-12,
                "particle {n}[{k}]: kick {} vs Cheetah {} (error {err:e} of the largest kick)",
                a[k] - i[k],
                b[k] - i[k]
            );
        }
    }
    for (a, b) in beam.particles.iter().zip(&theirs) {
        for k in [0, 2, 4] {
            assert_close("position", a[k], b[k], 1e-15, 1e-3);
        }
    }
    eprintln!("space charge: worst kick error {worst:e} of the largest kick");
}

#[test]
fn a_space_charge_kick_in_the_tracker_acts_at_its_element_exit() {
    use diffmpc::beam::particles::space_charge::SpaceChargeKick;
    let lattice = single_element_lattice(&json!({"type": "drift", "length": 0.4}), 1e9);
    let (mu, cov) = diffmpc::beam::moments::beam_moments(&lattice.beam);
    let mut beam = ParticleBeam::gaussian(&mu, &cov, 300, 4, &lattice.species).unwrap();
    beam.charges_c = vec![1e-9 / 300.0; 300];
    let kick = SpaceChargeKick {
        effect_length_m: 0.4,
        grid_shape: [8, 8, 8],
        grid_extent_sigmas: [3.0, 3.0, 3.0],
    };
    let mut tracker = ParticleTracker::new(&lattice);
    tracker.space_charge.push((0, kick.clone()));
    let ours = tracker.track(&lattice, &beam, |_, _| {}).unwrap();
    let mut expected = ParticleTracker::new(&lattice)
        .track(&lattice, &beam, |_, _| {})
        .unwrap();
    kick.apply(&mut expected, &lattice.rel, &lattice.species)
        .unwrap();
    assert_eq!(ours, expected);
    assert_ne!(
        ours.particles,
        ParticleTracker::new(&lattice)
            .track(&lattice, &beam, |_, _| {})
            .unwrap()
            .particles
    );
    tracker.space_charge.push((2, kick));
    let err = tracker
        .track(&lattice, &beam, |_, _| {})
        .unwrap_err()
        .to_string();
    assert!(err.contains("space-charge kick after element 2"), "{err}");
}

/// The space-charge fixture's particles and charges (Cheetah's, 10 MeV electrons, 1 nC), and a
/// kick on a coarser grid.
fn space_charge_setup() -> (
    ParticleBeam,
    diffmpc::beam::species::Relativistic,
    diffmpc::beam::species::Species,
    diffmpc::beam::particles::space_charge::SpaceChargeKick,
) {
    use diffmpc::beam::particles::space_charge::SpaceChargeKick;
    use diffmpc::beam::species::{Relativistic, Species};
    let fixture = read("tests/data/beam/particles_space_charge.json");
    let species = Species::ELECTRON;
    let rel = Relativistic::new(fixture["energy_ev"].as_f64().unwrap(), &species).unwrap();
    let mut beam = ParticleBeam::new(particles(&fixture["particles"]), &species).unwrap();
    beam.charges_c = fixture["charges_c"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    // Survival weights away from 1, so the weighted deposit and covariance are exercised.
    beam.survival = noise(91, beam.len())
        .iter()
        .map(|v| 0.75 + 0.25 * v)
        .collect();
    let kick = SpaceChargeKick {
        effect_length_m: 0.5,
        grid_shape: [8, 9, 10],
        grid_extent_sigmas: [3.0, 3.5, 4.0],
    };
    (beam, rel, species, kick)
}

/// Per-coordinate spread of the particles (to scale directions and cotangents).
fn spreads(beam: &ParticleBeam) -> [f64; 7] {
    let n = beam.len() as f64;
    std::array::from_fn(|k| {
        let m = beam.particles.iter().map(|p| p[k]).sum::<f64>() / n;
        (beam
            .particles
            .iter()
            .map(|p| (p[k] - m).powi(2))
            .sum::<f64>()
            / n)
            .sqrt()
    })
}

fn direction(beam: &ParticleBeam, seed: u64) -> Vec<Particle> {
    let s = spreads(beam);
    let z = noise(seed, 7 * beam.len());
    (0..beam.len())
        .map(|i| std::array::from_fn(|k| if k == 6 { 0.0 } else { z[7 * i + k] * s[k] }))
        .collect()
}

/// The kick's change of the particles, K(x) − x (its derivative is the JVP minus the identity).
fn kicked_minus_identity(
    beam: &ParticleBeam,
    kick: &diffmpc::beam::particles::space_charge::SpaceChargeKick,
    rel: &diffmpc::beam::species::Relativistic,
    species: &diffmpc::beam::species::Species,
    along: &[Particle],
    eps: f64,
) -> Vec<Particle> {
    let mut b = beam.clone();
    for (p, v) in b.particles.iter_mut().zip(along) {
        for k in 0..6 {
            p[k] += eps * v[k];
        }
    }
    let start = b.particles.clone();
    kick.apply(&mut b, rel, species).unwrap();
    b.particles
        .iter()
        .zip(&start)
        .map(|(a, s)| std::array::from_fn(|k| a[k] - s[k]))
        .collect()
}

#[test]
fn space_charge_jvp_matches_central_differences() {
    let (beam, rel, species, kick) = space_charge_setup();
    let v = direction(&beam, 5);
    let mut jv = v.clone();
    kick.apply_jvp(&beam, &rel, &species, &mut jv).unwrap();
    // 1e-5 of each coordinate's spread: at 1e-6 rounding (~1e-6 of the largest derivative)
    // dominates, the truncation error is ~1e-10 here.
    let eps = 1e-5;
    let plus = kicked_minus_identity(&beam, &kick, &rel, &species, &v, eps);
    let minus = kicked_minus_identity(&beam, &kick, &rel, &species, &v, -eps);
    let s = spreads(&beam);
    let mut worst: f64 = 0.0;
    for k in [1, 3, 5] {
        // Relative to the largest derivative of that coordinate.
        let fd: Vec<f64> = plus
            .iter()
            .zip(&minus)
            .map(|(a, b)| (a[k] - b[k]) / (2.0 * eps))
            .collect();
        let ad: Vec<f64> = jv.iter().zip(&v).map(|(j, v)| j[k] - v[k]).collect();
        let scale = fd.iter().fold(0.0_f64, |m, x| m.max(x.abs()));
        assert!(
            scale > 1e-3 * s[k],
            "coordinate {k}: a negligible kick derivative {scale:e}"
        );
        for (i, (a, b)) in ad.iter().zip(&fd).enumerate() {
            let err = (a - b).abs() / scale;
            worst = worst.max(err);
            assert!(
                err <= 1e-6,
                "particle {i}[{k}]: JVP {a:e}, central difference {b:e} ({err:e})"
            );
        }
    }
    // Positions do not move (τ to rounding: it goes through z = −β τ and back), and the affine
    // coordinate stays constant.
    for (j, v) in jv.iter().zip(&v) {
        for k in [0, 2, 4, 6] {
            assert!(
                (j[k] - v[k]).abs() <= 1e-15 * v[k].abs(),
                "{k}: {} vs {}",
                j[k],
                v[k]
            );
        }
    }
    eprintln!("space charge JVP vs central differences: worst {worst:e} of the largest derivative");
}

#[test]
fn space_charge_jvp_passes_the_taylor_test_at_second_order() {
    let (beam, rel, species, kick) = space_charge_setup();
    let v = direction(&beam, 6);
    let mut jv = v.clone();
    kick.apply_jvp(&beam, &rel, &species, &mut jv).unwrap();
    let base = kicked_minus_identity(&beam, &kick, &rel, &species, &v, 0.0);
    let remainder = |eps: f64| -> f64 {
        let moved = kicked_minus_identity(&beam, &kick, &rel, &species, &v, eps);
        let mut r = 0.0;
        for ((m, b), (j, v)) in moved.iter().zip(&base).zip(jv.iter().zip(&v)) {
            for k in [1, 3, 5] {
                r += (m[k] - b[k] - eps * (j[k] - v[k])).powi(2);
            }
        }
        r.sqrt()
    };
    // Small steps: the CIC weights are piecewise linear, and a larger step would cross a cell
    // boundary of some particle (a kink, where the remainder is first order).
    let steps = [4e-5, 2e-5, 1e-5];
    let r: Vec<f64> = steps.iter().map(|&e| remainder(e)).collect();
    for w in r.windows(2) {
        let order = (w[0] / w[1]).log2();
        assert!(
            (order - 2.0).abs() < 0.15,
            "remainders {r:?}: order {order} (expected 2)"
        );
    }
}

#[test]
fn space_charge_vjp_and_jvp_satisfy_the_dot_product_identity() {
    let (beam, rel, species, kick) = space_charge_setup();
    let v = direction(&beam, 7);
    let mut jv = v.clone();
    kick.apply_jvp(&beam, &rel, &species, &mut jv).unwrap();
    let s = spreads(&beam);
    let z = noise(8, 7 * beam.len());
    let yb: Vec<Particle> = (0..beam.len())
        .map(|i| std::array::from_fn(|k| if k == 6 { 0.0 } else { z[7 * i + k] / s[k] }))
        .collect();
    let mut jt = yb.clone();
    kick.apply_vjp(&beam, &rel, &species, &mut jt).unwrap();
    // The kick's part alone (the identity's share ⟨ȳ, v⟩ cancels on both sides).
    let identity: f64 = yb
        .iter()
        .zip(&v)
        .map(|(a, b)| (0..7).map(|k| a[k] * b[k]).sum::<f64>())
        .sum();
    let lhs: f64 = yb
        .iter()
        .zip(&jv)
        .map(|(a, b)| (0..7).map(|k| a[k] * b[k]).sum::<f64>())
        .sum::<f64>()
        - identity;
    let rhs: f64 = jt
        .iter()
        .zip(&v)
        .map(|(a, b)| (0..7).map(|k| a[k] * b[k]).sum::<f64>())
        .sum::<f64>()
        - identity;
    let err = (lhs - rhs).abs() / lhs.abs();
    assert!(
        lhs.abs() > 1e-3 * identity.abs(),
        "a negligible kick: {lhs:e} vs {identity:e}"
    );
    assert!(
        err <= 1e-10,
        "⟨ȳ, J v⟩ − ⟨ȳ, v⟩ = {lhs:e}, ⟨Jᵀȳ, v⟩ − ⟨ȳ, v⟩ = {rhs:e} (error {err:e})"
    );
}

#[test]
fn gradients_through_a_tracker_with_space_charge_match_central_differences() {
    use diffmpc::beam::particles::space_charge::SpaceChargeKick;
    let (beam, _, _, _) = space_charge_setup();
    let config = json!({
        "kind": "beamline",
        "species": "electron",
        "energy_ev": 1e7,
        "beam": {"sigma_x": 1e-3, "sigma_px": 1e-3, "sigma_y": 1e-3, "sigma_py": 1e-3,
                 "sigma_tau": 1e-3, "sigma_p": 1e-3},
        "elements": [
            {"type": "drift", "name": "D1", "length": 0.3},
            {"type": "quadrupole", "name": "Q", "length": 0.1, "k1": 4.0},
            {"type": "drift", "name": "D2", "length": 0.5},
            {"type": "marker", "name": "M"}
        ],
        "inputs": ["Q.k1"],
        "measurements": ["M.sigma_x", "M.sigma_y", "M.mu_px"],
    });
    let lattice = Lattice::from_config(&config).unwrap();
    let mut tracker = ParticleTracker::new(&lattice);
    tracker.checkpoint_every = 2;
    for (at, length) in [(0, 0.3), (2, 0.5)] {
        tracker.space_charge.push((
            at,
            SpaceChargeKick {
                effect_length_m: length,
                grid_shape: [8, 8, 8],
                grid_extent_sigmas: [3.0, 3.0, 3.0],
            },
        ));
    }
    let m = ParticleMeasurement::from_lattice(&lattice);
    let paths = [
        Path::Element {
            index: 1,
            key: Key::K1,
        },
        Path::Element {
            index: 2,
            key: Key::Length,
        },
    ];
    let yb = [1.0 / 1e-3, -0.7 / 1e-3, 0.4 / 1e-3];
    let g = tracker
        .measure_vjp(&lattice, &beam, &m, &yb, &paths)
        .unwrap();
    let without = ParticleTracker::new(&lattice)
        .measure(&lattice, &beam, &m)
        .unwrap();
    let with = tracker.measure(&lattice, &beam, &m).unwrap();
    assert!(
        (with[0] - without[0]).abs() > 1e-3 * without[0],
        "{with:?} vs {without:?}"
    );
    let value = |l: &Lattice, b: &ParticleBeam| -> f64 {
        let y = tracker.measure(l, b, &m).unwrap();
        y.iter().zip(&yb).map(|(a, b)| a * b).sum()
    };
    for (p, path) in paths.iter().enumerate() {
        let x0 = lattice.get(path);
        let h = 1e-6 * x0.abs();
        let mut lp = lattice.clone();
        lp.set(path, x0 + h);
        let mut lm = lattice.clone();
        lm.set(path, x0 - h);
        let fd = (value(&lp, &beam) - value(&lm, &beam)) / (2.0 * h);
        let err = (g.paths[p] - fd).abs() / fd.abs();
        assert!(
            err <= 1e-6,
            "path {p}: VJP {:e}, central difference {fd:e} ({err:e})",
            g.paths[p]
        );
    }
    // Particles: the VJP against the JVP (dot product) and against a central difference.
    let v = direction(&beam, 9);
    let ydot = tracker
        .measure_jvp(&lattice, &beam, &m, &paths, &[0.0, 0.0], &v)
        .unwrap();
    let lhs: f64 = ydot.iter().zip(&yb).map(|(a, b)| a * b).sum();
    let rhs: f64 = g
        .particles
        .iter()
        .zip(&v)
        .map(|(a, b)| (0..6).map(|k| a[k] * b[k]).sum::<f64>())
        .sum();
    assert!((lhs - rhs).abs() <= 1e-10 * lhs.abs(), "{lhs:e} vs {rhs:e}");
    let eps = 1e-6;
    let shifted = |e: f64| {
        let mut b = beam.clone();
        for (p, d) in b.particles.iter_mut().zip(&v) {
            for k in 0..6 {
                p[k] += e * d[k];
            }
        }
        value(&lattice, &b)
    };
    let fd = (shifted(eps) - shifted(-eps)) / (2.0 * eps);
    assert!(
        (fd - lhs).abs() <= 1e-6 * lhs.abs(),
        "JVP {lhs:e}, central difference {fd:e}"
    );
}

#[test]
fn tracking_and_gradients_are_bit_identical_for_any_thread_count() {
    let (lattice, tracker, _, m, paths) = gradient_setup();
    // More particles than one rayon chunk (2048), so the chunk sums are really split.
    let (mu, cov) = diffmpc::beam::moments::beam_moments(&lattice.beam);
    let beam = ParticleBeam::gaussian(&mu, &cov, 5000, 8, &lattice.species).unwrap();
    let yb = vec![1.0; m.len()];
    let run = |threads: usize| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| {
                (
                    tracker.measure(&lattice, &beam, &m).unwrap(),
                    tracker
                        .measure_vjp(&lattice, &beam, &m, &yb, &paths)
                        .unwrap(),
                )
            })
    };
    let one = run(1);
    assert_eq!(one, run(3));
    assert_eq!(one, run(8));
}

#[test]
fn malformed_particle_beams_are_refused_with_the_particle_named() {
    let species = diffmpc::beam::species::Species::PROTON;
    let good = [1e-3, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0];
    let err = ParticleBeam::new(
        vec![good, [1e-3, f64::NAN, 0.0, 0.0, 0.0, 0.0, 1.0]],
        &species,
    )
    .unwrap_err()
    .to_string();
    assert!(
        err.contains("particle 1") && err.contains("coordinate 1"),
        "{err}"
    );
    let err = ParticleBeam::new(vec![good, [0.0; 7]], &species)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("particle 1") && err.contains("affine"),
        "{err}"
    );
    let err = ParticleBeam::new(vec![good], &species)
        .unwrap_err()
        .to_string();
    assert!(err.contains("at least 2"), "{err}");
    let mut beam = ParticleBeam::new(vec![good, good], &species).unwrap();
    beam.survival = vec![0.0, 0.0];
    assert!(beam
        .validate()
        .unwrap_err()
        .to_string()
        .contains("survival"));
    beam.survival = vec![1.0];
    assert!(beam
        .validate()
        .unwrap_err()
        .to_string()
        .contains("2 particles but 2 charges and 1 survival"));
}

#[test]
fn a_screen_drops_particles_off_its_sensor_and_refuses_an_empty_one() {
    let species = diffmpc::beam::species::Species::PROTON;
    let beam = ParticleBeam::new(
        vec![
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0],
            [0.5e-3, 0.0, -0.5e-3, 0.0, 0.0, 0.0, 1.0],
            [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0],
        ],
        &species,
    )
    .unwrap();
    let screen = Screen {
        resolution: [4, 2],
        pixel_size_m: [1e-3, 1e-3],
        binning: 1,
        misalignment_m: [0.0, 0.0],
    };
    let image = screen.histogram(&beam).unwrap();
    let q = diffmpc::beam::particles::ELEMENTARY_CHARGE_C;
    // Row 1 (y ∈ [0, 1 mm)), column 2 (x ∈ [0, 1 mm)) holds the on-axis particle; row 0 column 2
    // the second; the third is 1 m off the sensor.
    assert_eq!(image, vec![0.0, 0.0, q, 0.0, 0.0, 0.0, q, 0.0]);
    let empty = Screen {
        binning: 8,
        ..screen
    };
    assert!(empty.histogram(&beam).is_err());
}

/// The space-charge kick and its derivatives are the same to the bit in a pool of 1 and of 3
/// threads, on a beam of several scatter blocks (the partial grids are added in block order).
#[test]
fn space_charge_results_do_not_depend_on_the_thread_count() {
    let (small, rel, species, kick) = space_charge_setup();
    // Tile the fixture's particles (shifted a little per copy) past three blocks of 2048.
    let count = 3 * 2048 + 17;
    let jitter = noise(7, 7 * count);
    let spread = spreads(&small);
    let pick = |i: usize| i % small.len();
    let mut beam = ParticleBeam::new(
        (0..count)
            .map(|i| {
                std::array::from_fn(|k| {
                    let p = small.particles[pick(i)][k];
                    if k == 6 {
                        p
                    } else {
                        p + 0.05 * spread[k] * jitter[7 * i + k]
                    }
                })
            })
            .collect(),
        &species,
    )
    .unwrap();
    beam.charges_c = (0..count).map(|i| small.charges_c[pick(i)]).collect();
    beam.survival = (0..count).map(|i| small.survival[pick(i)]).collect();
    let along = direction(&beam, 12);
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let mut kicked = beam.clone();
            kick.apply(&mut kicked, &rel, &species).unwrap();
            let mut dot = along.clone();
            kick.apply_jvp(&beam, &rel, &species, &mut dot).unwrap();
            let mut bar = along.clone();
            kick.apply_vjp(&beam, &rel, &species, &mut bar).unwrap();
            (kicked.particles, dot, bar)
        })
    };
    let bits = |v: &[Particle]| -> Vec<u64> { v.iter().flatten().map(|x| x.to_bits()).collect() };
    let (one, three) = (run(1), run(3));
    assert!(bits(&one.0) == bits(&three.0), "forward differs");
    assert!(bits(&one.1) == bits(&three.1), "JVP differs");
    assert!(bits(&one.2) == bits(&three.2), "VJP differs");
    assert!(one.0.iter().zip(&beam.particles).any(|(a, b)| a[1] != b[1]));
}
