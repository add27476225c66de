//! Issue 12 on the accelerator loop: the IPF estimator's σ_px (θ_1, the slowest of the four in
//! independent runs) with and without the excitation term in the paper's MPC objective. The loop
//! is `examples/ipf_closed_loop.rs` (included), the paper's solvers; only the objective differs.
//!
//! And the beamline's exact second-order rule (`step_jvp_vjp`, `beam/second_order.rs`) the term
//! uses: against Richardson-extrapolated central differences of the VJP along the tangent, the
//! symmetry ⟨t₂, H t₁⟩ = ⟨t₁, H t₂⟩ and linearity in t, at random points of the IPF lattice and
//! of a coupled lattice with every kind of read-out and beam key; and the excitation term's plan
//! gradient on the IPF against differences of the term.

use crate::ipf;

use diffmpc::beam::{BeamlinePlant, IPF_CONFIG};
use diffmpc::control::estimation::Estimator;
use diffmpc::control::excitation::{
    evaluate_excitation, ExcitationInput, ExcitationSpec, ExcitationVariant, SecondOrder,
};
use diffmpc::plants::default_plant;
use diffmpc::{Dims, Error, Plant, Result};
use ipf::{first_feasible_step, run_with, settings, terminal_error_mm, Step, Variant, THETA_TRUE};
use serde_json::{json, Value};

/// The information of the run's records at θ_true (the paper's estimator settings, outputs in
/// mm): its smallest eigenvalue, condition number and (F⁻¹)_11^½, the σ_px row.
fn information_of(run: &[Step]) -> (f64, f64, f64) {
    let mut est = Estimator::new(
        default_plant("ipf").unwrap(),
        settings(Variant::Paper).estimator,
    )
    .unwrap();
    for s in run {
        let y: Vec<f64> = s.y_mm.iter().map(|v| v * 1e-3).collect();
        est.push(&[], &s.u, &y).unwrap();
    }
    let d = est.diagnostics(&THETA_TRUE).unwrap();
    let inverse = d.information.clone().try_inverse().unwrap();
    (d.min_eigenvalue, d.condition_number, inverse[(1, 1)].sqrt())
}

/// The paper's cost plus −w log det(ε I + Σ_k J_kᵀ J_k) on the 8 sizes in mm.
fn with_excitation(weight: f64) -> String {
    format!(
        r#"{{"output_scale": 1000.0, "terms": [
        {{"type": "track", "outputs": [6, 7], "reference": [0.01, 0.01], "weight": 1.0}},
        {{"type": "smooth", "weight": 1e-4}},
        {{"type": "soft_upper", "outputs": "all", "bound": 0.014, "weight": 1.0}},
        {{"type": "excitation", "variant": "log_det", "weight": {weight}, "epsilon": 1e-6}}]}}"#
    )
}

fn sigma_px_errors(run: &[Step]) -> Vec<f64> {
    run.iter()
        .map(|s| (s.theta[1] / THETA_TRUE[1] - 1.0).abs())
        .collect()
}

fn format(errors: &[f64]) -> String {
    errors
        .iter()
        .map(|e| format!("{e:.1e}"))
        .collect::<Vec<_>>()
        .join(" ")
}

