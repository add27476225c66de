//! Particle beams through a cavity (issue 15): Cheetah 0.8.4's `Cavity.track` on a `ParticleBeam`,
//! the reference energy carried to every element downstream.
//!
//! - one cavity, and drift–quad–cavity–drift–quad–screen lines, against Cheetah on the same
//!   particles (`tests/data/beam/particles_cavity.json`, generator
//!   `scripts/fixtures/cheetah_cavity_particles.py`: electrons and protons, standing and traveling
//!   wave, on and off crest), τ and p also against 60-digit values;
//! - gradients through two cavities and energy-dependent elements downstream (dipole, normalized
//!   emittance): key gradients vs central differences, the VJP/JVP dot-product identity, particle
//!   gradients' Taylor order; what has no energy derivative is refused with the element named.

use diffmpc::beam::lattice::Path;
use diffmpc::beam::optics::Key;
use diffmpc::beam::particles::statistics::moments;
use diffmpc::beam::particles::tracker::{reference_energies, ParticleMeasurement};
use diffmpc::beam::particles::{Particle, ParticleBeam, ParticleTracker, TrackingMethod};
use diffmpc::beam::Lattice;
use diffmpc::core::config::parse_json;
use serde_json::{json, Value};

fn fixture() -> Value {
    let path = format!(
        "{}/tests/data/beam/particles_cavity.json",
        env!("CARGO_MANIFEST_DIR")
    );
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
    parse_json(&text).unwrap()
}

fn particles(v: &Value) -> Vec<Particle> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|row| std::array::from_fn(|k| row[k].as_f64().unwrap()))
        .collect()
}

fn cavity_config(case: &Value) -> Value {
    let k = &case["keys"];
    json!({"type": "cavity", "name": "C", "length": k["length"], "voltage": k["voltage"],
           "phase": k["phase"], "frequency": k["frequency"], "cavity_type": case["cavity_type"]})
}

/// A beam block for the config (the particles are the fixture's; these keys are unused).
fn beam_block() -> Value {
    json!({"sigma_x": 1e-3, "sigma_px": 1e-4, "sigma_y": 1e-3, "sigma_py": 1e-4,
           "sigma_tau": 1e-4, "sigma_p": 1e-3})
}

fn lattice(case: &Value, elements: Vec<Value>) -> Lattice {
    Lattice::from_config(&json!({
        "kind": "beamline", "species": case["species"], "energy_ev": case["energy_ev"],
        "beam": beam_block(), "elements": elements,
        "inputs": ["C.voltage"], "measurements": ["C.sigma_x"],
    }))
    .unwrap()
}

fn line_elements(case: &Value) -> Vec<Value> {
    vec![
        json!({"type": "drift", "name": "D1", "length": case["drift_lengths"][0]}),
        json!({"type": "quadrupole", "name": "Q1", "length": 0.2, "k1": case["k1"][0]}),
        cavity_config(case),
        json!({"type": "drift", "name": "D2", "length": case["drift_lengths"][1]}),
        json!({"type": "quadrupole", "name": "Q2", "length": 0.25, "k1": case["k1"][1]}),
        json!({"type": "screen", "name": "SCR"}),
    ]
}

/// The worst error of each column of `ours` against `theirs`, relative to that column's largest
/// |value| (coordinates cross zero, so an entry-wise relative error has no meaning).
fn column_errors(ours: &[Particle], theirs: &[Particle]) -> [f64; 7] {
    assert_eq!(ours.len(), theirs.len());
    std::array::from_fn(|k| {
        let scale = theirs
            .iter()
            .fold(0.0f64, |m, p| m.max(p[k].abs()))
            .max(1e-300);
        ours.iter()
            .zip(theirs)
            .fold(0.0f64, |m, (a, b)| m.max((a[k] - b[k]).abs() / scale))
    })
}

