//! The paper's fluid experiment (§V): joint gait optimisation and viscosity estimation for the
//! swimmer. The true plant runs with η_true = 1e-3; the MPC and the estimator use their own copies
//! of the model with η̂ (θ = log η), starting from η̂_0 = 2 η_true. Each cycle the MPC takes a few
//! gradient steps on the 4M gait coefficients to maximise E = P̄_thrust / P̄_osc over the second of
//! the two planned periods, both periods are committed to the true plant, and (state, gait,
//! measured powers) is recorded; every M cycles the estimator takes one step on log η over the
//! last W records.
//!
//!     cargo run --release --example swimmer_closed_loop -- --plant swimmer-small --cycles 30
//!
//! Variants (`--variant`):
//! - `paper-adam`: projected Adam, 5 steps per cycle, rates 2e-2 (pitch a_m, b_m) / 4e-3 (heave
//!   α_m, β_m); estimator one plain gradient step of rate `--eta-rate` on log η;
//! - `paper-backtracking`: the same with Armijo backtracking on each Adam step;
//! - `diffmpc`: projected quasi-Newton (BFGS + QP) on the gait and Levenberg–Marquardt on log η.
//!
//! One line per cycle on stdout (E, η̂, |P_pred − P_meas| / P_osc, wall times), the same as CSV
//! with `--csv`. `--offline K` first runs K gradient steps on the gait from the warmed-up state with
//! η known (the paper's dashed reference line) and reports the E they reach.
//! `--profile` times one forward control step and one gradient (VJP) of it on the model.
//! `--save FILE` writes the whole loop's state (`ClosedLoop::save`) to FILE after every cycle
//! (to FILE.tmp, then renamed, so a stop at any moment leaves a whole snapshot); `--resume FILE`
//! restores it and goes on from the next cycle, bit for bit as the uninterrupted run, with the
//! same flags. The CSV is then continued: its rows from the resumed cycle on are dropped (a stop
//! between a row and its snapshot) and new rows appended.

use std::io::Write;
use std::time::Instant;

use diffmpc::control::closed_loop::{ClosedLoop, ClosedLoopOptions};
use diffmpc::control::estimation::{Estimator, EstimatorOptions, EstimatorSolver};
use diffmpc::control::mpc::{Mpc, MpcOptions, MpcSolver};
use diffmpc::control::objective::Objective;
use diffmpc::fluid::SwimmerPlant;
use diffmpc::plants::default_config;
use diffmpc::{Error, Plant, Result};

/// E = P̄_thrust / P̄_osc, maximised.
const EFFICIENCY: &str = r#"{"terms":[{"type":"ratio","num":0,"den":1,"maximize":true}]}"#;

/// The paper's viscosity.
const ETA_TRUE: f64 = 1e-3;

struct Args {
    plant: String,
    config: Option<String>,
    cycles: usize,
    variant: String,
    csv: Option<String>,
    offline: usize,
    eta_rate: f64,
    estimate_every: usize,
    window: usize,
    pitch_rate: f64,
    heave_rate: f64,
    gait_steps: usize,
    decay_after: usize,
    threads: usize,
    /// The config's `side_by_side_records`: the estimator's records side by side on the pool.
    side_by_side_records: bool,
    profile: bool,
    estimator: Option<String>,
    eta_iterations: usize,
    /// Box bounds |a_m|, |b_m| ≤ pitch_bound (rad) and |α_m|, |β_m| ≤ heave_bound (m); none by
    /// default (the paper states none).
    pitch_bound: f64,
    heave_bound: f64,
    save: Option<String>,
    resume: Option<String>,
}

fn usage() -> ! {
    eprintln!(
        "usage: swimmer_closed_loop [--plant swimmer|swimmer-small | --config FILE.json] \
         [--cycles N] [--variant paper-adam|paper-backtracking|diffmpc] [--csv FILE] \
         [--offline K] [--eta-rate R] [--estimate-every M] [--window W] [--pitch-rate R] \
         [--heave-rate R] [--gait-steps S] [--decay-after C] [--threads T] [--side-by-side-records] [--profile] \
         [--estimator gradient_descent|adam|levenberg_marquardt] [--eta-iterations K] \
         [--pitch-bound RAD] [--heave-bound M] [--save FILE] [--resume FILE]"
    );
    std::process::exit(2)
}

