//! Hand-checkable optics: cases whose answer is a closed form on paper, independent of Cheetah.

use diffmpc::beam::species::{Relativistic, Species, PROTON_MASS_EV};
use diffmpc::beam::{BeamlinePlant, Lattice, Map7};
use diffmpc::Plant;
use serde_json::{json, Value};

fn config(elements: Value, beam: Value, measurements: Value, inputs: Value) -> Value {
    json!({
        "kind": "beamline", "species": "proton", "kinetic_energy_ev": 1e8,
        "beam": beam, "elements": elements, "inputs": inputs, "measurements": measurements,
    })
}

fn plain_beam() -> Value {
    json!({"sigma_x": 2e-3, "sigma_px": 3e-4, "sigma_y": 1.5e-3, "sigma_py": 2e-4,
           "sigma_tau": 1e-3, "sigma_p": 1e-3, "cov_x_px": 1e-7, "cov_y_py": -5e-8})
}

fn map_of(element: Value) -> (Map7, Relativistic) {
    let name = element["name"].as_str().unwrap().to_string();
    let lattice = Lattice::from_config(&config(
        json!([element, {"type": "marker", "name": "M"}]),
        plain_beam(),
        json!(["M.sigma_x"]),
        json!([format!("{name}.length")]),
    ))
    .unwrap();
    (
        lattice.elements[0].element.optics().map(&lattice.rel),
        lattice.rel,
    )
}

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol * b.abs().max(1e-300)
}

#[test]
fn a_drift_of_length_l_grows_the_size_as_the_free_flight_formula() {
    let l = 2.5;
    let mut plant = BeamlinePlant::from_config(&config(
        json!([{"type": "drift", "name": "D", "length": l}, {"type": "marker", "name": "M"}]),
        plain_beam(),
        json!(["M.sigma_x", "M.sigma_y", "M.cov_x_px"]),
        json!(["D.length"]),
    ))
    .unwrap();
    let mut y = [0.0; 3];
    plant.step(&[], &[l], &[], &mut [], &mut y).unwrap();
    // σ² = σx² + 2L cov + L² σpx²; a few roundings apart.
    let sx2 = 2e-3f64.powi(2) + 2.0 * l * 1e-7 + l * l * 3e-4f64.powi(2);
    let sy2 = 1.5e-3f64.powi(2) - 2.0 * l * 5e-8 + l * l * 2e-4f64.powi(2);
    assert!(close(y[0], sx2.sqrt(), 1e-15), "{} vs {}", y[0], sx2.sqrt());
    assert!(close(y[1], sy2.sqrt(), 1e-15));
    assert!(close(y[2], 1e-7 + l * 3e-4f64.powi(2), 1e-15));
    // R56 = −L/(β²γ²) with γ = E/m from the proton mass.
    let (r, _) = map_of(json!({"type": "drift", "name": "D", "length": l}));
    let gamma = (1e8 + PROTON_MASS_EV) / PROTON_MASS_EV;
    let beta2 = 1.0 - 1.0 / (gamma * gamma);
    assert!(close(r[(4, 5)], -l / (beta2 * gamma * gamma), 1e-14));
    assert_eq!((r[(0, 1)], r[(2, 3)]), (l, l));
}

