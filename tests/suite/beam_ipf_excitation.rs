//! Issue 12 on the accelerator loop: the IPF estimator's σ_px (θ_1, the slowest of the four in
//! independent runs) with and without the excitation term in the paper's MPC objective. The loop
//! is `examples/ipf_closed_loop.rs` (included), the paper's solvers; only the objective differs.

use crate::ipf;

use diffmpc::control::estimation::Estimator;
use diffmpc::plants::default_plant;
use ipf::{first_feasible_step, run_with, settings, terminal_error_mm, Step, Variant, THETA_TRUE};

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