fn parse_args() -> Args {
    let mut a = Args {
        plant: "swimmer-small".into(),
        config: None,
        cycles: 30,
        variant: "paper-adam".into(),
        csv: None,
        offline: 0,
        eta_rate: 2.0,
        estimate_every: 5,
        window: 5,
        pitch_rate: 2e-2,
        heave_rate: 4e-3,
        gait_steps: 5,
        decay_after: 0,
        threads: 0,
        side_by_side_records: false,
        profile: false,
        estimator: None,
        eta_iterations: 1,
        pitch_bound: f64::INFINITY,
        heave_bound: f64::INFINITY,
        save: None,
        resume: None,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().unwrap_or_else(|| usage());
        let number = |s: String| s.parse::<f64>().unwrap_or_else(|_| usage());
        match flag.as_str() {
            "--plant" => a.plant = value(),
            "--config" => a.config = Some(value()),
            "--cycles" => a.cycles = number(value()) as usize,
            "--variant" => a.variant = value(),
            "--csv" => a.csv = Some(value()),
            "--offline" => a.offline = number(value()) as usize,
            "--eta-rate" => a.eta_rate = number(value()),
            "--estimate-every" => a.estimate_every = number(value()) as usize,
            "--window" => a.window = number(value()) as usize,
            "--pitch-rate" => a.pitch_rate = number(value()),
            "--heave-rate" => a.heave_rate = number(value()),
            "--gait-steps" => a.gait_steps = number(value()) as usize,
            "--decay-after" => a.decay_after = number(value()) as usize,
            "--threads" => a.threads = number(value()) as usize,
            "--side-by-side-records" => a.side_by_side_records = true,
            "--profile" => a.profile = true,
            "--estimator" => a.estimator = Some(value()),
            "--eta-iterations" => a.eta_iterations = number(value()) as usize,
            "--pitch-bound" => a.pitch_bound = number(value()),
            "--heave-bound" => a.heave_bound = number(value()),
            "--save" => a.save = Some(value()),
            "--resume" => a.resume = Some(value()),
            _ => usage(),
        }
    }
    a
}

fn model(args: &Args) -> Result<SwimmerPlant> {
    let text = match &args.config {
        Some(path) => std::fs::read_to_string(path)
            .map_err(|e| Error::InvalidArgument(format!("{path}: {e}")))?,
        None => default_config(&args.plant)?.to_string(),
    };
    let mut value: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| Error::Config(format!("swimmer config: {e}")))?;
    if args.threads > 0 {
        value["threads"] = args.threads.into();
    }
    if args.side_by_side_records {
        value["side_by_side_records"] = true.into();
    }
    SwimmerPlant::from_config(&value)
}

/// Per-input learning rates: pitch coefficients first (a_m, b_m), heave after (α_m, β_m).
fn gait_rates(nu: usize, pitch: f64, heave: f64) -> Vec<f64> {
    (0..nu)
        .map(|j| if j < nu / 2 { pitch } else { heave })
        .collect()
}

fn build_mpc(args: &Args, plant: Box<dyn Plant>, solver: MpcSolver, steps: usize) -> Result<Mpc> {
    let dims = plant.dims();
    let options = MpcOptions {
        // One stage = two flapping periods with the gait held; the ratio is over the second.
        horizon: 1,
        solver,
        max_iterations: steps,
        learning_rate: args.pitch_rate,
        tolerance: 0.0,
        ..MpcOptions::default()
    };
    let objective = Objective::from_json(EFFICIENCY, dims.ny, dims.nu)?;
    let mut mpc = Mpc::new(plant, options, objective)?;
    if args.pitch_bound.is_finite() || args.heave_bound.is_finite() {
        let upper = gait_rates(dims.nu, args.pitch_bound, args.heave_bound);
        let lower: Vec<f64> = upper.iter().map(|b| -b).collect();
        mpc.set_bounds(&lower, &upper, &vec![f64::INFINITY; dims.nu])?;
    }
    if solver != MpcSolver::ProjectedQuasiNewton {
        mpc.set_learning_rates(&gait_rates(dims.nu, args.pitch_rate, args.heave_rate))?;
    }
    Ok(mpc)
}

fn profile(plant: &mut SwimmerPlant) -> Result<()> {
    let d = plant.dims();
    let x = plant.initial_state()?;
    let (u, theta) = (plant.nominal_input(), plant.nominal_theta());
    let (mut x_next, mut y) = (vec![0.0; d.nx], vec![0.0; d.ny]);
    let started = Instant::now();
    plant.step(&x, &u, &theta, &mut x_next, &mut y)?;
    let forward = started.elapsed().as_secs_f64();
    let (x_next_bar, y_bar) = (vec![0.0; d.nx], vec![1.0, 1.0]);
    let (mut x_bar, mut u_bar, mut theta_bar) =
        (vec![0.0; d.nx], vec![0.0; d.nu], vec![0.0; d.ntheta]);
    let started = Instant::now();
    plant.step_vjp(
        &x,
        &u,
        &theta,
        &x_next_bar,
        &y_bar,
        &mut x_bar,
        &mut u_bar,
        &mut theta_bar,
    )?;
    let gradient = started.elapsed().as_secs_f64();
    let sweep = plant.last_sweep();
    let steps = plant.solver_steps();
    // The VJP re-runs the forward chain (checkpoint recomputation) and then the reverse steps.
    let recompute = forward * sweep.forward_steps as f64 / steps as f64;
    println!(
        "# profile: {steps} solver steps per control step; forward {forward:.2} s; gradient \
         {gradient:.2} s = {:.2}x forward (recomputation ≈ {recompute:.2} s over {} steps, \
         reverse ≈ {:.2} s; peak {} stored states)",
        gradient / forward,
        sweep.forward_steps,
        gradient - recompute,
        sweep.peak_states
    );
    Ok(())
}

