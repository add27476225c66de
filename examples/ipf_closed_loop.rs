//! The paper's accelerator experiment (§VI, `data/ipf/experiment.json`) in Rust: 11 closed-loop
//! steps of static-horizon MPC on the IPF beamline with expanding-window estimation of the
//! incoming beam θ = (σx, σpx, σy, σpy). The same loop as `c_examples/ipf_mpc.c`, on the library
//! directly. Each step t: measure the true plant's 8 sizes at the applied setpoints u_t, add the
//! record, re-estimate θ over all records so far, and solve the MPC from u_t for u_{t+1}.
//!
//! Two variants: the paper's solvers (projected Adam 50 iterations lr 1e-2 on losses in mm, Adam
//! estimation 50 iterations lr 1e-3 on θ/θ_guess) and diffmpc's (projected quasi-Newton with the
//! 14 mm limit as a hard 13.9 mm constraint and a terminal tracking weight, Levenberg–Marquardt
//! estimation). `main` prints both trajectories of σ_D side by side and their quality: the
//! integrated |σ_D − 10 mm|, the worst overshoot, the step from which σ_D stays within 0.5 mm,
//! and the largest size from step 2 on. Every update also reports the condition number of the
//! window's information matrix about θ (`Estimator::diagnostics`).
//!
//!     cargo run --release --example ipf_closed_loop [-- --steps N]

use std::time::Instant;

use diffmpc::control::estimation::{
    Estimator, EstimatorOptions, EstimatorSolver, Reparameterization,
};
use diffmpc::control::mpc::{Mpc, MpcOptions, MpcSolver};
use diffmpc::control::objective::Objective;
use diffmpc::plants::default_plant;
use diffmpc::Result;

pub const THETA_TRUE: [f64; 4] = [0.005, 0.001, 0.0045, 0.0009];
pub const THETA_GUESS: [f64; 4] = [0.0065, 0.0007, 0.003375, 0.00126];
const THETA_MIN: [f64; 4] = [1e-4, 1e-5, 1e-4, 1e-5];
const THETA_MAX: [f64; 4] = [0.05, 0.01, 0.05, 0.01];
pub const LIMIT_MM: f64 = 14.0;
pub const TARGET_MM: f64 = 10.0;

/// The paper's cost (eqs. 20–22, λ_smooth = 1e-4) on outputs in mm.
const OBJECTIVE_SOFT: &str = r#"{"output_scale": 1000.0, "terms": [
    {"type": "track", "outputs": [6, 7], "reference": [0.01, 0.01], "weight": 1.0},
    {"type": "smooth", "weight": 1e-4},
    {"type": "soft_upper", "outputs": "all", "bound": 0.014, "weight": 1.0}]}"#;

/// diffmpc's variant: the limit as a hard constraint with a 0.1 mm margin, and the end of the
/// horizon weighted as well as every stage. With the stage costs alone the plan spends its first
/// stages on the constraint and σ_D dips to 3.1 mm (σx, step 2) and 4.7 mm (σy, step 3) before it
/// settles at step 5; the terminal weight makes the plan land σ_D on 10 mm at the first step
/// and stay there (the `quality` table of `main`).
const OBJECTIVE_HARD: &str = r#"{"output_scale": 1000.0, "terms": [
    {"type": "track", "outputs": [6, 7], "reference": [0.01, 0.01], "weight": 1.0},
    {"type": "terminal", "outputs": [6, 7], "reference": [0.01, 0.01], "weight": 4.0},
    {"type": "smooth", "weight": 1e-4},
    {"type": "hard_upper", "outputs": "all", "bound": 0.0139}]}"#;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Variant {
    Paper,
    Diffmpc,
}

impl Variant {
    pub fn name(self) -> &'static str {
        match self {
            Variant::Paper => "paper",
            Variant::Diffmpc => "diffmpc",
        }
    }
}

/// One step of the loop, as measured.
#[derive(Debug, Clone)]
pub struct Step {
    pub u: Vec<f64>,
    pub y_mm: Vec<f64>,
    /// θ̂ after this step's update.
    pub theta: Vec<f64>,
    /// max_i |θ̂_i/θ_true,i − 1| after the update.
    pub theta_error: f64,
    pub mpc_loss: f64,
    pub estimation_loss: f64,
    /// The condition number of the window's information matrix about θ after this step's
    /// record (`Estimator::diagnostics`, in θ's units; ∞ while θ is not identified).
    pub condition_number: f64,
    pub mpc_history: Vec<f64>,
    pub estimation_history: Vec<f64>,
    pub time_ms: f64,
}

