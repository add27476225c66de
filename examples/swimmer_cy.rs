//! Issue 12 on the swimmer: simultaneous Carreau–Yasuda estimation, θ = (log η0, log λ, n), in
//! closed loop, with and without the MPC's excitation term. The true fluid is shear-thinning with
//! η0 = 2e-3 m²/s, λ = 1 s, n = 0.6 (η∞ = 5e-4 m²/s, a = 2 known); the model starts from
//! θ̂_0 = (log 3e-3, log 0.5, 0.8). Each cycle the MPC takes a few projected-Adam steps on the gait
//! to maximise E = P̄_thrust / P̄_osc (plus, with `--excitation W`, the term
//! −W log det(ε I + Jᵀ J), J = ∂ỹ/∂θ of the planned step's powers), the step is committed to the
//! true plant, and the estimator takes Levenberg–Marquardt steps on θ over the last W records,
//! inside the box η0 ∈ [1e-4, 1e-2] m²/s, λ ∈ [1e-2, 1e2] s, n ∈ [0.05, 1].
//!
//!     cargo run --release --example swimmer_cy -- --cycles 20 --excitation 0.05 --csv out.csv
//!
//! `--excitation-prior` gives the term the window's information as its prior: after every update
//! F₀ = J_θᵀJ_θ of the estimator at θ̂ (the diagnostics' matrix; estimator and objective share the
//! output scale 100 and unit weights, so F₀ is in the units of the plan's JᵀJ), and the term
//! becomes −W log det(F₀ + ε I + JᵀJ): it rewards the planned step for information in the
//! directions the window lacks, where without F₀ it rewards whatever the step alone informs
//! (rank ≤ 2 in 3 parameters with the step's two powers).
//!
//! `--noise SIGMA` adds seeded Gaussian noise (`--seed S`, default 1) to what the true plant
//! reports before the estimator sees it; the plant's state, and the E printed, stay noise-free.
//! Both powers get the same standard deviation σ = SIGMA · |P̄_osc(u₀)|, P̄_osc of the true plant's
//! first step under the initial gait (one extra plant step): the thrust power is small and changes
//! sign, so noise relative to each power's own magnitude would leave it almost noise-free; one σ
//! for both keeps the estimator's unit weights the maximum-likelihood ones, so its standard errors
//! are the spread to expect. Per cycle the CSV then also has the standard errors of
//! θ = (log η0, log λ, n): `se_*` as `Estimator::diagnostics` gives them (σ̂² = SSR/(m − p) from
//! the window's residuals) and `se_known_*` from the noise σ actually applied,
//! σ · ((J_θᵀJ_θ)⁻¹)_ii^½ (both in θ's units: a log's standard error is a relative one).
//!
//! `--grid reduced` (default) is the 32² swimmer of `tests/suite/swimmer_carreau_yasuda.rs` (h = 0.1 m,
//! f = 2 Hz, one period per control step); `--grid small` is `swimmer-small` (64², dt = 4 ms, two
//! periods per step). One line per cycle on stdout and in the CSV: the three estimates, their
//! relative errors, the condition number and smallest eigenvalue of the estimator's information
//! J_θᵀ J_θ at θ̂ after the update (`Estimator::diagnostics`), and E.

use std::io::Write;
use std::time::Instant;

use diffmpc::control::closed_loop::{ClosedLoop, ClosedLoopOptions};
use diffmpc::control::estimation::{Estimator, EstimatorOptions, EstimatorSolver};
use diffmpc::control::identifiability::Diagnostics;
use diffmpc::control::mpc::{Mpc, MpcOptions, MpcSolver};
use diffmpc::control::objective::Objective;
use diffmpc::plants::{default_config, plant_from_value};
use diffmpc::{Error, Result};
use serde_json::{json, Value};

/// The truth of the issue: (η0, λ, n).
const TRUTH: [f64; 3] = [2e-3, 1.0, 0.6];
/// The model's first guess: (η0, λ, n).
const GUESS: [f64; 3] = [3e-3, 0.5, 0.8];
const NAMES: [&str; 3] = ["eta_0", "lambda", "n"];