/// Cheetah's float64 τ after an active cavity carries the rounding of its T566, T556, T555 (and
/// the standing wave's R55), whose numerators cancel to O(dγ), O(dγ²), O(dγ³) before dividing by
/// the same powers (CONVENTIONS §"Cavity"; `src/beam/cavity.rs` cancels them exactly). On these
/// particles Cheetah's τ after the cavity is off its 60-digit value by up to 8.3e-13 of τ's
/// column scale (lines[4], 100 MeV protons on crest; measured by the generator's data), which
/// still fits 1e-12: τ is held to 1e-12 against Cheetah as every other column, and ours also to
/// 1e-12 against the 60-digit values (where it is ~1e-14); the worst of each is printed.
const TAU_VS_CHEETAH: f64 = 1e-12;

#[test]
fn a_cavity_tracks_particles_and_energy_as_cheetah() {
    let data = fixture();
    let (mut worst, mut worst_tau, mut worst_exact) = (0.0f64, 0.0f64, 0.0f64);
    let mut kinds = std::collections::BTreeSet::new();
    for (n, case) in data["alone"].as_array().unwrap().iter().enumerate() {
        let what = format!(
            "alone[{n}] {} {} {}",
            case["species"], case["cavity_type"], case["regime"]
        );
        kinds.insert(format!("{} {}", case["cavity_type"], case["regime"]));
        let lattice = lattice(case, vec![cavity_config(case)]);
        let beam = ParticleBeam::new(particles(&case["particles"]), &lattice.species).unwrap();
        let tracker = ParticleTracker::new(&lattice);
        let out = tracker.track(&lattice, &beam, |_, _| {}).unwrap();
        let theirs = particles(&case["out_particles"]);
        let err = column_errors(&out.particles, &theirs);
        for (k, e) in err.iter().enumerate() {
            if k == 4 {
                assert!(*e <= TAU_VS_CHEETAH, "{what}: τ vs Cheetah {e:e}");
                worst_tau = worst_tau.max(*e);
            } else {
                assert!(*e <= 1e-12, "{what}: column {k} vs Cheetah {e:e}");
                worst = worst.max(*e);
            }
        }
        // τ and p against 60 digits.
        let exact: Vec<Particle> = case["exact_tau_p"]
            .as_array()
            .unwrap()
            .iter()
            .map(|tp| {
                let mut p = [0.0; 7];
                p[4] = tp[0].as_f64().unwrap();
                p[5] = tp[1].as_f64().unwrap();
                p
            })
            .collect();
        let err = column_errors(&out.particles, &exact);
        for k in [4, 5] {
            assert!(
                err[k] <= 1e-12,
                "{what}: column {k} vs 60 digits {:e}",
                err[k]
            );
            worst_exact = worst_exact.max(err[k]);
        }
        let energy = reference_energies(&lattice).unwrap()[1].energy_ev;
        let cheetah = case["out_energy"].as_f64().unwrap();
        assert!(
            (energy - cheetah).abs() <= 1e-15 * cheetah,
            "{what}: energy {energy} vs {cheetah}"
        );
    }
    assert_eq!(kinds.len(), 4, "both cavity types, on and off crest");
    eprintln!(
        "cavity alone: worst column error vs Cheetah {worst:e} (τ {worst_tau:e}); τ, p vs 60 digits {worst_exact:e}"
    );
}