/// One variant's controller and estimator settings.
pub struct Settings {
    pub mpc: MpcOptions,
    pub objective: String,
    pub estimator: EstimatorOptions,
    /// The most any setpoint may move per step, 1/m².
    pub rate_limit: f64,
}

pub fn settings(variant: Variant) -> Settings {
    let (mpc, objective, estimator) = match variant {
        Variant::Paper => (
            MpcOptions {
                horizon: 5,
                solver: MpcSolver::ProjectedAdam,
                max_iterations: 50,
                learning_rate: 1e-2,
                ..MpcOptions::default()
            },
            OBJECTIVE_SOFT,
            EstimatorOptions {
                window: 0,
                solver: EstimatorSolver::Adam,
                max_iterations: 50,
                learning_rate: 1e-3,
                output_scale: 1000.0,
                ..EstimatorOptions::default()
            },
        ),
        Variant::Diffmpc => (
            MpcOptions {
                horizon: 5,
                solver: MpcSolver::ProjectedQuasiNewton,
                max_iterations: 100,
                learning_rate: 1e-2,
                ..MpcOptions::default()
            },
            OBJECTIVE_HARD,
            EstimatorOptions {
                window: 0,
                solver: EstimatorSolver::LevenbergMarquardt,
                max_iterations: 20,
                learning_rate: 1e-3,
                output_scale: 1000.0,
                ..EstimatorOptions::default()
            },
        ),
    };
    Settings {
        mpc,
        objective: objective.to_string(),
        estimator,
        rate_limit: 0.1,
    }
}

pub fn run_loop(variant: Variant, steps: usize) -> Result<Vec<Step>> {
    run_with(&settings(variant), steps)
}

pub fn run_with(settings: &Settings, steps: usize) -> Result<Vec<Step>> {
    let mut truth = default_plant("ipf")?;
    let model = default_plant("ipf")?;
    let dims = model.dims();
    let (mpc_options, estimator_options) = (settings.mpc.clone(), settings.estimator.clone());
    let objective = Objective::from_json(&settings.objective, dims.ny, dims.nu)?;
    let mut mpc = Mpc::new(model.clone(), mpc_options, objective)?;
    mpc.set_bounds(&[-4.0; 7], &[4.0; 7], &[settings.rate_limit; 7])?;
    let mut estimator = Estimator::new(model, estimator_options)?;
    estimator.set_bounds(&THETA_MIN, &THETA_MAX)?;
    // The paper's Adam works on θ/θ_guess.
    let scale: Vec<Reparameterization> = THETA_GUESS
        .iter()
        .map(|&c| Reparameterization::Scale(c))
        .collect();
    estimator.set_reparameterization(&scale)?;

    let mut u = truth.nominal_input();
    let mut theta_hat = THETA_GUESS.to_vec();
    let mut y = vec![0.0; dims.ny];
    let mut record = Vec::with_capacity(steps);
    for _ in 0..steps {
        let start = Instant::now();
        truth.step(&[], &u, &THETA_TRUE, &mut [], &mut y)?;
        estimator.push(&[], &u, &y)?;
        let estimation = estimator.estimate(&mut theta_hat)?;
        let estimation_history = estimator.loss_history().to_vec();
        let condition_number = estimator.diagnostics(&theta_hat)?.condition_number;
        let solution = mpc.solve(&[], &theta_hat, &u)?;
        let time_ms = start.elapsed().as_secs_f64() * 1e3;
        let theta_error = theta_hat
            .iter()
            .zip(&THETA_TRUE)
            .map(|(a, b)| (a / b - 1.0).abs())
            .fold(0.0, f64::max);
        record.push(Step {
            u: u.clone(),
            y_mm: y.iter().map(|v| v * 1e3).collect(),
            theta: theta_hat.clone(),
            theta_error,
            mpc_loss: solution.info.final_loss,
            estimation_loss: estimation.final_loss,
            condition_number,
            mpc_history: mpc.loss_history().to_vec(),
            estimation_history,
            time_ms,
        });
        u = solution.u_apply;
    }
    Ok(record)
}

/// The first step from which all 8 sizes stay below the limit to the end, if any.
pub fn first_feasible_step(run: &[Step]) -> Option<usize> {
    (0..run.len()).find(|&t| {
        run[t..]
            .iter()
            .all(|s| s.y_mm.iter().all(|&v| v < LIMIT_MM))
    })
}

/// max |σ_D − 10 mm| over the two terminal sizes at the last step.
pub fn terminal_error_mm(run: &[Step]) -> f64 {
    let last = &run[run.len() - 1].y_mm;
    (last[6] - TARGET_MM).abs().max((last[7] - TARGET_MM).abs())
}