#[test]
fn a_short_quadrupole_is_a_thin_lens_of_focal_length_one_over_k1_l() {
    let f: f64 = 1.7;
    for l in [1e-2f64, 1e-3, 1e-4] {
        let k1 = 1.0 / (f * l);
        let (r, _) = map_of(json!({"type": "quadrupole", "name": "Q", "length": l, "k1": k1}));
        // Thick lens: R10 = −√k1 sin(√k1 L) = −(1/f)(1 − k1 L²/6 + …); the thin-lens limit is
        // approached at first order in L/f.
        let thick = -(k1.sqrt()) * (k1.sqrt() * l).sin();
        assert!(
            close(r[(1, 0)], thick, 1e-13),
            "L={l}: {} vs {thick}",
            r[(1, 0)]
        );
        assert!(close(r[(1, 0)], -1.0 / f, l / f), "L={l}: {}", r[(1, 0)]);
        // Defocusing in y with the same focal length.
        assert!(close(r[(3, 2)], 1.0 / f, l / f));
        // A parallel ray at x0 crosses the axis one focal length downstream.
        let x0 = 1e-3;
        let mut plant = BeamlinePlant::from_config(&config(
            json!([
                {"type": "quadrupole", "name": "Q", "length": l, "k1": k1},
                {"type": "drift", "name": "D", "length": f},
                {"type": "marker", "name": "FOCUS"}
            ]),
            json!({"mu_x": x0, "sigma_x": 2e-3, "sigma_px": 3e-4, "sigma_y": 1.5e-3,
                   "sigma_py": 2e-4, "sigma_tau": 1e-3, "sigma_p": 1e-3}),
            json!(["FOCUS.mu_x"]),
            json!(["Q.k1"]),
        ))
        .unwrap();
        let mut y = [0.0];
        plant.step(&[], &[k1], &[], &mut [], &mut y).unwrap();
        assert!(
            y[0].abs() <= x0 * l / f,
            "L={l}: ray at {} m at the focus",
            y[0]
        );
    }
}

#[test]
fn a_pure_sector_bend_has_the_textbook_dispersion() {
    let (l, angle): (f64, f64) = (1.5, 0.35);
    let (r, rel) = map_of(json!({"type": "dipole", "name": "B", "length": l, "angle": angle}));
    let rho = l / angle;
    // R16 = ρ(1 − cos θ), R26 = sin θ, in momentum deviation; p is an energy deviation, so /β.
    assert!(close(
        r[(0, 5)],
        rho * (1.0 - angle.cos()) / rel.beta,
        1e-14
    ));
    assert!(close(r[(1, 5)], angle.sin() / rel.beta, 1e-14));
    assert!(close(r[(0, 0)], angle.cos(), 1e-15));
    assert!(close(r[(0, 1)], rho * angle.sin(), 1e-15));
    assert!(close(r[(1, 0)], -angle.sin() / rho, 1e-14));
    // No vertical focusing in a sector bend without edges: a drift in y.
    assert_eq!((r[(2, 2)], r[(2, 3)], r[(3, 2)]), (1.0, l, 0.0));
    // Symplectic-like consistency: R51 = R26 and R52 = R16 (CONVENTIONS §3.1).
    assert_eq!(r[(4, 0)], r[(1, 5)]);
    assert_eq!(r[(4, 1)], r[(0, 5)]);
}

#[test]
fn a_quadrupole_tilted_by_a_quarter_pi_is_a_skew_quadrupole() {
    let (l, k1) = (0.3, 2.2);
    let (b, _) = map_of(json!({"type": "quadrupole", "name": "Q", "length": l, "k1": k1}));
    let (r, _) = map_of(
        json!({"type": "quadrupole", "name": "Q", "length": l, "k1": k1,
                               "tilt": std::f64::consts::FRAC_PI_4}),
    );
    // Rot(π/4)ᵀ diag(Bx, By) Rot(π/4): diagonal blocks (Bx + By)/2, off-diagonal (Bx − By)/2.
    for i in 0..2 {
        for j in 0..2 {
            let (bx, by) = (b[(i, j)], b[(i + 2, j + 2)]);
            assert!(
                (r[(i, j)] - 0.5 * (bx + by)).abs() < 1e-15,
                "x block [{i}][{j}]"
            );
            assert!(
                (r[(i + 2, j + 2)] - 0.5 * (bx + by)).abs() < 1e-15,
                "y block"
            );
            assert!((r[(i, j + 2)] - 0.5 * (bx - by)).abs() < 1e-15, "x-y block");
            assert!((r[(i + 2, j)] - 0.5 * (bx - by)).abs() < 1e-15, "y-x block");
        }
    }
    // A purely horizontal offset now produces a vertical one, and the plant runs coupled.
    let mut plant = BeamlinePlant::from_config(&config(
        json!([{"type": "quadrupole", "name": "Q", "length": l, "k1": k1,
                "tilt": std::f64::consts::FRAC_PI_4},
               {"type": "drift", "name": "D", "length": 1.0},
               {"type": "marker", "name": "M"}]),
        json!({"mu_x": 1e-3, "sigma_x": 2e-3, "sigma_px": 3e-4, "sigma_y": 1.5e-3,
               "sigma_py": 2e-4, "sigma_tau": 1e-3, "sigma_p": 1e-3}),
        json!(["M.mu_y"]),
        json!(["Q.k1"]),
    ))
    .unwrap();
    assert!(!plant.planes_decoupled());
    let mut y = [0.0];
    plant.step(&[], &[k1], &[], &mut [], &mut y).unwrap();
    let expected = 1e-3 * (0.5 * (b[(0, 0)] - b[(2, 2)]) + 0.5 * (b[(1, 0)] - b[(3, 2)]));
    assert!(close(y[0], expected, 1e-13), "{} vs {expected}", y[0]);
}

