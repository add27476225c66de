//! Moving-horizon state estimation on the swimmer from sparse probes (issue 10, paper eq. 8).
//!
//! The true plant is warmed up under a different gait from the model's, so its wake is one the
//! estimator has never seen; both warm-ups are whole periods of sine-only gaits, so the body's pose
//! (t, x_c, y_c, ψ_end) agrees and only the flow is unknown. The sensors are K velocity probes in
//! the wake plus the two powers. Three runs:
//!
//! - `loop`: the closed loop of paper §III-F with the MPC planning from the MHE's estimate x̂
//!   (θ = log η known), then the same loop planning from the true state; per cycle the relative
//!   L2 error of x̂'s velocity field, of the open-loop prediction from the same prior (no
//!   measurements used) and E = P̄_thrust / P̄_osc of both loops;
//! - `coupled`: (x, log η) estimated together by one MHE from the probes and the powers, the
//!   plant run with its nominal gait, η̂_0 = `--eta-factor` · η_true;
//! - `coupled-loop`: the closed loop of `loop` with the coupled MHE, so the MPC plans from x̂
//!   and with η̂ (paper §III-F, fully coupled), η̂_0 = `--eta-factor` · η_true; the reference
//!   loop plans from the true state with the true η;
//! - `both`: `loop` then `coupled`;
//! - `sensitivity`: the same MPC loop planning from the true state moved a relative distance ε
//!   (each of `--levels`) towards the open-loop prediction x_open (x + α(x_open − x), α set
//!   so that the velocity error is exactly ε; pose kept), no MHE: what E a state error of a given
//!   size costs the paper's controller, whoever makes the error;
//! - `solve`: the diagnosis of one window problem (the first control step, L = 1), solved
//!   `--chunks` times with `--iterations` each: J, the error of ẑ (window start) and of x̂.
//!
//! `--prior smooth` replaces the diagonal arrival weight P = 1/σ_field² per cell by a correlated
//! prior (fluid::prior::SmoothVelocityPrior: σ_field per velocity cell, `--pressure-sigma` per
//! pressure cell, correlated over `--prior-passes` binomial passes, √(k/2) cells), solved in the
//! whitened variable; `--probe-start/--probe-length/--probe-width` move the probe lattice (in
//! semi-major axes behind the body's centre; default 1.5, 3.5, ±1.2). The MPC is the paper's
//! (projected Adam, 5 steps from fresh moments each cycle); `--adam-epsilon` and `--adam-beta2`
//! change Adam's ε and β₂, and `--moments carried` makes it continue its moments from cycle to
//! cycle (`MpcOptions::warm_start_moments`).
//!
//! Run as
//!
//!     cargo run --release --example swimmer_mhe -- --run loop --cycles 8 --out docs/results/swimmer_small_mhe
//!
//! The error is ‖û − u‖ / ‖u − U∞ e_x‖ over both velocity components on the whole grid (the
//! disturbance the swimmer makes, so a uniform stream does not flatter it); the ratio of two such
//! errors does not depend on the normalisation. Times: wall and process CPU (getrusage) per MHE
//! solve.

use std::io::Write;
use std::time::Instant;

use diffmpc::control::closed_loop::{ClosedLoop, ClosedLoopOptions};
use diffmpc::control::estimation::{Estimator, EstimatorOptions, EstimatorSolver};
use diffmpc::control::mhe::{Mhe, MheOptions, MheSolver};
use diffmpc::control::mpc::{Mpc, MpcOptions, MpcSolver};
use diffmpc::control::objective::Objective;
use diffmpc::fluid::prior::SmoothVelocityPrior;
use diffmpc::fluid::SwimmerPlant;
use diffmpc::plants::default_config;
use diffmpc::{Error, Plant, Result};
use serde_json::{json, Value};

/// E = P̄_thrust / P̄_osc, maximised.
const EFFICIENCY: &str = r#"{"terms":[{"type":"ratio","num":0,"den":1,"maximize":true}]}"#;

/// The paper's viscosity.
const ETA_TRUE: f64 = 1e-3;