#[test]
fn sigma_px_with_and_without_the_excitation_term() {
    let steps = 11;
    let started = std::time::Instant::now();
    let plain = run_with(&settings(Variant::Paper), steps).unwrap();
    let plain_s = started.elapsed().as_secs_f64();
    let plain_errors = sigma_px_errors(&plain);
    eprintln!(
        "plain      σ_px rel. error per step: {}",
        format(&plain_errors)
    );
    let (lmin, cond, sd) = information_of(&plain);
    eprintln!("plain      F: λ_min = {lmin:.3e}, cond = {cond:.3e}, (F⁻¹)_11^½ = {sd:.3e}");
    for weight in [0.01, 0.1] {
        let mut s = settings(Variant::Paper);
        s.objective = with_excitation(weight);
        let started = std::time::Instant::now();
        let run = run_with(&s, steps).unwrap();
        eprintln!(
            "w = {weight:<5} loop time {:.3} s vs {plain_s:.3} s plain (wall, shared machine)",
            started.elapsed().as_secs_f64()
        );
        let errors = sigma_px_errors(&run);
        let last = &run[steps - 1].y_mm;
        eprintln!(
            "w = {weight:<5} σ_px rel. error per step: {}; final σ_D = ({:.3}, {:.3}) mm, max \
             size from step 3 {:.3} mm",
            format(&errors),
            last[6],
            last[7],
            run.iter()
                .skip(3)
                .flat_map(|s| s.y_mm.iter().copied())
                .fold(0.0, f64::max)
        );
        let (lmin_e, cond_e, sd_e) = information_of(&run);
        eprintln!(
            "w = {weight:<5} F: λ_min = {lmin_e:.3e}, cond = {cond_e:.3e}, (F⁻¹)_11^½ = {sd_e:.3e}"
        );
        // The records carry more information about σ_px than the plain loop's (measured:
        // (F⁻¹)_11^½ 1.08e-4 plain, 1.01e-4 at w = 0.01, 6.5e-5 at w = 0.1), while the paper's
        // Adam estimator (50 steps of 1e-3 in θ/θ_guess per update) moves σ_px no faster: its
        // error is bounded by the step budget, not by the data.
        assert!(
            sd_e < sd,
            "(F⁻¹)_11^½ {sd_e:e} with the term vs {sd:e} without"
        );
        // The term must not cost the paper's control result.
        assert!(first_feasible_step(&run).is_some_and(|t| t <= 3));
        assert!(terminal_error_mm(&run) <= 0.5);
    }
}

struct Rng(u64);

impl Rng {
    fn uniform(&mut self) -> f64 {
        // SplitMix64.
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }
    fn signed(&mut self) -> f64 {
        2.0 * self.uniform() - 1.0
    }
}

fn ipf_plant() -> BeamlinePlant {
    let config: Value = serde_json::from_str(IPF_CONFIG).unwrap();
    let mut plant = BeamlinePlant::from_config(&config).unwrap();
    // The differences below evaluate each VJP at a new point: no linearisations, so the reference
    // is the propagation itself.
    plant.set_record_linearisation(false);
    plant
}

/// A coupled lattice exercising every part of the rule: a tilted, misaligned quadrupole, a
/// solenoid (x–y coupling), a bend, both correctors, a varied drift; every beam key varied; every
/// quantity read at two screens.
fn coupled_plant() -> BeamlinePlant {
    let quantities = [
        "sigma_x", "sigma_px", "sigma_y", "sigma_py", "mu_x", "mu_px", "mu_y", "mu_py", "cov_x_px",
        "cov_y_py",
    ];
    let beam_keys = [
        "mu_x",
        "mu_px",
        "mu_y",
        "mu_py",
        "mu_tau",
        "mu_p",
        "sigma_x",
        "sigma_px",
        "sigma_y",
        "sigma_py",
        "sigma_tau",
        "sigma_p",
        "cov_x_px",
        "cov_y_py",
        "cov_tau_p",
        "cov_x_p",
        "cov_px_p",
    ];
    let measurements: Vec<String> = ["S1", "S2"]
        .iter()
        .flat_map(|s| quantities.iter().map(move |q| format!("{s}.{q}")))
        .collect();
    let config = json!({
        "kind": "beamline", "species": "electron", "energy_ev": 1.2e8,
        "beam": {
            "mu_x": 3e-4, "mu_px": -2e-5, "mu_y": -1e-4, "mu_py": 4e-5, "mu_tau": 1e-5,
            "mu_p": 2e-5, "sigma_x": 2e-3, "sigma_px": 4e-4, "sigma_y": 1.5e-3, "sigma_py": 3e-4,
            "sigma_tau": 5e-4, "sigma_p": 1e-3, "cov_x_px": 1.6e-7, "cov_y_py": -9e-8,
            "cov_tau_p": 5e-8, "cov_x_p": -2e-7, "cov_px_p": 4e-8
        },
        "elements": [
            {"type": "drift", "name": "D1", "length": 0.7},
            {"type": "quadrupole", "name": "Q1", "length": 0.2, "k1": 3.1, "tilt": 0.3,
             "misalignment": [4e-4, -6e-4]},
            {"type": "drift", "name": "D2", "length": 0.5},
            {"type": "horizontal_corrector", "name": "H1", "length": 0.1, "angle": 1e-3},
            {"type": "screen", "name": "S1"},
            {"type": "solenoid", "name": "SOL", "length": 0.4, "k": 1.1},
            {"type": "quadrupole", "name": "Q2", "length": 0.25, "k1": -2.4},
            {"type": "dipole", "name": "B1", "length": 0.8, "angle": 0.15, "k1": 0.2},
            {"type": "vertical_corrector", "name": "V1", "length": 0.1, "angle": -5e-4},
            {"type": "drift", "name": "D3", "length": 0.9},
            {"type": "screen", "name": "S2"}
        ],
        "inputs": ["Q1.k1", "D2.length", "H1.angle", "Q2.k1", "V1.angle", "V1.length"],
        "parameters": beam_keys.iter().map(|k| format!("beam.{k}")).collect::<Vec<_>>(),
        "measurements": measurements,
    });
    let mut plant = BeamlinePlant::from_config(&config).unwrap();
    plant.set_record_linearisation(false);
    plant
}