fn main() {
    if let Err(e) = run() {
        eprintln!("swimmer_closed_loop: {e}");
        std::process::exit(1);
    }
}

fn run() -> Result<()> {
    let args = parse_args();
    let total = Instant::now();
    let (mpc_solver, estimator_solver) = match args.variant.as_str() {
        "paper-adam" => (MpcSolver::ProjectedAdam, EstimatorSolver::GradientDescent),
        "paper-backtracking" => (
            MpcSolver::AdamBacktracking,
            EstimatorSolver::GradientDescent,
        ),
        "diffmpc" => (
            MpcSolver::ProjectedQuasiNewton,
            EstimatorSolver::LevenbergMarquardt,
        ),
        _ => usage(),
    };
    // The estimator of a variant can be swapped (e.g. the paper's gait optimiser with LM).
    let estimator_solver = match &args.estimator {
        Some(name) => EstimatorSolver::from_name(name)?,
        None => estimator_solver,
    };
    let mut true_plant = model(&args)?;
    if args.profile {
        profile(&mut true_plant)?;
    }
    let dims = true_plant.dims();
    let theta_true = vec![ETA_TRUE.ln()];
    let theta_guess = vec![(2.0 * ETA_TRUE).ln()];
    let u0 = true_plant.nominal_input();
    println!(
        "# swimmer {}: {} solver steps per cycle, nu = {}, variant {}, η_true = {ETA_TRUE:e}, η̂_0 = {:e}",
        args.config.as_deref().unwrap_or(&args.plant),
        true_plant.solver_steps(),
        dims.nu,
        args.variant,
        2.0 * ETA_TRUE
    );

    let started = Instant::now();
    let mut loop_ = {
        let mpc = build_mpc(&args, true_plant.clone_box(), mpc_solver, args.gait_steps)?;
        let estimator = Estimator::new(
            true_plant.clone_box(),
            EstimatorOptions {
                window: args.window,
                capacity: args.window.max(1),
                solver: estimator_solver,
                max_iterations: args.eta_iterations,
                learning_rate: args.eta_rate,
                tolerance: 0.0,
                output_scale: 1.0,
                ..EstimatorOptions::default()
            },
        )?;
        let predictor = true_plant.clone_box();
        (
            ClosedLoop::new(
                Box::new(true_plant),
                &theta_true,
                mpc,
                estimator,
                &theta_guess,
                &u0,
                ClosedLoopOptions {
                    estimate_every: args.estimate_every,
                    ..ClosedLoopOptions::default()
                },
            )?,
            predictor,
        )
    };
    println!("# warm-up: {:.1} s", started.elapsed().as_secs_f64());

    if args.offline > 0 {
        let started = Instant::now();
        let (e0, e) = offline_reference(&args, loop_.1.clone_box(), loop_.0.state(), &u0)?;
        println!(
            "# offline reference ({} gradient steps, η known, from the warmed-up state): \
             E {e0:.5} -> {e:.5} ({:.1} s)",
            args.offline,
            started.elapsed().as_secs_f64()
        );
    }

    let first_cycle = match &args.resume {
        Some(path) => {
            let blob = std::fs::read(path).map_err(|e| file_error(path, e))?;
            loop_.0.restore(&blob)?;
            println!(
                "# resumed from {path}: {} cycles done",
                loop_.0.steps_taken()
            );
            loop_.0.steps_taken()
        }
        None => 0,
    };
    let mut csv = match &args.csv {
        Some(path) => Some(open_csv(path, first_cycle)?),
        None => None,
    };
    println!(
        "cycle      E        P_thrust     P_osc       η̂          |ΔP|/P_osc   t_mpc   t_plant  t_est   (s)"
    );
    let (closed_loop, predictor) = &mut loop_;
    let (mut x_pred, mut y_pred) = (vec![0.0; dims.nx], vec![0.0; dims.ny]);
    for cycle in first_cycle..args.cycles {
        if args.decay_after > 0
            && cycle == args.decay_after
            && mpc_solver != MpcSolver::ProjectedQuasiNewton
        {
            let rates = gait_rates(dims.nu, 0.25 * args.pitch_rate, 0.25 * args.heave_rate);
            closed_loop.mpc_mut().set_learning_rates(&rates)?;
        }
        let x_start = closed_loop.state().to_vec();
        let started = Instant::now();
        let r = closed_loop.step()?;
        // The model's one-cycle-ahead prediction of what was just measured, at the η̂ the
        // controller planned with: the MPC's own rollout of the plan it returned (one stage),
        // or, if its solver returned a plan it had not evaluated, a rollout here.
        match closed_loop.mpc().predicted_outputs() {
            Some(predicted) => y_pred.copy_from_slice(&predicted[..dims.ny]),
            None => predictor.step(&x_start, &r.u, &r.theta_used, &mut x_pred, &mut y_pred)?,
        }
        let cycle_s = started.elapsed().as_secs_f64();
        let p_osc = r.y_true[1];
        let efficiency = r.y_true[0] / p_osc;
        let residual: Vec<f64> = (0..2)
            .map(|o| (y_pred[o] - r.y_measured[o]).abs() / p_osc.abs())
            .collect();
        let eta_hat = r.theta_after[0].exp();
        println!(
            "{cycle:5}  {efficiency:9.5}  {:+.4e}  {:.4e}  {eta_hat:.6e}  {:.3e}  {:6.1}  {:6.1}  {:6.1}{}",
            r.y_true[0],
            p_osc,
            residual[0].max(residual[1]),
            r.time_mpc_s,
            r.time_plant_s,
            r.time_estimation_s,
            if r.estimation.is_some() { "  (η̂ updated)" } else { "" }
        );
        if let Some(f) = csv.as_mut() {
            writeln!(
                f,
                "{cycle},{efficiency:.10e},{:.10e},{:.10e},{eta_hat:.10e},{:.10e},{:.6e},{:.6e},{:.10e},{},{:.3},{:.3},{:.3},{cycle_s:.3}",
                r.y_true[0],
                p_osc,
                r.theta_used[0].exp(),
                residual[0],
                residual[1],
                -r.mpc.final_loss,
                u8::from(r.estimation.is_some()),
                r.time_mpc_s,
                r.time_plant_s,
                r.time_estimation_s
            )
            .map_err(io)?;
            f.flush().map_err(io)?;
        }
        if let Some(path) = &args.save {
            let temporary = format!("{path}.tmp");
            std::fs::write(&temporary, closed_loop.save())
                .and_then(|()| std::fs::rename(&temporary, path))
                .map_err(|e| file_error(path, e))?;
        }
    }
    println!("# total wall time {:.1} s", total.elapsed().as_secs_f64());
    Ok(())
}