struct Args {
    grid: String,
    cycles: usize,
    excitation: f64,
    excitation_prior: bool,
    csv: Option<String>,
    gait_steps: usize,
    window: usize,
    lm_iterations: usize,
    threads: usize,
    noise: f64,
    seed: u64,
}

fn usage() -> ! {
    eprintln!(
        "usage: swimmer_cy [--grid reduced|small] [--cycles N] [--excitation W] [--excitation-prior] \
         [--csv FILE] \
         [--noise SIGMA] [--seed S] [--gait-steps S] [--window W] [--lm-iterations K] [--threads T]"
    );
    std::process::exit(2)
}

fn parse_args() -> Args {
    let mut a = Args {
        grid: "reduced".into(),
        cycles: 20,
        excitation: 0.0,
        excitation_prior: false,
        csv: None,
        gait_steps: 3,
        window: 5,
        lm_iterations: 2,
        threads: 0,
        noise: 0.0,
        seed: 1,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().unwrap_or_else(|| usage());
        let number = |s: String| s.parse::<f64>().unwrap_or_else(|_| usage());
        match flag.as_str() {
            "--grid" => a.grid = value(),
            "--cycles" => a.cycles = number(value()) as usize,
            "--excitation" => a.excitation = number(value()),
            "--excitation-prior" => a.excitation_prior = true,
            "--csv" => a.csv = Some(value()),
            "--gait-steps" => a.gait_steps = number(value()) as usize,
            "--window" => a.window = number(value()) as usize,
            "--lm-iterations" => a.lm_iterations = number(value()) as usize,
            "--threads" => a.threads = number(value()) as usize,
            "--noise" => a.noise = number(value()),
            "--seed" => a.seed = value().parse().unwrap_or_else(|_| usage()),
            _ => usage(),
        }
    }
    a
}

/// The swimmer config in the Carreau–Yasuda truth, θ = (log η0, log λ, n).
fn config(args: &Args) -> Result<Value> {
    let mut c = match args.grid.as_str() {
        "reduced" => json!({"kind": "swimmer",
            "grid": {"nx": 32, "ny": 32, "lx": 3.2, "ly": 3.2}, "dt": 2e-3,
            "background_velocity": 1.0,
            "body": {"semi_major": 0.5, "semi_minor": 0.06, "center": [1.2, 1.6], "markers": 32},
            "gait": {"frequency": 2.0, "modes": 2, "phase_lag": std::f64::consts::FRAC_PI_2, "pitch_offset": 0.05,
                     "initial": {"pitch_sin": [0.1, 0.02], "pitch_cos": [0.03], "heave_sin": [0.08], "heave_cos": [0.01, 0.005]}},
            "periods_per_step": 1, "measure_periods": 1, "warmup_periods": 2}),
        "small" => {
            let mut c: Value = serde_json::from_str(default_config("swimmer-small")?)
                .map_err(|e| Error::Config(e.to_string()))?;
            c["dt"] = json!(4e-3);
            c
        }
        _ => usage(),
    };
    c["rheology"] = json!({"model": "carreau_yasuda", "eta_0": TRUTH[0], "eta_inf": 5e-4,
        "lambda": TRUTH[1], "n": TRUTH[2], "a": 2.0});
    c["parameters"] = json!(["rheology.log_eta_0", "rheology.log_lambda", "rheology.n"]);
    if args.threads > 0 {
        c["threads"] = json!(args.threads);
    }
    Ok(c)
}