/// Per input/parameter, its typical size (the scaled coordinates of the checks).
fn scales(plant: &BeamlinePlant) -> (Vec<f64>, Vec<f64>) {
    let of = |v: f64| v.abs().max(1e-5);
    (
        plant.nominal_input().iter().map(|&v| of(v)).collect(),
        plant.nominal_theta().iter().map(|&v| of(v)).collect(),
    )
}

/// A random point within ±20 % of the nominal one (sizes stay positive, the beam definite).
fn random_point(rng: &mut Rng, plant: &BeamlinePlant) -> (Vec<f64>, Vec<f64>) {
    let mut jitter =
        |v: &[f64]| -> Vec<f64> { v.iter().map(|a| a * (1.0 + 0.2 * rng.signed())).collect() };
    let u = jitter(&plant.nominal_input());
    let theta = jitter(&plant.nominal_theta());
    (u, theta)
}

fn hessian_vector(
    plant: &mut BeamlinePlant,
    (u, theta): (&[f64], &[f64]),
    (u_dot, theta_dot): (&[f64], &[f64]),
    c: &[f64],
) -> Result<(Vec<f64>, Vec<f64>)> {
    let Dims { nu, ntheta, .. } = plant.dims();
    let (mut u_bar, mut theta_bar) = (vec![0.0; nu], vec![0.0; ntheta]);
    plant.step_jvp_vjp(
        &[],
        u,
        theta,
        &[],
        u_dot,
        theta_dot,
        &[],
        c,
        &mut [],
        &mut u_bar,
        &mut theta_bar,
    )?;
    Ok((u_bar, theta_bar))
}

fn vjp(plant: &mut BeamlinePlant, u: &[f64], theta: &[f64], c: &[f64]) -> Vec<f64> {
    let Dims { nu, ntheta, .. } = plant.dims();
    let (mut u_bar, mut theta_bar) = (vec![0.0; nu], vec![0.0; ntheta]);
    plant
        .step_vjp(&[], u, theta, &[], c, &mut [], &mut u_bar, &mut theta_bar)
        .unwrap();
    u_bar.into_iter().chain(theta_bar).collect()
}

/// [VJP(z + h t) − VJP(z − h t)] / 2h, Richardson-extrapolated over h and h/2 (error O(h⁴)).
fn vjp_difference(plant: &mut BeamlinePlant, z: &[f64], t: &[f64], c: &[f64], h: f64) -> Vec<f64> {
    let nu = plant.dims().nu;
    let mut central = |h: f64| -> Vec<f64> {
        let at = |s: f64| -> Vec<f64> { z.iter().zip(t).map(|(a, b)| a + s * h * b).collect() };
        let (plus, minus) = (at(1.0), at(-1.0));
        let p = vjp(plant, &plus[..nu], &plus[nu..], c);
        let m = vjp(plant, &minus[..nu], &minus[nu..], c);
        p.iter().zip(&m).map(|(a, b)| (a - b) / (2.0 * h)).collect()
    };
    let (coarse, fine) = (central(h), central(h / 2.0));
    fine.iter()
        .zip(&coarse)
        .map(|(f, c)| (4.0 * f - c) / 3.0)
        .collect()
}