#[derive(Debug, Clone)]
struct Args {
    plant: String,
    config: Option<String>,
    run: String,
    cycles: usize,
    window: usize,
    iterations: usize,
    probes: usize,
    sampling: String,
    /// σ of the probe readings (m/s) and of the powers (relative) in R = 1/σ².
    probe_sigma: f64,
    power_sigma: f64,
    /// σ of the arrival prior per velocity / pressure cell: P = 1/σ².
    field_sigma: f64,
    /// `diagonal` (P = 1/σ² per cell) or `smooth` (correlated over `prior_passes` binomial
    /// passes, fluid::prior::SmoothVelocityPrior, σ_P = `pressure_sigma` on the pressure).
    prior: String,
    prior_passes: usize,
    pressure_sigma: Option<f64>,
    /// σ of the pose scalars (t, x_c, y_c, ψ_end), which the swimmer knows.
    pose_sigma: f64,
    gait_steps: usize,
    /// Adam's ε in the MPC (the paper: 1e-8, which makes the first steps of every cycle ±rate).
    adam_epsilon: f64,
    /// Adam's second-moment decay β₂ in the MPC (the paper: 0.999).
    adam_beta2: f64,
    /// `--moments carried`: the MPC continues Adam's moments from cycle to cycle
    /// (`MpcOptions::warm_start_moments`); `fresh` (the paper) restarts them every solve.
    carry_moments: bool,
    eta_factor: f64,
    eta_sigma: f64,
    /// The probe lattice: from `probe_start` to `probe_start + probe_length` semi-major axes
    /// behind the body's centre, within ±`probe_width` semi-major axes of its axis.
    probe_start: f64,
    probe_length: f64,
    probe_width: f64,
    /// `--run solve`: how many solves of `--iterations` each are chained (or, `--fresh`, solved
    /// afresh from the prior with 1, 2, … × `--iterations`).
    chunks: usize,
    fresh: bool,
    /// L-BFGS in the prior-scaled variables (`--precondition on|off`) and its memory.
    precondition: bool,
    memory: usize,
    threads: usize,
    out: Option<String>,
    /// `--run sensitivity`: the relative state errors ε planned from.
    levels: Vec<f64>,
}

fn usage() -> ! {
    eprintln!(
        "usage: swimmer_mhe [--plant swimmer-small | --config FILE.json] [--run loop|coupled|coupled-loop|both|sensitivity|solve] \
         [--cycles N] [--window L] [--iterations K] [--probes 8..16] [--sampling end|mean] \
         [--probe-sigma S] [--power-sigma S] [--field-sigma S] [--prior diagonal|smooth] [--prior-passes K] [--pressure-sigma S] \
         [--pose-sigma S] [--gait-steps S] [--adam-epsilon E] [--adam-beta2 B] [--moments fresh|carried] \
         [--eta-factor F] [--eta-sigma S] [--probe-start A] [--probe-length A] [--probe-width A] \
         [--chunks C] [--fresh] [--precondition on|off] [--memory M] [--threads T] [--out PREFIX] \
         [--levels E1,E2,..]"
    );
    std::process::exit(2)
}

fn parse_args() -> Args {
    let mut a = Args {
        plant: "swimmer-small".into(),
        config: None,
        run: "both".into(),
        cycles: 8,
        window: 2,
        iterations: 20,
        probes: 16,
        sampling: "mean".into(),
        probe_sigma: 1e-2,
        power_sigma: 1e-2,
        field_sigma: 1.0,
        prior: "diagonal".into(),
        prior_passes: 18,
        pressure_sigma: None,
        pose_sigma: 1e-6,
        gait_steps: 5,
        adam_epsilon: 1e-8,
        adam_beta2: 0.999,
        carry_moments: false,
        eta_factor: 2.0,
        eta_sigma: 10.0,
        probe_start: 1.5,
        probe_length: 3.5,
        probe_width: 1.2,
        chunks: 4,
        fresh: false,
        precondition: true,
        memory: 10,
        threads: 0,
        out: None,
        levels: vec![0.0, 1e-4, 1e-3, 5e-3, 1e-2, 2e-2, 4e-2],
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().unwrap_or_else(|| usage());
        let number = |s: String| s.parse::<f64>().unwrap_or_else(|_| usage());
        match flag.as_str() {
            "--plant" => a.plant = value(),
            "--config" => a.config = Some(value()),
            "--run" => a.run = value(),
            "--cycles" => a.cycles = number(value()) as usize,
            "--window" => a.window = number(value()) as usize,
            "--iterations" => a.iterations = number(value()) as usize,
            "--probes" => a.probes = number(value()) as usize,
            "--sampling" => a.sampling = value(),
            "--probe-sigma" => a.probe_sigma = number(value()),
            "--power-sigma" => a.power_sigma = number(value()),
            "--field-sigma" => a.field_sigma = number(value()),
            "--prior" => a.prior = value(),
            "--prior-passes" => a.prior_passes = number(value()) as usize,
            "--pressure-sigma" => a.pressure_sigma = Some(number(value())),
            "--pose-sigma" => a.pose_sigma = number(value()),
            "--gait-steps" => a.gait_steps = number(value()) as usize,
            "--adam-epsilon" => a.adam_epsilon = number(value()),
            "--adam-beta2" => a.adam_beta2 = number(value()),
            "--moments" => {
                a.carry_moments = match value().as_str() {
                    "carried" => true,
                    "fresh" => false,
                    _ => usage(),
                }
            }
            "--eta-factor" => a.eta_factor = number(value()),
            "--eta-sigma" => a.eta_sigma = number(value()),
            "--probe-start" => a.probe_start = number(value()),
            "--probe-length" => a.probe_length = number(value()),
            "--probe-width" => a.probe_width = number(value()),
            "--chunks" => a.chunks = number(value()) as usize,
            "--fresh" => a.fresh = true,
            "--precondition" => {
                a.precondition = match value().as_str() {
                    "on" => true,
                    "off" => false,
                    _ => usage(),
                }
            }
            "--memory" => a.memory = number(value()) as usize,
            "--threads" => a.threads = number(value()) as usize,
            "--out" => a.out = Some(value()),
            "--levels" => a.levels = value().split(',').map(|v| number(v.to_string())).collect(),
            _ => usage(),
        }
    }
    if !(1..=64).contains(&a.probes)
        || ![
            "loop",
            "coupled",
            "coupled-loop",
            "both",
            "solve",
            "sensitivity",
        ]
        .contains(&a.run.as_str())
        || !["diagonal", "smooth"].contains(&a.prior.as_str())
    {
        usage()
    }
    a
}