/// Many gradient steps on the gait with η known, from the warmed-up state: returns E of the
/// initial gait and the best E found (the model's prediction over the second period).
fn offline_reference(
    args: &Args,
    plant: Box<dyn Plant>,
    x0: &[f64],
    u0: &[f64],
) -> Result<(f64, f64)> {
    // The paper's own optimiser (projected Adam, its rates), for many more steps; the best
    // iterate counts (Adam is not monotone).
    let mut mpc = build_mpc(args, plant, MpcSolver::ProjectedAdam, args.offline)?;
    mpc.solve(x0, &[ETA_TRUE.ln()], u0)?;
    let history = mpc.loss_history();
    let first = -history.first().copied().unwrap_or(f64::NAN);
    let best = -history.iter().copied().fold(f64::INFINITY, f64::min);
    Ok((first, best))
}

const CSV_HEADER: &str = "cycle,E,P_thrust,P_osc,eta_hat,eta_used,residual_thrust,residual_osc,\
     mpc_predicted_E,estimated,time_mpc_s,time_plant_s,time_estimation_s,time_cycle_s";

/// The CSV, new (from cycle 0) or continued at `first_cycle`: the rows of the cycles before it
/// are kept, later ones (written after the snapshot that was restored) dropped.
fn open_csv(path: &str, first_cycle: usize) -> Result<std::fs::File> {
    let mut kept = vec![CSV_HEADER.to_string()];
    if first_cycle > 0 {
        let old = std::fs::read_to_string(path).map_err(|e| file_error(path, e))?;
        kept.extend(
            old.lines()
                .skip(1)
                .filter(|row| {
                    let cycle = row.split(',').next().and_then(|c| c.parse::<usize>().ok());
                    cycle.is_some_and(|c| c < first_cycle)
                })
                .map(str::to_string),
        );
    }
    let mut f = std::fs::File::create(path).map_err(|e| file_error(path, e))?;
    for row in kept {
        writeln!(f, "{row}").map_err(io)?;
    }
    Ok(f)
}

fn file_error(path: &str, e: std::io::Error) -> Error {
    Error::InvalidArgument(format!("{path}: {e}"))
}

fn io(e: std::io::Error) -> Error {
    Error::InvalidArgument(format!("csv: {e}"))
}