fn max_abs(v: &[f64]) -> f64 {
    v.iter().fold(0.0f64, |m, a| m.max(a.abs()))
}

/// Which coordinates a tangent moves.
#[derive(Clone, Copy, Debug)]
enum Moves {
    Theta,
    Inputs,
    Both,
}

/// A random tangent in scaled coordinates (each component ~ its variable's size).
fn random_tangent(rng: &mut Rng, (su, st): (&[f64], &[f64]), moves: Moves) -> Vec<f64> {
    let (on_u, on_theta) = match moves {
        Moves::Theta => (0.0, 1.0),
        Moves::Inputs => (1.0, 0.0),
        Moves::Both => (1.0, 1.0),
    };
    let mut t: Vec<f64> = su.iter().map(|s| on_u * s * rng.signed()).collect();
    t.extend(st.iter().map(|s| on_theta * s * rng.signed()));
    t
}

fn check_against_differences(plant: &mut BeamlinePlant, seed: u64, label: &str) -> f64 {
    let mut rng = Rng(seed);
    let Dims { nu, ny, .. } = plant.dims();
    let (su, st) = scales(plant);
    let scale: Vec<f64> = su.iter().chain(&st).copied().collect();
    let mut worst = 0.0f64;
    for trial in 0..4 {
        let (u, theta) = random_point(&mut rng, plant);
        let z: Vec<f64> = u.iter().chain(&theta).copied().collect();
        let c: Vec<f64> = (0..ny).map(|_| rng.signed()).collect();
        for moves in [Moves::Theta, Moves::Inputs, Moves::Both] {
            let t = random_tangent(&mut rng, (&su, &st), moves);
            let (hu, ht) = hessian_vector(plant, (&u, &theta), (&t[..nu], &t[nu..]), &c).unwrap();
            let exact: Vec<f64> = hu.iter().chain(&ht).copied().collect();
            let fd = vjp_difference(plant, &z, &t, &c, 1e-4);
            // In scaled coordinates (z = s ∘ ζ): S H t, compared in the max norm.
            let scaled =
                |v: &[f64]| -> Vec<f64> { v.iter().zip(&scale).map(|(a, s)| a * s).collect() };
            let (e, f) = (scaled(&exact), scaled(&fd));
            let diff: Vec<f64> = e.iter().zip(&f).map(|(a, b)| a - b).collect();
            let relative = max_abs(&diff) / max_abs(&f);
            assert!(
                max_abs(&f) > 0.0 && relative <= 1e-6,
                "{label}, trial {trial}, tangent on {moves:?}: relative error {relative:e}\n exact {e:?}\n FD    {f:?}"
            );
            worst = worst.max(relative);
        }
    }
    worst
}

#[test]
fn the_beam_second_order_rule_matches_differences_of_the_vjp_on_the_ipf() {
    let worst = check_against_differences(&mut ipf_plant(), 11, "ipf");
    eprintln!("ipf: worst relative error of step_jvp_vjp vs differences of step_vjp {worst:.2e}");
}

#[test]
fn the_beam_second_order_rule_matches_differences_on_a_coupled_lattice_with_every_read_out() {
    let mut plant = coupled_plant();
    assert!(!plant.planes_decoupled());
    let worst = check_against_differences(&mut plant, 12, "coupled");
    eprintln!("coupled: worst relative error {worst:.2e}");
}