#[test]
fn misalignment_moves_only_the_centroid() {
    let elements = |dx: f64, dy: f64| {
        json!([{"type": "quadrupole", "name": "Q", "length": 0.3, "k1": 2.8,
                "misalignment": [dx, dy]},
               {"type": "drift", "name": "D", "length": 1.2},
               {"type": "marker", "name": "M"}])
    };
    let measurements = json!([
        "M.sigma_x",
        "M.sigma_y",
        "M.cov_x_px",
        "M.cov_y_py",
        "M.mu_x",
        "M.mu_y",
        "M.mu_px",
        "M.mu_py"
    ]);
    let mut aligned = BeamlinePlant::from_config(&config(
        elements(0.0, 0.0),
        plain_beam(),
        measurements.clone(),
        json!(["Q.k1"]),
    ))
    .unwrap();
    let (dx, dy) = (1e-3, -5e-4);
    let mut shifted = BeamlinePlant::from_config(&config(
        elements(dx, dy),
        plain_beam(),
        measurements,
        json!(["Q.k1"]),
    ))
    .unwrap();
    let (mut a, mut s) = ([0.0; 8], [0.0; 8]);
    aligned.step(&[], &[2.8], &[], &mut [], &mut a).unwrap();
    shifted.step(&[], &[2.8], &[], &mut [], &mut s).unwrap();
    // Second moments bit-identical: the offset column never meets the covariance.
    assert_eq!(&a[..4], &s[..4]);
    // Centroid: x_out = D·(d + R_body (0 − d)) = D (I − R_body) d.
    let (q, _) = map_of(json!({"type": "quadrupole", "name": "Q", "length": 0.3, "k1": 2.8}));
    let x_q = dx * (1.0 - q[(0, 0)]);
    let px_q = -dx * q[(1, 0)];
    let y_q = dy * (1.0 - q[(2, 2)]);
    let py_q = -dy * q[(3, 2)];
    assert!(close(s[4], x_q + 1.2 * px_q, 1e-14));
    assert!(close(s[5], y_q + 1.2 * py_q, 1e-14));
    assert!(close(s[6], px_q, 1e-14));
    assert!(close(s[7], py_q, 1e-14));
    assert_eq!(&a[4..], &[0.0; 4]);
}

#[test]
fn a_corrector_kicks_at_its_exit_without_a_half_kick_offset() {
    let (r, _) = map_of(
        json!({"type": "horizontal_corrector", "name": "H", "length": 0.2,
                               "angle": 1e-3}),
    );
    assert_eq!((r[(1, 6)], r[(0, 6)], r[(0, 1)]), (1e-3, 0.0, 0.2));
    let (r, _) = map_of(
        json!({"type": "vertical_corrector", "name": "V", "length": 0.2,
                               "angle": -2e-3}),
    );
    assert_eq!((r[(3, 6)], r[(2, 6)], r[(1, 6)]), (-2e-3, 0.0, 0.0));
}