/// How the terminal sizes σ_D = (σx_D, σy_D) travel to the 10 mm target over the loop.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Quality {
    /// Σ over steps and both sizes of |σ_D − 10 mm|, mm.
    pub integrated_mm: f64,
    /// The largest move of σ_D past 10 mm, to the far side from where that size started (a dip
    /// below 10 mm for a size that started above), mm; 0 if neither crosses.
    pub worst_overshoot_mm: f64,
    /// The first step from which both sizes stay within 0.5 mm of 10 mm.
    pub settle_step: Option<usize>,
    /// The largest of all 8 sizes from step 2 on, mm.
    pub max_size_from_step_2_mm: f64,
}

pub fn quality(run: &[Step]) -> Quality {
    let mut quality = Quality {
        integrated_mm: 0.0,
        worst_overshoot_mm: 0.0,
        settle_step: None,
        max_size_from_step_2_mm: 0.0,
    };
    for o in [6, 7] {
        let side = (run[0].y_mm[o] - TARGET_MM).signum();
        for s in run {
            let error = s.y_mm[o] - TARGET_MM;
            quality.integrated_mm += error.abs();
            if error * side < 0.0 {
                quality.worst_overshoot_mm = quality.worst_overshoot_mm.max(error.abs());
            }
        }
    }
    quality.settle_step = (0..run.len()).find(|&t| {
        run[t..]
            .iter()
            .all(|s| (s.y_mm[6] - TARGET_MM).abs() <= 0.5 && (s.y_mm[7] - TARGET_MM).abs() <= 0.5)
    });
    quality.max_size_from_step_2_mm = run
        .iter()
        .skip(2)
        .flat_map(|s| s.y_mm.iter().copied())
        .fold(0.0, f64::max);
    quality
}

pub fn print_run(variant: Variant, run: &[Step]) {
    println!("\n== {} solvers ==", variant.name());
    println!(
        "step |  sx_a  sy_a  sx_b  sy_b  sx_c  sy_c  sx_d  sy_d [mm] | {:<55} | theta err | cond(F)  |   MPC loss  est. loss |      ms",
        "Q1..Q7 [1/m^2]"
    );
    for (t, s) in run.iter().enumerate() {
        let sizes: String = s.y_mm.iter().map(|v| format!("{v:6.2}")).collect();
        let u: String = s.u.iter().map(|v| format!("{v:7.3} ")).collect();
        println!(
            "{t:4} |{sizes}      | {u}| {:9.2e} | {:8.2e} | {:10.3e} {:10.3e} | {:7.3}",
            s.theta_error, s.condition_number, s.mpc_loss, s.estimation_loss, s.time_ms
        );
    }
}

#[allow(dead_code)]
fn main() -> Result<()> {
    let mut steps = 11;
    let args: Vec<String> = std::env::args().collect();
    if let Some(i) = args.iter().position(|a| a == "--steps") {
        steps = args.get(i + 1).and_then(|s| s.parse().ok()).unwrap_or(11);
    }
    let mut summary = vec![];
    for variant in [Variant::Paper, Variant::Diffmpc] {
        let run = run_loop(variant, steps)?;
        print_run(variant, &run);
        summary.push((variant, run));
    }
    println!("\n== sigma_D = (sx_d, sy_d) per step [mm] ==");
    print!("step |");
    for (variant, _) in &summary {
        print!(" {:>17} |", variant.name());
    }
    println!();
    for t in 0..steps {
        print!("{t:4} |");
        for (_, run) in &summary {
            print!("  {:7.3} {:7.3} |", run[t].y_mm[6], run[t].y_mm[7]);
        }
        println!();
    }
    println!(
        "\n{:<8} | integrated |sigma_D - 10| [mm] | worst overshoot [mm] | settled (0.5 mm) from step | max size from step 2 [mm]",
        "solvers"
    );
    for (variant, run) in &summary {
        let q = quality(run);
        println!(
            "{:<8} | {:>30.3} | {:>20.3} | {:>26} | {:>25.3}",
            variant.name(),
            q.integrated_mm,
            q.worst_overshoot_mm,
            q.settle_step.map_or("never".into(), |t| t.to_string()),
            q.max_size_from_step_2_mm
        );
    }
    println!("\n== side by side ==");
    println!(
        "{:<8} | first step all < 14 mm | final |sigma_D - 10 mm| | theta err after each step",
        "solvers"
    );
    for (variant, run) in &summary {
        let errors: Vec<String> = run
            .iter()
            .map(|s| format!("{:.1e}", s.theta_error))
            .collect();
        println!(
            "{:<8} | {:>22} | {:>22.3e} mm | {}",
            variant.name(),
            first_feasible_step(run).map_or("never".into(), |t| t.to_string()),
            terminal_error_mm(run),
            errors.join(" ")
        );
    }
    Ok(())
}