#[test]
fn the_beam_second_order_rule_is_symmetric_and_linear_in_the_tangent() {
    for (mut plant, seed) in [(ipf_plant(), 21), (coupled_plant(), 22)] {
        let mut rng = Rng(seed);
        let Dims { nu, ny, .. } = plant.dims();
        let (su, st) = scales(&plant);
        for _ in 0..4 {
            let (u, theta) = random_point(&mut rng, &plant);
            let c: Vec<f64> = (0..ny).map(|_| rng.signed()).collect();
            let t1 = random_tangent(&mut rng, (&su, &st), Moves::Both);
            let t2 = random_tangent(&mut rng, (&su, &st), Moves::Both);
            let mut h = |t: &[f64]| -> Vec<f64> {
                let (a, b) =
                    hessian_vector(&mut plant, (&u, &theta), (&t[..nu], &t[nu..]), &c).unwrap();
                a.into_iter().chain(b).collect()
            };
            let (h1, h2) = (h(&t1), h(&t2));
            // ⟨t₂, H t₁⟩ = ⟨t₁, H t₂⟩ (H is a Hessian), to rounding.
            let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>();
            let size =
                |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| (x * y).abs()).sum::<f64>();
            let (a, b) = (dot(&t2, &h1), dot(&t1, &h2));
            let gap = (a - b).abs() / size(&t2, &h1).max(size(&t1, &h2));
            assert!(
                gap <= 1e-12,
                "⟨t₂, H t₁⟩ = {a:e}, ⟨t₁, H t₂⟩ = {b:e}: {gap:e}"
            );
            // H (α t₁ + β t₂) = α H t₁ + β H t₂.
            let (alpha, beta) = (rng.signed(), rng.signed());
            let mixed: Vec<f64> = t1
                .iter()
                .zip(&t2)
                .map(|(x, y)| alpha * x + beta * y)
                .collect();
            let hm = h(&mixed);
            for (i, ((m, x), y)) in hm.iter().zip(&h1).zip(&h2).enumerate() {
                let expected = alpha * x + beta * y;
                let tolerance =
                    1e-11 * (alpha * x).abs().max((beta * y).abs()) + 1e-13 * max_abs(&hm);
                assert!(
                    (m - expected).abs() <= tolerance,
                    "component {i}: {m:e} vs {expected:e}"
                );
            }
        }
    }
}

#[test]
fn a_tangent_on_a_key_without_a_second_derivative_is_unsupported() {
    // A quadrupole's length has no hand-derived second derivative: the rule says so (and the
    // excitation term would fall back to differences of VJPs); the same lattice with the tangent
    // elsewhere is served exactly.
    let mut config: Value = serde_json::from_str(IPF_CONFIG).unwrap();
    config["inputs"]
        .as_array_mut()
        .unwrap()
        .push(json!("Q1.length"));
    let mut plant = BeamlinePlant::from_config(&config).unwrap();
    let Dims { nu, ny, ntheta, .. } = plant.dims();
    let (u, theta) = (plant.nominal_input(), plant.nominal_theta());
    let c = vec![1.0; ny];
    let mut u_dot = vec![0.0; nu];
    u_dot[nu - 1] = 1.0;
    let error =
        hessian_vector(&mut plant, (&u, &theta), (&u_dot, &vec![0.0; ntheta]), &c).unwrap_err();
    assert!(
        matches!(&error, Error::Unsupported(m) if m.contains("Q1") && m.contains("length")),
        "{error}"
    );
    // Q1's k1 would need ∂²R/∂length∂k1 too (its length is varied): Q2's is served.
    u_dot[nu - 1] = 0.0;
    u_dot[1] = 1.0;
    hessian_vector(&mut plant, (&u, &theta), (&u_dot, &vec![1e-3; ntheta]), &c).unwrap();
}

/// The IPF plant without its second-order rule: the excitation term's finite-difference fallback.
#[derive(Clone)]
struct WithoutSecondOrder(BeamlinePlant);

impl Plant for WithoutSecondOrder {
    fn kind(&self) -> &'static str {
        "beamline without step_jvp_vjp"
    }
    fn dims(&self) -> Dims {
        self.0.dims()
    }
    fn nominal_input(&self) -> Vec<f64> {
        self.0.nominal_input()
    }
    fn nominal_theta(&self) -> Vec<f64> {
        self.0.nominal_theta()
    }
    fn initial_state(&mut self) -> Result<Vec<f64>> {
        self.0.initial_state()
    }
    fn step(
        &mut self,
        x: &[f64],
        u: &[f64],
        theta: &[f64],
        xn: &mut [f64],
        y: &mut [f64],
    ) -> Result<()> {
        self.0.step(x, u, theta, xn, y)
    }
    fn step_vjp(
        &mut self,
        x: &[f64],
        u: &[f64],
        theta: &[f64],
        xnb: &[f64],
        yb: &[f64],
        xb: &mut [f64],
        ub: &mut [f64],
        tb: &mut [f64],
    ) -> Result<()> {
        self.0.step_vjp(x, u, theta, xnb, yb, xb, ub, tb)
    }
    fn step_jvp(
        &mut self,
        x: &[f64],
        u: &[f64],
        theta: &[f64],
        xd: &[f64],
        ud: &[f64],
        td: &[f64],
        xnd: &mut [f64],
        yd: &mut [f64],
    ) -> Result<()> {
        self.0.step_jvp(x, u, theta, xd, ud, td, xnd, yd)
    }
    fn clone_box(&self) -> Box<dyn Plant> {
        Box::new(self.clone())
    }
}