#[test]
fn a_solenoid_without_field_is_a_drift_and_with_field_rotates_by_kl() {
    let (s0, _) = map_of(json!({"type": "solenoid", "name": "S", "length": 0.8, "k": 0.0}));
    let (d, _) = map_of(json!({"type": "drift", "name": "S", "length": 0.8}));
    assert!((s0 - d).amax() < 1e-15);
    // A ray (x0, 0, 0, 0) comes out rotated by kL in the x–y plane, scaled by cos kL
    // (the Larmor picture): x = x0 cos² kL, y = −x0 sin kL cos kL.
    let (l, k): (f64, f64) = (0.8, 1.3);
    let (r, _) = map_of(json!({"type": "solenoid", "name": "S", "length": l, "k": k}));
    let (c, s) = ((k * l).cos(), (k * l).sin());
    assert!(close(r[(0, 0)], c * c, 1e-15));
    assert!(close(r[(2, 0)], -s * c, 1e-15));
    assert!(close(r[(0, 1)], c * s / k, 1e-15));
}

#[test]
fn a_sextupole_is_a_drift_at_first_order() {
    let (s, _) = map_of(
        json!({"type": "sextupole", "name": "S", "length": 0.25, "k2": 30.0,
                               "tilt": 0.3, "misalignment": [1e-3, 1e-3]}),
    );
    let (d, _) = map_of(json!({"type": "drift", "name": "S", "length": 0.25}));
    assert_eq!(s, d);
}

#[test]
fn species_and_energy_set_beta_and_gamma() {
    let e = Relativistic::new(5e8, &Species::ELECTRON).unwrap();
    assert!(close(e.gamma, 5e8 / 510_998.950_69, 1e-15));
    assert!(close(
        e.beta,
        (1.0 - 1.0 / (e.gamma * e.gamma)).sqrt(),
        1e-15
    ));
    // Kinetic energy in the config: total = kinetic + mass.
    let (_, rel) = map_of(json!({"type": "drift", "name": "D", "length": 1.0}));
    assert_eq!(rel.energy_ev, 1e8 + PROTON_MASS_EV);
}

#[test]
fn an_rbend_is_the_sector_bend_with_half_the_angle_added_to_each_face() {
    let (angle, e1, e2) = (0.3, 0.05, -0.02);
    let (rbend, _) = map_of(
        json!({"type": "rbend", "name": "R", "length": 1.2, "angle": angle,
                                   "e1": e1, "e2": e2, "fint": 0.4, "gap": 0.03}),
    );
    let (sbend, _) = map_of(
        json!({"type": "dipole", "name": "R", "length": 1.2, "angle": angle,
                                   "e1": e1 + angle / 2.0, "e2": e2 + angle / 2.0,
                                   "fint": 0.4, "gap": 0.03}),
    );
    assert_eq!(rbend, sbend);
}

#[test]
fn fint_exit_defaults_to_fint() {
    let base = json!({"type": "dipole", "name": "B", "length": 1.5, "angle": -0.35,
                      "e1": -0.175, "e2": -0.175, "fint": 0.5, "gap": 0.05});
    let mut explicit = base.clone();
    explicit["fint_exit"] = json!(0.5);
    let mut different = base.clone();
    different["fint_exit"] = json!(0.2);
    let (a, _) = map_of(base);
    let (b, _) = map_of(explicit);
    let (c, _) = map_of(different);
    assert_eq!(a, b);
    // The exit fringe only changes the vertical edge focusing: the x rows stay, py moves.
    for j in 0..7 {
        assert_eq!(a[(0, j)], c[(0, j)]);
        assert_eq!(a[(1, j)], c[(1, j)]);
    }
    assert_ne!(a[(3, 2)], c[(3, 2)]);
}