/// The model's config with the probes: a lattice of up to 4 columns of 4 points in the wake
/// behind the body (x from ½ to 4 semi-major axes a past its trailing edge, y within ±1.2 a of its
/// axis), nudged off the grid lines.
fn model_config(args: &Args) -> Result<Value> {
    let text = match &args.config {
        Some(path) => std::fs::read_to_string(path)
            .map_err(|e| Error::InvalidArgument(format!("{path}: {e}")))?,
        None => default_config(&args.plant)?.to_string(),
    };
    let mut value: Value =
        serde_json::from_str(&text).map_err(|e| Error::Config(format!("swimmer config: {e}")))?;
    if args.threads > 0 {
        value["threads"] = args.threads.into();
    }
    let centre = [
        value["body"]["center"][0].as_f64().unwrap_or(0.0),
        value["body"]["center"][1].as_f64().unwrap_or(0.0),
    ];
    let a = value["body"]["semi_major"].as_f64().unwrap_or(0.5);
    let (lx, ly) = (
        value["grid"]["lx"].as_f64().unwrap_or(1.0),
        value["grid"]["ly"].as_f64().unwrap_or(1.0),
    );
    let columns = args.probes.div_ceil(4);
    let mut points = Vec::new();
    'lattice: for c in 0..columns {
        for r in 0..4 {
            if points.len() == args.probes {
                break 'lattice;
            }
            let along = c as f64 / (columns.max(2) - 1) as f64;
            let x = centre[0] + a * (args.probe_start + args.probe_length * along);
            let y = centre[1] + a * args.probe_width * (r as f64 / 1.5 - 1.0);
            // Off the grid lines by an irrational fraction of the box.
            points.push(json!([
                (x + 0.0137 * lx).rem_euclid(lx),
                (y + 0.0071 * ly).rem_euclid(ly)
            ]));
        }
    }
    value["probes"] = Value::Array(points);
    value["probe_sampling"] = json!(args.sampling);
    Ok(value)
}

/// The true plant: the same model warmed up under another sine-only gait (a stronger third
/// pitch harmonic and a weaker heave), so its wake differs and its pose does not.
fn true_config(model: &Value) -> Value {
    let mut value = model.clone();
    value["gait"]["initial"] =
        json!({"pitch_sin": [0.35, 0.0, 0.12], "heave_sin": [0.1, 0.0, 0.06]});
    value
}

fn build_mpc(args: &Args, plant: Box<dyn Plant>) -> Result<Mpc> {
    let dims = plant.dims();
    // The paper's controller: one stage of two periods, projected Adam, 5 steps per cycle, rates
    // 2e-2 (pitch) / 4e-3 (heave), as in examples/swimmer_closed_loop.rs.
    let options = MpcOptions {
        horizon: 1,
        solver: MpcSolver::ProjectedAdam,
        max_iterations: args.gait_steps,
        epsilon: args.adam_epsilon,
        beta2: args.adam_beta2,
        warm_start_moments: args.carry_moments,
        learning_rate: 2e-2,
        tolerance: 0.0,
        ..MpcOptions::default()
    };
    let objective = Objective::from_json(EFFICIENCY, dims.ny, dims.nu)?;
    let mut mpc = Mpc::new(plant, options, objective)?;
    let rates: Vec<f64> = (0..dims.nu)
        .map(|j| if j < dims.nu / 2 { 2e-2 } else { 4e-3 })
        .collect();
    mpc.set_learning_rates(&rates)?;
    Ok(mpc)
}

/// An MHE on its own copy of the model, with the prior, P and R of the arguments; `pose` is the
/// true (t, x_c, y_c, ψ_end), written into the prior.
fn build_mhe(
    args: &Args,
    model: &SwimmerPlant,
    powers: [f64; 2],
    pose: &[f64],
    coupled: bool,
) -> Result<Mhe> {
    let dims = model.dims();
    let options = MheOptions {
        window: args.window,
        solver: MheSolver::Lbfgsb,
        max_iterations: args.iterations,
        tolerance: 0.0,
        estimate_theta: coupled,
        theta_weight: 1.0 / (args.eta_sigma * args.eta_sigma),
        ..MheOptions::default()
    };
    let mut mhe = Mhe::new(model.clone_box(), options)?;
    mhe.set_preconditioning(args.precondition);
    mhe.set_lbfgs_memory(args.memory)?;
    let mut prior = mhe.arrival_prior().to_vec();
    let fields = dims.nx - pose.len();
    prior[fields..].copy_from_slice(pose);
    let mut weights = vec![1.0 / (args.field_sigma * args.field_sigma); dims.nx];
    for w in &mut weights[fields..] {
        *w = 1.0 / (args.pose_sigma * args.pose_sigma);
    }
    mhe.set_arrival_prior(&prior, &weights)?;
    if args.prior == "smooth" {
        let grid = &model.config().solver.grid;
        let sigma_p = args.pressure_sigma.unwrap_or(args.field_sigma);
        let s = SmoothVelocityPrior::new(
            grid.nx,
            grid.ny,
            args.field_sigma,
            sigma_p,
            args.prior_passes,
            dims.nx,
        )?;
        mhe.set_arrival_square_root(Some(Box::new(s)))?;
    }
    let mut r = vec![1.0 / (args.probe_sigma * args.probe_sigma); dims.ny];
    for (k, p) in powers.iter().enumerate() {
        let s = args.power_sigma * p.abs().max(1e-12);
        r[k] = 1.0 / (s * s);
    }
    mhe.set_output_weights(&r)?;
    Ok(mhe)
}