#[test]
fn the_excitation_gradient_on_the_ipf_with_the_exact_rule_matches_differences_of_the_term() {
    let mut rng = Rng(31);
    let mut plant = ipf_plant();
    let Dims { nu, ny, .. } = plant.dims();
    let n = 5;
    let nominal = plant.nominal_input();
    // A plan within the rate band of the nominal setpoints.
    let plan: Vec<f64> = (0..n * nu)
        .map(|i| nominal[i % nu] + 0.1 * (1 + i / nu) as f64 * rng.signed())
        .collect();
    let theta = THETA_TRUE.to_vec();
    let output_scale = vec![1000.0; ny];
    for variant in [
        ExcitationVariant::LogDet,
        ExcitationVariant::MinEig,
        ExcitationVariant::Trace,
    ] {
        let spec = ExcitationSpec {
            variant,
            epsilon: 1e-6,
            output_weights: (0..ny).map(|_| 0.5 + rng.uniform()).collect(),
            active_below_min_eig: None,
            active: true,
            prior: None,
        };
        let input = ExcitationInput {
            x0: &[],
            plan: &plan,
            theta: &theta,
            output_scale: &output_scale,
            weight: 0.1,
        };
        let mut mode = None;
        let e = evaluate_excitation(&mut plant, &spec, &input, true, &mut mode).unwrap();
        assert_eq!(mode, Some(SecondOrder::Exact));
        assert_eq!(e.calls.second_order, n * theta.len());
        // Richardson-extrapolated central differences of the term, per plan entry.
        let mut loss_at = |plan: &[f64]| -> f64 {
            let input = ExcitationInput { plan, ..input };
            evaluate_excitation(&mut plant, &spec, &input, false, &mut None)
                .unwrap()
                .loss
        };
        let mut fd = vec![0.0; n * nu];
        for (i, g) in fd.iter_mut().enumerate() {
            let mut central = |h: f64| {
                let mut p = plan.clone();
                p[i] += h;
                let plus = loss_at(&p);
                p[i] -= 2.0 * h;
                (plus - loss_at(&p)) / (2.0 * h)
            };
            let (coarse, fine) = (central(1e-4), central(5e-5));
            *g = (4.0 * fine - coarse) / 3.0;
        }
        let diff: Vec<f64> = e.u_bar.iter().zip(&fd).map(|(a, b)| a - b).collect();
        let relative = max_abs(&diff) / max_abs(&fd);
        eprintln!(
            "{variant:?}: term {:.6e}, gradient vs differences of the term {relative:.2e}",
            e.loss
        );
        assert!(
            relative <= 1e-6,
            "{variant:?}: {relative:e}\n exact {:?}\n FD    {fd:?}",
            e.u_bar
        );
        // The fallback (differences of VJPs inside the gradient) agrees with the exact rule.
        let mut fallback = WithoutSecondOrder(ipf_plant());
        let mut mode = None;
        let f = evaluate_excitation(&mut fallback, &spec, &input, true, &mut mode).unwrap();
        assert_eq!(mode, Some(SecondOrder::FiniteDifferences));
        // Its step (6e-6 · max(1, ‖z‖∞) in θ ~ 1e-3 m: ~1 % of θ) leaves a visible O(h²) error.
        let gap: Vec<f64> = f.u_bar.iter().zip(&fd).map(|(a, b)| a - b).collect();
        let fallback_relative = max_abs(&gap) / max_abs(&fd);
        eprintln!("{variant:?}: the fallback's gradient vs differences of the term {fallback_relative:.2e}");
        assert!(fallback_relative <= 1e-2, "exact vs fallback {gap:?}");
    }
}