#[test]
fn lines_with_a_cavity_track_particles_as_cheetah_with_the_energy_carried() {
    let data = fixture();
    let (mut worst, mut worst_tau, mut worst_property) = (0.0f64, 0.0f64, 0.0f64);
    let (mut worst_kappa, mut worst_exact) = (0.0f64, 0.0f64);
    for (n, case) in data["lines"].as_array().unwrap().iter().enumerate() {
        let what = format!(
            "lines[{n}] {} {} {}",
            case["species"], case["cavity_type"], case["regime"]
        );
        let lattice = lattice(case, line_elements(case));
        let beam = ParticleBeam::new(particles(&case["particles"]), &lattice.species).unwrap();
        let tracker = ParticleTracker::new(&lattice);
        let after = case["after"].as_array().unwrap();
        let rels = reference_energies(&lattice).unwrap();
        for (i, record) in after.iter().enumerate() {
            let cheetah = record["energy"].as_f64().unwrap();
            let ours = rels[i + 1].energy_ev;
            assert!(
                (ours - cheetah).abs() <= 1e-15 * cheetah,
                "{what}: energy after {}: {ours} vs {cheetah}",
                record["name"]
            );
        }
        let mut check = |name: &str, ours: &[Particle], theirs: &[Particle]| {
            let err = column_errors(ours, theirs);
            for (k, e) in err.iter().enumerate() {
                if k == 4 {
                    assert!(*e <= TAU_VS_CHEETAH, "{what} {name}: τ {e:e}");
                    worst_tau = worst_tau.max(*e);
                } else {
                    assert!(*e <= 1e-12, "{what} {name}: column {k} {e:e}");
                    worst = worst.max(*e);
                }
            }
        };
        let exact: Vec<[f64; 2]> = case["exact_tau_p_after_cavity"]
            .as_array()
            .unwrap()
            .iter()
            .map(|tp| [tp[0].as_f64().unwrap(), tp[1].as_f64().unwrap()])
            .collect();
        let mut exact_err = [0.0f64; 2];
        let mut seen = 0;
        let out = tracker
            .track(&lattice, &beam, |i, ours| {
                if lattice.elements[i].name == "C" {
                    for (slot, k) in exact_err.iter_mut().zip([4, 5]) {
                        let scale = exact.iter().fold(0.0f64, |m, e| m.max(e[k - 4].abs()));
                        *slot = ours
                            .iter()
                            .zip(&exact)
                            .fold(0.0f64, |m, (a, e)| m.max((a[k] - e[k - 4]).abs() / scale));
                    }
                }
                if let Some(theirs) = after[i].get("particles") {
                    check(after[i]["name"].as_str().unwrap(), ours, &particles(theirs));
                    seen += 1;
                }
            })
            .unwrap();
        assert_eq!(seen, 2, "{what}: after C and SCR");
        assert!(
            exact_err[0] <= 1e-12 && exact_err[1] <= 1e-12,
            "{what}: (τ, p) after the cavity vs 60 digits {exact_err:?}"
        );
        worst_exact = worst_exact.max(exact_err[0]).max(exact_err[1]);
        let segment = &case["segment"];
        check(
            "Segment.track",
            &out.particles,
            &particles(&segment["particles"]),
        );
        // The screen's beam properties, normalized emittances at the energy after the cavity.
        let names = [
            "sigma_x",
            "sigma_px",
            "sigma_y",
            "sigma_py",
            "mu_x",
            "mu_py",
            "emittance_x",
            "emittance_y",
            "normalized_emittance_x",
            "normalized_emittance_y",
        ];
        let measurements: Vec<ParticleMeasurement> = names
            .iter()
            .map(|q| ParticleMeasurement::parse(&lattice, &format!("SCR.{q}")).unwrap())
            .collect();
        let y = tracker.measure(&lattice, &beam, &measurements).unwrap();
        let (_, cov) = moments(&out);
        let properties = &segment["properties"];
        for (name, ours) in names.iter().zip(&y) {
            let cheetah = properties[*name].as_f64().unwrap();
            // Centroids are small differences of large sums: relative to the beam size. An
            // emittance is √D, D = σ_u² σ_pu² − cov² (dispersion-corrected): the subtraction
            // amplifies the ~1e-16 relative differences of the two codes' moment sums by κ²
            // (κ = σ_u σ_pu / ε), so its bound is 1e-14 κ², and 1e-12 where that is tighter
            // (as tests/suite/beam_particles.rs).
            let floor = if name.starts_with("mu_") {
                cov[(0, 0)].sqrt().min(cov[(2, 2)].sqrt())
            } else {
                0.0
            };
            let tol = if name.contains("emittance") {
                let (a, b, plane) = if name.ends_with('x') {
                    (0, 1, "emittance_x")
                } else {
                    (2, 3, "emittance_y")
                };
                let kappa =
                    (cov[(a, a)] * cov[(b, b)]).sqrt() / properties[plane].as_f64().unwrap();
                worst_kappa = worst_kappa.max(kappa);
                1e-12_f64.max(1e-14 * kappa * kappa)
            } else {
                1e-12
            };
            let err = (ours - cheetah).abs() / (cheetah.abs() + floor);
            assert!(
                err <= tol,
                "{what}: {name} {ours} vs {cheetah} ({err:e} > {tol:e})"
            );
            worst_property = worst_property.max(err / tol * 1e-12);
        }
    }
    eprintln!(
        "cavity lines: worst column error vs Cheetah {worst:e} (τ {worst_tau:e}); τ, p after the cavity vs 60 digits {worst_exact:e}; screen properties {worst_property:e} of 1e-12 × their bound (emittance conditioning κ ≤ {worst_kappa:.1})"
    );
}