/// Bounds that hold the window start's pose (the trailing scalars) at the swimmer's known pose
/// and leave the fields free. The pose does not depend on the flow, so this is exact; it also keeps
/// L-BFGS from the ill-conditioning a stiff pose prior next to a soft field prior would cause.
/// The smooth prior holds the pose at the prior's (the true pose, moved by the model, which does
/// not depend on the flow) through its zero rows instead: no bounds.
fn fix_pose(args: &Args, mhe: &mut Mhe, pose: &[f64]) -> Result<()> {
    if args.prior == "smooth" {
        return Ok(());
    }
    let nx = mhe.dims().nx;
    let fields = nx - pose.len();
    let (mut lower, mut upper) = (vec![f64::NEG_INFINITY; nx], vec![f64::INFINITY; nx]);
    lower[fields..].copy_from_slice(pose);
    upper[fields..].copy_from_slice(pose);
    mhe.set_state_bounds(&lower, &upper)
}

/// ‖a − b‖ / ‖b − U∞ e_x‖ over the velocity fields (the first 2N entries).
fn field_error(a: &[f64], b: &[f64], cells: usize, background: f64) -> f64 {
    let (mut num, mut den) = (0.0, 0.0);
    for k in 0..2 * cells {
        let d = a[k] - b[k];
        num += d * d;
        let v = if k < cells { b[k] - background } else { b[k] };
        den += v * v;
    }
    (num / den).sqrt()
}

/// Process CPU time (user + system, all threads) in seconds.
fn cpu_seconds() -> f64 {
    // SAFETY: getrusage writes into the struct it is given and nothing else.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    if unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut usage) } != 0 {
        return f64::NAN;
    }
    let t = |tv: libc::timeval| tv.tv_sec as f64 + tv.tv_usec as f64 * 1e-6;
    t(usage.ru_utime) + t(usage.ru_stime)
}

fn io(e: std::io::Error) -> Error {
    Error::InvalidArgument(format!("output: {e}"))
}

fn create(args: &Args, suffix: &str) -> Result<Option<std::fs::File>> {
    match &args.out {
        Some(prefix) => {
            let path = format!("{prefix}_{suffix}");
            std::fs::File::create(&path)
                .map(Some)
                .map_err(|e| Error::InvalidArgument(format!("{path}: {e}")))
        }
        None => Ok(None),
    }
}

fn main() {
    if let Err(e) = run() {
        eprintln!("swimmer_mhe: {e}");
        std::process::exit(1);
    }
}

fn run() -> Result<()> {
    let args = parse_args();
    let total = Instant::now();
    let model_value = model_config(&args)?;
    let mut model = SwimmerPlant::from_config(&model_value)?;
    let mut truth = SwimmerPlant::from_config(&true_config(&model_value))?;
    let dims = model.dims();
    let cells = (dims.nx - 4) / 3;
    let background = model.config().solver.background_velocity;
    println!(
        "# swimmer_mhe {}: {} cells, {} solver steps per cycle, {} probes ({} sampling) + 2 powers, \
         window L = {}, L-BFGS ≤ {} iterations, σ_probe = {} m/s, σ_power = {} (rel), σ_field = {}, \
         σ_pose = {}, prior {} ({} passes), L-BFGS memory {}, prior-scaled variables {}",
        args.config.as_deref().unwrap_or(&args.plant),
        cells,
        model.solver_steps(),
        args.probes,
        args.sampling,
        args.window,
        args.iterations,
        args.probe_sigma,
        args.power_sigma,
        args.field_sigma,
        args.pose_sigma,
        args.prior,
        args.prior_passes,
        args.memory,
        if args.precondition { "on" } else { "off" }
    );
    println!("# {}", model.output_layout());
    let x_model = model.initial_state()?;
    let x_true = truth.initial_state()?;
    let pose = &x_true[3 * cells..];
    let pose_gap = pose
        .iter()
        .zip(&x_model[3 * cells..])
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    println!(
        "# warm-ups: the prior's velocity error {:.4} (relative), pose difference {:.2e} (known pose \
         written into the prior)",
        field_error(&x_model, &x_true, cells, background),
        pose_gap
    );
    // Scales of the powers for R: what the model predicts from its prior at the nominal gait.
    let (u0, theta_true) = (model.nominal_input(), vec![ETA_TRUE.ln()]);
    let (mut xn, mut y0) = (vec![0.0; dims.nx], vec![0.0; dims.ny]);
    model.step(&x_model, &u0, &theta_true, &mut xn, &mut y0)?;
    let powers = [y0[0], y0[1]];
    if args.run == "sensitivity" {
        let starts = [x_true.clone(), x_model.clone()];
        return sensitivity_experiment(&args, &model, truth, starts, cells, background);
    }
    if args.run == "solve" {
        return solve_experiment(&args, &model, truth, powers, cells, background);
    }
    if args.run == "coupled-loop" {
        loop_experiment(&args, &model, truth, powers, cells, background, true)?;
        println!("# total wall time {:.1} s", total.elapsed().as_secs_f64());
        return Ok(());
    }
    if args.run != "coupled" {
        loop_experiment(
            &args,
            &model,
            truth.clone(),
            powers,
            cells,
            background,
            false,
        )?;
    }
    if args.run != "loop" {
        coupled_experiment(&args, &model, truth, powers, cells, background)?;
    }
    println!("# total wall time {:.1} s", total.elapsed().as_secs_f64());
    Ok(())
}