/// E maximised, plus the excitation term on the powers (scaled to O(1) by the output scale).
fn objective_json(weight: f64) -> String {
    let excitation = if weight > 0.0 {
        format!(r#", {{"type": "excitation", "variant": "log_det", "weight": {weight}}}"#)
    } else {
        String::new()
    };
    format!(
        r#"{{"output_scale": 100.0, "terms": [{{"type": "ratio", "num": 0, "den": 1, "maximize": true}}{excitation}]}}"#
    )
}

fn theta_of(p: [f64; 3]) -> [f64; 3] {
    [p[0].ln(), p[1].ln(), p[2]]
}

fn main() {
    if let Err(e) = run() {
        eprintln!("swimmer_cy: {e}");
        std::process::exit(1);
    }
}

fn run() -> Result<()> {
    let args = parse_args();
    let true_plant = plant_from_value(&config(&args)?)?;
    let d = true_plant.dims();
    // Per-input Adam rates: pitch coefficients (first half of u) 2e-2, heave 4e-3 (paper §V).
    let rates: Vec<f64> = (0..d.nu)
        .map(|j| if j < d.nu / 2 { 2e-2 } else { 4e-3 })
        .collect();
    let objective = Objective::from_json(&objective_json(args.excitation), d.ny, d.nu)?;
    let mut mpc = Mpc::new(
        true_plant.clone_box(),
        MpcOptions {
            horizon: 1,
            solver: MpcSolver::ProjectedAdam,
            max_iterations: args.gait_steps,
            tolerance: 0.0,
            ..MpcOptions::default()
        },
        objective,
    )?;
    mpc.set_learning_rates(&rates)?;
    let mut estimator = Estimator::new(
        true_plant.clone_box(),
        EstimatorOptions {
            window: args.window,
            capacity: args.window.max(1),
            solver: EstimatorSolver::LevenbergMarquardt,
            max_iterations: args.lm_iterations,
            tolerance: 0.0,
            output_scale: 100.0,
            ..EstimatorOptions::default()
        },
    )?;
    estimator.set_bounds(
        &[1e-4f64.ln(), 1e-2f64.ln(), 0.05],
        &[1e-2f64.ln(), 1e2f64.ln(), 1.0],
    )?;
    let u0 = true_plant.nominal_input();
    // One σ for both powers, from the true plant's first step under the initial gait (see the
    // module comment for why not each power's own magnitude).
    let noise_abs = if args.noise > 0.0 {
        let mut probe = true_plant.clone_box();
        let x0 = probe.initial_state()?;
        let (mut x1, mut y0) = (vec![0.0; d.nx], vec![0.0; d.ny]);
        probe.step(&x0, &u0, &theta_of(TRUTH), &mut x1, &mut y0)?;
        args.noise * y0[1].abs()
    } else {
        0.0
    };
    let mut closed_loop = ClosedLoop::new(
        true_plant,
        &theta_of(TRUTH),
        mpc,
        estimator,
        &theta_of(GUESS),
        &u0,
        ClosedLoopOptions {
            estimate_every: 1,
            noise_std: if noise_abs > 0.0 {
                vec![noise_abs; d.ny]
            } else {
                Vec::new()
            },
            seed: args.seed,
        },
    )?;
    let mut csv = match &args.csv {
        Some(path) => {
            let mut f = std::fs::File::create(path).map_err(io)?;
            writeln!(
                f,
                "cycle,E,eta_0,lambda,n,rel_eta_0,rel_lambda,rel_n,condition,min_eigenvalue,\
                 se_log_eta_0,se_log_lambda,se_n,se_known_log_eta_0,se_known_log_lambda,\
                 se_known_n,mpc_s,estimation_s,diagnostics_s"
            )
            .map_err(io)?;
            Some(f)
        }
        None => None,
    };
    println!(
        "# swimmer_cy: grid {}, excitation weight {}{}, {} cycles, {} Adam steps per cycle, \
         LM {} iterations over the last {} records, noise {} x |P_osc(u0)| = {:.4e} (seed {})",
        args.grid,
        args.excitation,
        if args.excitation_prior {
            " with the window's information as prior"
        } else {
            ""
        },
        args.cycles,
        args.gait_steps,
        args.lm_iterations,
        args.window,
        args.noise,
        noise_abs,
        args.seed
    );
    if args.excitation_prior && args.excitation <= 0.0 {
        return Err(Error::InvalidArgument(
            "--excitation-prior needs an excitation term (--excitation W > 0)".into(),
        ));
    }
    for cycle in 0..args.cycles {
        let record = closed_loop.step()?;
        let started = Instant::now();
        let theta_hat = closed_loop.theta_hat().to_vec();
        // A window with no more residuals than parameters has no condition number yet.
        let estimator = closed_loop.estimator_mut();
        let unknown = [f64::INFINITY; 3];
        let (condition, min_eigenvalue, se, se_known, information) =
            match estimator.diagnostics(&theta_hat) {
                Ok(diag) => (
                    diag.condition_number,
                    diag.min_eigenvalue,
                    [
                        diag.standard_errors[0],
                        diag.standard_errors[1],
                        diag.standard_errors[2],
                    ],
                    known_noise_standard_errors(&diag, 100.0 * noise_abs),
                    Some(diag.information),
                ),
                Err(Error::InvalidArgument(_)) => (f64::INFINITY, 0.0, unknown, unknown, None),
                Err(e) => return Err(e),
            };
        if args.excitation_prior {
            // The next plan is scored against what the window already knows at θ̂ (the
            // excitation term is objective term 1). Before the window has more residuals than
            // parameters the diagnostics refuse; its information is still the prior.
            let prior = match information {
                Some(f) => f,
                None => estimator.information(&theta_hat)?,
            };
            closed_loop
                .mpc_mut()
                .objective_mut()
                .set_excitation_prior(1, Some(&prior))?;
        }
        let diagnostics_s = started.elapsed().as_secs_f64();
        let estimate = [theta_hat[0].exp(), theta_hat[1].exp(), theta_hat[2]];
        let rel: Vec<f64> = (0..3).map(|k| estimate[k] / TRUTH[k] - 1.0).collect();
        let e = record.y_true[0] / record.y_true[1];
        println!(
            "cycle {cycle:3}: E = {e:.5}, {} = {:.4e} ({:+.2}%), {} = {:.4} ({:+.2}%), {} = {:.4} \
             ({:+.2}%), cond = {condition:.3e}, min eig = {min_eigenvalue:.3e}, \
             se = ({:.2e}, {:.2e}, {:.2e}), se(known sigma) = ({:.2e}, {:.2e}, {:.2e}), \
             mpc {:.1} s, est {:.1} s, diag {diagnostics_s:.1} s",
            NAMES[0],
            estimate[0],
            100.0 * rel[0],
            NAMES[1],
            estimate[1],
            100.0 * rel[1],
            NAMES[2],
            estimate[2],
            100.0 * rel[2],
            se[0],
            se[1],
            se[2],
            se_known[0],
            se_known[1],
            se_known[2],
            record.time_mpc_s,
            record.time_estimation_s,
        );
        if let Some(f) = csv.as_mut() {
            writeln!(
                f,
                "{cycle},{e:.10e},{:.10e},{:.10e},{:.10e},{:.6e},{:.6e},{:.6e},{condition:.6e},\
                 {min_eigenvalue:.6e},{:.6e},{:.6e},{:.6e},{:.6e},{:.6e},{:.6e},{:.3},{:.3},\
                 {diagnostics_s:.3}",
                estimate[0],
                estimate[1],
                estimate[2],
                rel[0],
                rel[1],
                rel[2],
                se[0],
                se[1],
                se[2],
                se_known[0],
                se_known[1],
                se_known[2],
                record.time_mpc_s,
                record.time_estimation_s
            )
            .map_err(io)?;
        }
    }
    Ok(())
}

/// σ ((J_θᵀJ_θ)⁻¹)_ii^½ for the σ actually applied (in the residuals' scaled units), from F's
/// eigen-decomposition: (F⁻¹)_ii = Σ_j v_ij² / λ_j. The diagnostics' own standard errors use
/// σ̂ from the window's 10 residuals (7 degrees of freedom), a noisy estimate of this σ.
fn known_noise_standard_errors(diag: &Diagnostics, sigma: f64) -> [f64; 3] {
    let mut se = [0.0; 3];
    for (i, s) in se.iter_mut().enumerate() {
        let mut inverse_ii = 0.0;
        for (j, lambda) in diag.eigenvalues.iter().enumerate() {
            let v = diag.eigenvectors[(i, j)];
            inverse_ii += if *lambda > 0.0 {
                v * v / lambda
            } else {
                f64::INFINITY
            };
        }
        *s = sigma * inverse_ii.sqrt();
    }
    se
}

fn io(e: std::io::Error) -> Error {
    Error::InvalidArgument(format!("output file: {e}"))
}