// ---------------------------------------------------------------- gradients

/// Two off-crest cavities (standing, then traveling wave) with a drift between, then a dipole
/// (its map reads the energy and mixes p into x) and a quadrupole: every cavity correction
/// reaches a measured quantity (τ → p through the second cavity, p → x through the dipole and
/// the emittances' dispersion correction), and the energy after each cavity reaches the maps
/// downstream and the normalized emittance.
fn gradient_lattice(species: &str) -> Lattice {
    let (energy, phase1, phase2) = match species {
        "electron" => (8e7, 25.0, -35.0),
        _ => (938272089.43 + 1e8, 205.0, 145.0),
    };
    Lattice::from_config(&json!({
        "kind": "beamline", "species": species, "energy_ev": energy,
        "beam": {"sigma_x": 1e-3, "sigma_px": 2e-4, "sigma_y": 8e-4, "sigma_py": 1.5e-4,
                 "sigma_tau": 1e-3, "sigma_p": 2e-3, "mu_x": 2e-4, "mu_tau": 2e-4,
                 "mu_p": 3e-4, "cov_x_px": 5e-8, "cov_tau_p": 4e-7, "cov_x_p": 4e-7},
        "elements": [
            {"type": "drift", "name": "D1", "length": 0.5},
            {"type": "quadrupole", "name": "Q1", "length": 0.2, "k1": 3.0, "tilt": 0.12,
             "misalignment": [2e-4, -1.5e-4]},
            {"type": "cavity", "name": "C1", "length": 1.0, "voltage": 3e7, "phase": phase1,
             "frequency": 1.3e9, "cavity_type": "standing_wave"},
            {"type": "drift", "name": "D2", "length": 0.7},
            {"type": "cavity", "name": "C2", "length": 0.8, "voltage": 2e7, "phase": phase2,
             "frequency": 3e9, "cavity_type": "traveling_wave"},
            {"type": "marker", "name": "M1"},
            {"type": "dipole", "name": "B", "length": 0.6, "angle": 0.15, "e1": 0.03,
             "e2": -0.02, "fint": 0.4, "gap": 0.03, "tilt": 0.07},
            {"type": "quadrupole", "name": "Q2", "length": 0.25, "k1": -2.0, "tilt": -0.09,
             "misalignment": [-1e-4, 2.5e-4]},
            {"type": "screen", "name": "SCR"}
        ],
        "inputs": ["C1.voltage"], "measurements": ["SCR.sigma_x"],
    }))
    .unwrap()
}

fn measurements(lattice: &Lattice) -> Vec<ParticleMeasurement> {
    [
        "M1.sigma_x",
        "M1.normalized_emittance_x",
        "SCR.sigma_x",
        "SCR.sigma_px",
        "SCR.sigma_y",
        "SCR.mu_x",
        "SCR.mu_px",
        "SCR.mu_y",
        "SCR.mu_py",
        "SCR.cov_x_px",
        "SCR.cov_y_py",
        "SCR.emittance_x",
        "SCR.normalized_emittance_x",
        "SCR.normalized_emittance_y",
    ]
    .iter()
    .map(|t| ParticleMeasurement::parse(lattice, t).unwrap())
    .collect()
}

/// Every key of every element.
fn all_paths(lattice: &Lattice) -> Vec<Path> {
    let mut paths = vec![];
    for (index, e) in lattice.elements.iter().enumerate() {
        for &key in e.element.optics().keys() {
            paths.push(Path::Element { index, key });
        }
    }
    paths
}