/// The loop on `truth` (true η) whose MPC plans with `theta_hat`; the coupled MHE, when one is
/// attached, moves θ̂ from there.
fn closed_loop(
    args: &Args,
    model: &SwimmerPlant,
    truth: SwimmerPlant,
    theta_hat: &[f64],
) -> Result<ClosedLoop> {
    let estimator = Estimator::new(
        model.clone_box(),
        EstimatorOptions {
            window: 1,
            capacity: 1,
            solver: EstimatorSolver::GradientDescent,
            ..EstimatorOptions::default()
        },
    )?;
    let theta = [ETA_TRUE.ln()];
    ClosedLoop::new(
        Box::new(truth),
        &theta,
        build_mpc(args, model.clone_box())?,
        estimator,
        theta_hat,
        &model.nominal_input(),
        ClosedLoopOptions {
            // The parameter estimator is off: θ is known, or the coupled MHE estimates it.
            estimate_every: 0,
            ..ClosedLoopOptions::default()
        },
    )
}

fn loop_experiment(
    args: &Args,
    model: &SwimmerPlant,
    truth: SwimmerPlant,
    powers: [f64; 2],
    cells: usize,
    background: f64,
    coupled: bool,
) -> Result<()> {
    let dims = model.dims();
    let theta = [ETA_TRUE.ln()];
    let mut on_truth = closed_loop(args, model, truth.clone(), &theta)?;
    let pose = on_truth.state()[3 * cells..].to_vec();
    let mhe = build_mhe(args, model, powers, &pose, coupled)?;
    let prior = mhe.arrival_prior().to_vec();
    let theta_hat = if coupled {
        [(args.eta_factor * ETA_TRUE).ln()]
    } else {
        theta
    };
    if coupled {
        println!(
            "# coupled loop: the MPC plans from x̂ with η̂, η̂_0 = {:.3e}, σ(log η) prior = {}",
            theta_hat[0].exp(),
            args.eta_sigma
        );
    }
    let mut estimated = closed_loop(args, model, truth, &theta_hat)?.with_state_estimator(mhe)?;
    let mut csv = create(args, "state.csv")?;
    if let Some(f) = csv.as_mut() {
        writeln!(
            f,
            "cycle,error_mhe,error_open_loop,reduction,E_estimated,E_true_state,mhe_status,\
             mhe_iterations,mhe_loss,mhe_wall_s,mhe_cpu_s,mpc_wall_s,eta_used,eta_hat,eta_error"
        )
        .map_err(io)?;
    }
    println!(
        "cycle  err(x̂)     err(open)  reduction  E(x̂ loop)  E(x loop)  MHE it  J           wall    cpu     (s)"
    );
    let mut open_loop = model.clone();
    let mut x_open = prior;
    let (mut e_est, mut e_true) = (Vec::new(), Vec::new());
    let (mut y, mut x_next) = (vec![0.0; dims.ny], vec![0.0; dims.nx]);
    let mut solve_wall = Vec::new();
    let mut solve_cpu = Vec::new();
    let mut poses = Vec::new();
    for cycle in 0..=args.cycles {
        // The estimate the MPC is about to plan from against the true state now.
        let x_hat = estimated.state_used().to_vec();
        let x_now = estimated.state().to_vec();
        poses.push(x_now[3 * cells..].to_vec());
        let err = field_error(&x_hat, &x_now, cells, background);
        let err_open = field_error(&x_open, &x_now, cells, background);
        if cycle == args.cycles {
            println!(
                "{cycle:5}  {err:.4e}  {err_open:.4e}  {:9.2}  (final estimate)",
                err_open / err
            );
            if let Some(f) = csv.as_mut() {
                writeln!(
                    f,
                    "{cycle},{err:.8e},{err_open:.8e},{:.6},,,,,,,,,,{:.10e},{:.6e}",
                    err_open / err,
                    estimated.theta_hat()[0].exp(),
                    (estimated.theta_hat()[0].exp() / ETA_TRUE - 1.0).abs()
                )
                .map_err(io)?;
            }
            break;
        }
        // This step's solve will have the window start at cycle s = max(0, cycle + 1 − L).
        let start = (cycle + 1).saturating_sub(args.window);
        if let Some(mhe) = estimated.state_estimator_mut() {
            fix_pose(args, mhe, &poses[start])?;
        }
        let cpu0 = cpu_seconds();
        let r = estimated.step()?;
        let cpu = cpu_seconds() - cpu0;
        let info = r
            .state_estimation
            .clone()
            .expect("the loop estimates the state");
        // The MHE's share of the cycle's CPU: its wall share of the cycle (MPC, plant and MHE run
        // one after another on the same threads).
        let cycle_wall = r.time_mpc_s + r.time_plant_s + r.time_state_estimation_s;
        let mhe_cpu = cpu * r.time_state_estimation_s / cycle_wall.max(1e-12);
        solve_wall.push(r.time_state_estimation_s);
        solve_cpu.push(mhe_cpu);
        if let Some(mhe) = estimated.state_estimator() {
            let h = mhe.loss_history();
            println!(
                "#   MHE J: {:.4e} -> {:.4e} over {} iterates ({:?}, |∇| {:.2e})",
                h.first().copied().unwrap_or(f64::NAN),
                h.last().copied().unwrap_or(f64::NAN),
                h.len(),
                info.status,
                info.optimality
            );
        }
        let r_true = on_truth.step()?;
        // η the MPC planned this cycle with, and η̂ after the MHE (the same η_true unless coupled).
        let (eta_used, eta_hat) = (r.theta_used[0].exp(), r.theta_after[0].exp());
        let eta_error = (eta_hat / ETA_TRUE - 1.0).abs();
        if coupled {
            println!("#   η̂: {eta_used:.6e} -> {eta_hat:.6e} (|η̂/η − 1| = {eta_error:.3e})");
        }
        let efficiency = |y: &[f64]| y[0] / y[1];
        e_est.push(efficiency(&r.y_true));
        e_true.push(efficiency(&r_true.y_true));
        open_loop.step(&x_open, &r.u, &theta, &mut x_next, &mut y)?;
        std::mem::swap(&mut x_open, &mut x_next);
        println!(
            "{cycle:5}  {err:.4e}  {err_open:.4e}  {:9.2}  {:9.5}  {:9.5}  {:6}  {:.4e}  {:6.1}  {:6.1}",
            err_open / err,
            e_est[cycle],
            e_true[cycle],
            info.iterations,
            info.final_loss,
            r.time_state_estimation_s,
            mhe_cpu
        );
        if let Some(f) = csv.as_mut() {
            writeln!(
                f,
                "{cycle},{err:.8e},{err_open:.8e},{:.6},{:.10e},{:.10e},{:?},{},{:.8e},{:.3},{:.3},{:.3},\
                 {eta_used:.10e},{eta_hat:.10e},{eta_error:.6e}",
                err_open / err,
                e_est[cycle],
                e_true[cycle],
                info.status,
                info.iterations,
                info.final_loss,
                r.time_state_estimation_s,
                mhe_cpu,
                r.time_mpc_s
            )
            .map_err(io)?;
            f.flush().map_err(io)?;
        }
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    let n = e_est.len();
    let last_half = n / 2;
    let (a, b) = (mean(&e_est[last_half..]), mean(&e_true[last_half..]));
    println!(
        "# E over cycles {last_half}..{n}: {a:.5} on the estimated state vs {b:.5} on the true \
         state (gap {:.2} %); final E {:.5} vs {:.5} (gap {:.2} %)",
        100.0 * (a - b).abs() / b.abs(),
        e_est[n - 1],
        e_true[n - 1],
        100.0 * (e_est[n - 1] - e_true[n - 1]).abs() / e_true[n - 1].abs()
    );
    println!(
        "# MHE solve: mean wall {:.1} s, mean CPU {:.1} s (max wall {:.1} s) over {} solves",
        mean(&solve_wall),
        mean(&solve_cpu),
        solve_wall.iter().copied().fold(0.0, f64::max),
        solve_wall.len()
    );
    Ok(())
}

/// `--run sensitivity`: the MPC loop (θ known, no estimator) planning at every cycle from
/// x + α(x_open − x), where x is the true state, x_open the model's open-loop prediction from its
/// own warm-up under the same inputs, and α = ε / err(x_open, x) fixes the velocity error at ε;
/// the pose is the true one. ε = 0 is the loop on the true state of `--run loop`.
fn sensitivity_experiment(
    args: &Args,
    model: &SwimmerPlant,
    truth: SwimmerPlant,
    starts: [Vec<f64>; 2],
    cells: usize,
    background: f64,
) -> Result<()> {
    let dims = model.dims();
    let theta = [ETA_TRUE.ln()];
    let fields = 3 * cells;
    let [x_true, x_model] = starts;
    let mut csv = create(args, "sensitivity.csv")?;
    if let Some(f) = csv.as_mut() {
        writeln!(f, "level,cycle,E,error_used,error_open,u,gradient").map_err(io)?;
    }
    let mut table: Vec<(f64, Vec<f64>)> = Vec::new();
    for &level in &args.levels {
        let started = Instant::now();
        let mut mpc = build_mpc(args, model.clone_box())?;
        let (mut true_plant, mut open) = (truth.clone(), model.clone());
        let (mut x, mut x_open) = (x_true.clone(), x_model.clone());
        let mut u_prev = model.nominal_input();
        let (mut x_next, mut open_next) = (vec![0.0; dims.nx], vec![0.0; dims.nx]);
        let (mut y, mut y_open) = (vec![0.0; dims.ny], vec![0.0; dims.ny]);
        let mut efficiencies = Vec::new();
        for cycle in 0..args.cycles {
            let error_open = field_error(&x_open, &x, cells, background);
            let alpha = if level > 0.0 { level / error_open } else { 0.0 };
            let mut x_used = x.clone();
            for k in 0..fields {
                x_used[k] += alpha * (x_open[k] - x[k]);
            }
            let error_used = field_error(&x_used, &x, cells, background);
            // The objective's gradient where this cycle's solve starts (the last plan), from
            // the state planned on: its smallest components are what Adam's first, ±rate
            // steps amplify.
            let start = if mpc.has_plan() {
                mpc.plan().to_vec()
            } else {
                u_prev.clone()
            };
            let mut gradient = vec![0.0; start.len()];
            mpc.loss_and_gradient(&x_used, &theta, &u_prev, &start, &mut gradient)?;
            let solution = mpc.solve(&x_used, &theta, &u_prev)?;
            true_plant.step(&x, &solution.u_apply, &theta, &mut x_next, &mut y)?;
            open.step(
                &x_open,
                &solution.u_apply,
                &theta,
                &mut open_next,
                &mut y_open,
            )?;
            let e = y[0] / y[1];
            efficiencies.push(e);
            if let Some(f) = csv.as_mut() {
                let join = |v: &[f64]| {
                    v.iter()
                        .map(|v| format!("{v:.10e}"))
                        .collect::<Vec<_>>()
                        .join(" ")
                };
                writeln!(
                    f,
                    "{level:e},{cycle},{e:.10e},{error_used:.6e},{error_open:.6e},{},{}",
                    join(&solution.u_apply),
                    join(&gradient)
                )
                .map_err(io)?;
            }
            std::mem::swap(&mut x, &mut x_next);
            std::mem::swap(&mut x_open, &mut open_next);
            u_prev = solution.u_apply;
        }
        println!(
            "# ε = {level:.1e}: E per cycle {:?} ({:.1} s wall)",
            efficiencies
                .iter()
                .map(|e| (e * 1e5).round() / 1e5)
                .collect::<Vec<_>>(),
            started.elapsed().as_secs_f64()
        );
        table.push((level, efficiencies));
    }
    // The same summary as `--run loop`: the mean E over the second half against ε = 0.
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    let half = args.cycles / 2;
    let reference = table
        .iter()
        .find(|(l, _)| *l == 0.0)
        .map(|(_, e)| mean(&e[half..]));
    println!(
        "level      mean E (cycles {half}..{})  gap to ε = 0",
        args.cycles
    );
    for (level, e) in &table {
        let m = mean(&e[half..]);
        let gap = reference.map_or(f64::NAN, |r| 100.0 * (m - r).abs() / r.abs());
        println!("{level:9.1e}  {m:9.5}                 {gap:6.1} %");
    }
    Ok(())
}

fn coupled_experiment(
    args: &Args,
    model: &SwimmerPlant,
    mut truth: SwimmerPlant,
    powers: [f64; 2],
    cells: usize,
    background: f64,
) -> Result<()> {
    let dims = model.dims();
    let theta_true = [ETA_TRUE.ln()];
    let mut x = truth.initial_state()?;
    let pose = x[3 * cells..].to_vec();
    let mut mhe = build_mhe(args, model, powers, &pose, true)?;
    let mut theta = [(args.eta_factor * ETA_TRUE).ln()];
    println!(
        "# coupled MHE: (x, log η) from the probes and powers, η̂_0 = {:.3e}, σ(log η) prior = {}",
        theta[0].exp(),
        args.eta_sigma
    );
    let mut poses = vec![pose];
    let mut csv = create(args, "coupled.csv")?;
    if let Some(f) = csv.as_mut() {
        writeln!(
            f,
            "cycle,eta_hat,eta_error,error_mhe,mhe_status,mhe_iterations,mhe_loss,mhe_wall_s,mhe_cpu_s"
        )
        .map_err(io)?;
    }
    println!("cycle  η̂             |η̂/η − 1|   err(x̂)      MHE it  J           wall    cpu   (s)");
    let u = model.nominal_input();
    let (mut x_next, mut y) = (vec![0.0; dims.nx], vec![0.0; dims.ny]);
    for cycle in 0..args.cycles {
        truth.step(&x, &u, &theta_true, &mut x_next, &mut y)?;
        std::mem::swap(&mut x, &mut x_next);
        poses.push(x[3 * cells..].to_vec());
        mhe.push(&u, &y, None)?;
        fix_pose(
            args,
            &mut mhe,
            &poses[(cycle + 1).saturating_sub(args.window)],
        )?;
        let cpu0 = cpu_seconds();
        let info = mhe.estimate(&mut theta)?;
        let cpu = cpu_seconds() - cpu0;
        let eta = theta[0].exp();
        let eta_error = (eta / ETA_TRUE - 1.0).abs();
        let err = field_error(mhe.state_estimate(), &x, cells, background);
        println!(
            "{cycle:5}  {eta:.6e}  {eta_error:.3e}  {err:.4e}  {:6}  {:.4e}  {:6.1}  {cpu:6.1}",
            info.iterations, info.final_loss, info.solve_time_s
        );
        if let Some(f) = csv.as_mut() {
            writeln!(
                f,
                "{cycle},{eta:.10e},{eta_error:.6e},{err:.8e},{:?},{},{:.8e},{:.3},{cpu:.3}",
                info.status, info.iterations, info.final_loss, info.solve_time_s
            )
            .map_err(io)?;
            f.flush().map_err(io)?;
        }
    }
    Ok(())
}

/// `--run solve`: the diagnosis of one window problem. The true plant runs one control step at the
/// nominal gait; the MHE (window 1) solves that window `--chunks` times with `--iterations`
/// each (each solve restarts L-BFGS from the last ẑ, the prior unchanged; with `--fresh` each
/// solve starts afresh from the prior with 1, 2, … × `--iterations`, i.e. the points of one
/// uninterrupted solve, since L-BFGS is deterministic), and after each J, its readings' part
/// (J − the arrival term), the error of ẑ against the true start state and of x̂ against the
/// true end state are printed.
fn solve_experiment(
    args: &Args,
    model: &SwimmerPlant,
    mut truth: SwimmerPlant,
    powers: [f64; 2],
    cells: usize,
    background: f64,
) -> Result<()> {
    let dims = model.dims();
    let theta = [ETA_TRUE.ln()];
    let x0 = truth.initial_state()?;
    let pose = x0[3 * cells..].to_vec();
    let u = model.nominal_input();
    let (mut x1, mut y) = (vec![0.0; dims.nx], vec![0.0; dims.ny]);
    truth.step(&x0, &u, &theta, &mut x1, &mut y)?;
    let mut args = args.clone();
    args.window = 1;
    let fresh_mhe = |iterations: usize| -> Result<Mhe> {
        let mut a = args.clone();
        a.iterations = iterations;
        let mut mhe = build_mhe(&a, model, powers, &pose, false)?;
        fix_pose(&a, &mut mhe, &pose)?;
        mhe.push(&u, &y, None)?;
        Ok(mhe)
    };
    let mut mhe = fresh_mhe(args.iterations)?;
    let prior = mhe.arrival_prior().to_vec();
    let mut open = model.clone();
    let mut x_open = vec![0.0; dims.nx];
    let mut y_open = vec![0.0; dims.ny];
    open.step(&prior, &u, &theta, &mut x_open, &mut y_open)?;
    println!(
        "# solve: prior err(z) {:.4}, open-loop err(x1) {:.4}",
        field_error(&prior, &x0, cells, background),
        field_error(&x_open, &x1, cells, background)
    );
    // R as build_mhe sets it, for the readings' part of J.
    let mut r = vec![1.0 / (args.probe_sigma * args.probe_sigma); dims.ny];
    for (k, p) in powers.iter().enumerate() {
        let s = args.power_sigma * p.abs().max(1e-12);
        r[k] = 1.0 / (s * s);
    }
    println!(
        "iterations  J_before    J_after     J_readings  err(ẑ)   err(x̂)   |∇|        cpu (s)"
    );
    let mut done = 0;
    let mut th = theta;
    for chunk in 1..=args.chunks {
        if args.fresh {
            mhe = fresh_mhe(chunk * args.iterations)?;
        }
        let cpu0 = cpu_seconds();
        let info = mhe.estimate(&mut th)?;
        let cpu = cpu_seconds() - cpu0;
        done = if args.fresh {
            info.iterations
        } else {
            done + info.iterations
        };
        let h = mhe.loss_history();
        let mut y_hat = vec![0.0; dims.ny];
        open.step(
            mhe.window_start_estimate(),
            &u,
            &theta,
            &mut x_open,
            &mut y_hat,
        )?;
        let readings: f64 = (0..dims.ny).map(|j| r[j] * (y_hat[j] - y[j]).powi(2)).sum();
        println!(
            "{done:10}  {:.4e}  {:.4e}  {readings:.4e}  {:.4}   {:.4}   {:.3e}  {cpu:.1}",
            h.first().copied().unwrap_or(f64::NAN),
            info.final_loss,
            field_error(mhe.window_start_estimate(), &x0, cells, background),
            field_error(mhe.state_estimate(), &x1, cells, background),
            info.optimality
        );
    }
    Ok(())
}