fn beam_for(lattice: &Lattice, n: usize) -> ParticleBeam {
    let (mu, cov) = diffmpc::beam::moments::beam_moments(&lattice.beam);
    ParticleBeam::gaussian(&mu, &cov, n, 17, &lattice.species).unwrap()
}

/// Fixed pseudo-random numbers in (−1, 1).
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

/// ȳ scaled by 1/y so every measurement weighs alike.
fn y_bar(lattice: &Lattice, tracker: &ParticleTracker, beam: &ParticleBeam) -> Vec<f64> {
    let y = tracker
        .measure(lattice, beam, &measurements(lattice))
        .unwrap();
    y.iter()
        .zip(noise(3, y.len()))
        .map(|(y, r)| r / y.abs())
        .collect()
}

fn loss(lattice: &Lattice, tracker: &ParticleTracker, beam: &ParticleBeam, yb: &[f64]) -> f64 {
    let y = tracker
        .measure(lattice, beam, &measurements(lattice))
        .unwrap();
    y.iter().zip(yb).map(|(a, b)| a * b).sum()
}

/// A step of 1e-4 of the key's value, floored at 1e-4 of its typical size: the loss holds
/// emittances (√ of a difference that cancels by κ² ~ 10⁵), so a smaller step lets the
/// rounding of L, not the truncation O(h²), dominate the difference.
fn step(path: &Path, value: f64) -> f64 {
    let typical = match path {
        Path::Element {
            key: Key::Voltage, ..
        } => 1e6,
        Path::Element {
            key: Key::Frequency,
            ..
        } => 1e8,
        Path::Element {
            key: Key::Phase, ..
        } => 1.0,
        _ => 0.1,
    };
    1e-4 * value.abs().max(typical)
}

#[test]
fn key_gradients_through_cavities_match_central_differences() {
    for species in ["electron", "proton"] {
        let lattice = gradient_lattice(species);
        let tracker = ParticleTracker::new(&lattice);
        let beam = beam_for(&lattice, 300);
        let m = measurements(&lattice);
        let paths = all_paths(&lattice);
        let yb = y_bar(&lattice, &tracker, &beam);
        let grad = tracker
            .measure_vjp(&lattice, &beam, &m, &yb, &paths)
            .unwrap();
        let y_dots: Vec<Vec<f64>> = (0..paths.len())
            .map(|p| {
                let mut d = vec![0.0; paths.len()];
                d[p] = 1.0;
                tracker
                    .measure_jvp(&lattice, &beam, &m, &paths, &d, &vec![[0.0; 7]; beam.len()])
                    .unwrap()
            })
            .collect();
        let (mut worst, mut worst_jvp) = (0.0f64, 0.0f64);
        let mut failures = vec![];
        for ((path, &g), y_dot) in paths.iter().zip(&grad.paths).zip(&y_dots) {
            let value = lattice.get(path);
            let h = step(path, value);
            let at = |v: f64| {
                let mut l = lattice.clone();
                l.set(path, v);
                loss(&l, &tracker, &beam, &yb)
            };
            let fd = (at(value + h) - at(value - h)) / (2.0 * h);
            let jvp: f64 = y_dot.iter().zip(&yb).map(|(a, b)| a * b).sum();
            let name = lattice.path_name(path);
            let scale = g.abs().max(fd.abs()).max(1e-6);
            let err = (g - fd).abs() / scale;
            if err > 1e-6 {
                failures.push(format!(
                    "{name}: VJP {g:e}, central difference {fd:e} (error {err:e})"
                ));
            }
            // Two sweeps of one linearisation, summed in different orders: a component that is
            // itself a cancellation of larger terms (a drift length's, ~1e-5 of the largest
            // component) keeps ~1e-12 of their rounding. (The dot-product test holds 1e-12 on
            // the whole gradient.)
            let err_jvp = (g - jvp).abs() / g.abs().max(jvp.abs()).max(1e-300);
            worst_jvp = worst_jvp.max(err_jvp);
            if err_jvp > 1e-10 {
                failures.push(format!("{name}: VJP {g:e} vs JVP {jvp:e} ({err_jvp:e})"));
            }
            worst = worst.max(err);
        }
        assert!(failures.is_empty(), "{species}: {failures:#?}");
        eprintln!(
            "{species}: worst key gradient vs central differences {worst:e}, VJP vs JVP per key {worst_jvp:e}"
        );
    }
}

#[test]
fn vjp_and_jvp_through_cavities_satisfy_the_dot_product_identity() {
    for species in ["electron", "proton"] {
        let lattice = gradient_lattice(species);
        let tracker = ParticleTracker::new(&lattice);
        let beam = beam_for(&lattice, 300);
        let m = measurements(&lattice);
        let paths = all_paths(&lattice);
        let yb = y_bar(&lattice, &tracker, &beam);
        let grad = tracker
            .measure_vjp(&lattice, &beam, &m, &yb, &paths)
            .unwrap();
        let key_dots: Vec<f64> = noise(21, paths.len())
            .iter()
            .zip(&paths)
            .map(|(r, p)| r * step(p, lattice.get(p)) * 1e5)
            .collect();
        let r = noise(22, beam.len() * 7);
        let particle_dots: Vec<Particle> = (0..beam.len())
            .map(|n| std::array::from_fn(|k| if k < 6 { r[7 * n + k] * 1e-3 } else { 0.0 }))
            .collect();
        let y_dot = tracker
            .measure_jvp(&lattice, &beam, &m, &paths, &key_dots, &particle_dots)
            .unwrap();
        let lhs: f64 = yb.iter().zip(&y_dot).map(|(a, b)| a * b).sum();
        let keys: f64 = grad.paths.iter().zip(&key_dots).map(|(a, b)| a * b).sum();
        let coordinates: f64 = grad
            .particles
            .iter()
            .zip(&particle_dots)
            .map(|(g, d)| g.iter().zip(d).map(|(a, b)| a * b).sum::<f64>())
            .sum();
        let rhs = keys + coordinates;
        let err = (lhs - rhs).abs() / lhs.abs().max(rhs.abs());
        assert!(
            err <= 1e-12,
            "{species}: ⟨ȳ, J v⟩ = {lhs:e}, ⟨Jᵀȳ, v⟩ = {rhs:e} (error {err:e})"
        );
        eprintln!(
            "{species}: dot-product identity {err:e} (keys {keys:e}, particles {coordinates:e})"
        );
    }
}

#[test]
fn particle_gradients_through_cavities_match_central_differences_at_taylor_order_2() {
    let lattice = gradient_lattice("electron");
    let tracker = ParticleTracker::new(&lattice);
    let beam = beam_for(&lattice, 300);
    let m = measurements(&lattice);
    let yb = y_bar(&lattice, &tracker, &beam);
    let grad = tracker.measure_vjp(&lattice, &beam, &m, &yb, &[]).unwrap();
    // A direction in the particles scaled per coordinate by the beam's spread (τ and p included:
    // the cavity's corrections act on them).
    let (_, cov) = moments(&beam);
    let r = noise(9, beam.len() * 6);
    let direction: Vec<Particle> = (0..beam.len())
        .map(|n| {
            std::array::from_fn(|k| {
                if k < 6 {
                    r[6 * n + k] * cov[(k, k)].sqrt()
                } else {
                    0.0
                }
            })
        })
        .collect();
    let slope: f64 = grad
        .particles
        .iter()
        .zip(&direction)
        .map(|(g, d)| g.iter().zip(d).map(|(a, b)| a * b).sum::<f64>())
        .sum();
    let moved = |h: f64| {
        let mut b = beam.clone();
        for (p, d) in b.particles.iter_mut().zip(&direction) {
            for k in 0..6 {
                p[k] += h * d[k];
            }
        }
        loss(&lattice, &tracker, &b, &yb)
    };
    let l0 = loss(&lattice, &tracker, &beam, &yb);
    let rs: Vec<f64> = [1e-2, 5e-3, 2.5e-3]
        .iter()
        .map(|&h| (moved(h) - l0 - h * slope).abs())
        .collect();
    for w in rs.windows(2) {
        let order = (w[0] / w[1]).log2();
        assert!(
            (order - 2.0).abs() < 0.3,
            "Taylor remainders {rs:?}: order {order}"
        );
    }
    let h = 1e-5;
    let fd = (moved(h) - moved(-h)) / (2.0 * h);
    let err = (fd - slope).abs() / slope.abs();
    assert!(
        err <= 1e-6,
        "∇L·d {slope:e} vs central difference {fd:e} ({err:e})"
    );
}

#[test]
fn energy_derivatives_without_a_rule_are_refused_and_fixed_energy_ones_still_work() {
    // A sextupole (second order by default) behind a cavity: its tensor has no derivative in the
    // reference energy, so a cavity voltage or phase path is refused naming it; its own keys and
    // the cavity's length and frequency (which leave the energy alone) are differentiated.
    let mut config = json!({
        "kind": "beamline", "species": "electron", "energy_ev": 8e7,
        "beam": {"sigma_x": 1e-3, "sigma_px": 2e-4, "sigma_y": 8e-4, "sigma_py": 1.5e-4,
                 "sigma_tau": 1e-3, "sigma_p": 2e-3},
        "elements": [
            {"type": "cavity", "name": "C", "length": 1.0, "voltage": 3e7, "phase": 25.0,
             "frequency": 1.3e9},
            {"type": "sextupole", "name": "S", "length": 0.3, "k2": 50.0},
            {"type": "drift", "name": "D", "length": 0.5},
            {"type": "marker", "name": "M"}
        ],
        "inputs": ["C.voltage"], "measurements": ["M.sigma_x"],
    });
    let lattice = Lattice::from_config(&config).unwrap();
    let tracker = ParticleTracker::new(&lattice);
    assert_eq!(tracker.methods[1], TrackingMethod::SecondOrder);
    let beam = beam_for(&lattice, 200);
    let m = vec![
        ParticleMeasurement::parse(&lattice, "M.sigma_x").unwrap(),
        ParticleMeasurement::parse(&lattice, "M.normalized_emittance_x").unwrap(),
    ];
    let c = lattice.element_index("C").unwrap();
    let s = lattice.element_index("S").unwrap();
    for key in [Key::Voltage, Key::Phase] {
        let path = Path::Element { index: c, key };
        let e = tracker
            .measure_vjp(&lattice, &beam, &m, &[1.0, 1.0], &[path])
            .unwrap_err()
            .to_string();
        assert!(e.contains("element S") && e.contains("second_order"), "{e}");
        let e = tracker
            .measure_jvp(&lattice, &beam, &m, &[path], &[1.0], &vec![[0.0; 7]; 200])
            .unwrap_err()
            .to_string();
        assert!(e.contains("element S"), "{e}");
    }
    let paths = [
        Path::Element {
            index: c,
            key: Key::Length,
        },
        Path::Element {
            index: c,
            key: Key::Frequency,
        },
        Path::Element {
            index: s,
            key: Key::K2,
        },
    ];
    let yb = [1.0 / 1e-3, 1.0 / 1e-6];
    let grad = tracker
        .measure_vjp(&lattice, &beam, &m, &yb, &paths)
        .unwrap();
    for (path, g) in paths.iter().zip(&grad.paths) {
        let value = lattice.get(path);
        let h = step(path, value);
        let at = |v: f64| {
            let mut l = lattice.clone();
            l.set(path, v);
            let y = tracker.measure(&l, &beam, &m).unwrap();
            y[0] * yb[0] + y[1] * yb[1]
        };
        let fd = (at(value + h) - at(value - h)) / (2.0 * h);
        let err = (g - fd).abs() / g.abs().max(fd.abs()).max(1e-6);
        assert!(err <= 1e-6, "{}: {g:e} vs {fd:e}", lattice.path_name(path));
    }
    // Linear tracking of the sextupole makes the energy path differentiable.
    config["elements"][1] = json!({"type": "quadrupole", "name": "S", "length": 0.3, "k1": 2.0});
    let lattice = Lattice::from_config(&config).unwrap();
    let tracker = ParticleTracker::new(&lattice);
    let path = Path::Element {
        index: c,
        key: Key::Voltage,
    };
    assert!(tracker
        .measure_vjp(&lattice, &beam, &m, &yb, &[path])
        .is_ok());
}

#[test]
fn a_cavity_that_takes_the_energy_below_the_rest_energy_is_an_error_naming_it() {
    let lattice = Lattice::from_config(&json!({
        "kind": "beamline", "species": "electron", "energy_ev": 2e6,
        "beam": beam_block(),
        "elements": [{"type": "cavity", "name": "C", "length": 1.0, "voltage": 3e6,
                      "phase": 180.0, "frequency": 1.3e9}],
        "inputs": ["C.voltage"], "measurements": ["C.sigma_x"],
    }))
    .unwrap();
    let beam = beam_for(&lattice, 50);
    let e = ParticleTracker::new(&lattice)
        .track(&lattice, &beam, |_, _| {})
        .unwrap_err()
        .to_string();
    assert!(e.contains("cavity C") && e.contains("rest energy"), "{e}");
}

#[test]
fn a_particle_plant_through_a_cavity_equals_the_moment_plant_to_sampling_error() {
    // Transverse sizes after a cavity and an energy-dependent quadrupole: the particles see the
    // map at E + ΔE exactly as the moment beam does (at the line's entrance energy the quadrupole
    // downstream would be ~30 % stronger, far outside sampling error).
    let config = |beam: Value| {
        json!({
            "kind": "beamline", "species": "electron", "energy_ev": 8e7, "beam": beam,
            "elements": [
                {"type": "drift", "name": "D1", "length": 0.5},
                {"type": "quadrupole", "name": "Q1", "length": 0.2, "k1": 3.0},
                {"type": "cavity", "name": "C", "length": 1.0, "voltage": 3e7, "phase": 20.0,
                 "frequency": 1.3e9},
                {"type": "drift", "name": "D2", "length": 1.5},
                {"type": "quadrupole", "name": "Q2", "length": 0.3, "k1": -6.0},
                {"type": "drift", "name": "D3", "length": 2.0},
                {"type": "screen", "name": "SCR"}
            ],
            "inputs": ["C.voltage", "C.phase", "Q2.k1"],
            "measurements": ["SCR.sigma_x", "SCR.sigma_y", "SCR.sigma_px", "SCR.sigma_py"],
        })
    };
    let beam = json!({"sigma_x": 1e-3, "sigma_px": 2e-4, "sigma_y": 8e-4, "sigma_py": 1.5e-4,
                      "sigma_tau": 3e-4, "sigma_p": 1e-3, "cov_x_px": 5e-8});
    let n = 20_000;
    let mut particle_beam = beam.clone();
    particle_beam["kind"] = json!("particles");
    particle_beam["count"] = json!(n);
    particle_beam["seed"] = json!(5);
    let mut moment = diffmpc::beam::plant_from_config(&config(beam)).unwrap();
    let mut particles = diffmpc::beam::plant_from_config(&config(particle_beam)).unwrap();
    let (u, theta) = (moment.nominal_input(), moment.nominal_theta());
    let eval = |plant: &mut dyn diffmpc::Plant| {
        let mut y = vec![0.0; plant.dims().ny];
        plant.step(&[], &u, &theta, &mut [], &mut y).unwrap();
        y
    };
    let expected = eval(moment.as_mut());
    let got = eval(particles.as_mut());
    // A size from N Gaussian samples: relative standard deviation 1/√(2N); five of them.
    let tolerance = 5.0 / (2.0 * n as f64).sqrt();
    for (i, (g, e)) in got.iter().zip(&expected).enumerate() {
        let err = (g / e - 1.0).abs();
        assert!(
            err <= tolerance,
            "y[{i}]: particles {g}, moments {e} ({err:.2e} > {tolerance:.2e})"
        );
    }
}
