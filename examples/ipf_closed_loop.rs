//! The paper's accelerator experiment (§VI, `data/ipf/experiment.json`) in Rust: 11 closed-loop
//! steps of static-horizon MPC on the IPF beamline with expanding-window estimation of the
//! incoming beam θ = (σx, σpx, σy, σpy). The same loop as `c_examples/ipf_mpc.c`, on the library
//! directly. Each step t: measure the true plant's 8 sizes at the applied setpoints u_t, add the
//! record, re-estimate θ over all records so far, and solve the MPC from u_t for u_{t+1}.
//!
//! Two variants: the paper's solvers (projected Adam 50 iterations lr 1e-2 on losses in mm, Adam
//! estimation 50 iterations lr 1e-3 on θ/θ_guess) and diffmpc's (projected quasi-Newton with the
//! 14 mm limit as a hard 13.9 mm constraint, Levenberg–Marquardt estimation).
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

/// diffmpc's variant: the limit as a hard constraint with a 0.1 mm margin.
const OBJECTIVE_HARD: &str = r#"{"output_scale": 1000.0, "terms": [
    {"type": "track", "outputs": [6, 7], "reference": [0.01, 0.01], "weight": 1.0},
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
    pub mpc_history: Vec<f64>,
    pub estimation_history: Vec<f64>,
    pub time_ms: f64,
}

pub fn run_loop(variant: Variant, steps: usize) -> Result<Vec<Step>> {
    let mut truth = default_plant("ipf")?;
    let model = default_plant("ipf")?;
    let dims = model.dims();
    let (mpc_options, objective, estimator_options) = match variant {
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
    let objective = Objective::from_json(objective, dims.ny, dims.nu)?;
    let mut mpc = Mpc::new(model.clone(), mpc_options, objective)?;
    mpc.set_bounds(&[-4.0; 7], &[4.0; 7], &[0.1; 7])?;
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

pub fn print_run(variant: Variant, run: &[Step]) {
    println!("\n== {} solvers ==", variant.name());
    println!(
        "step |  sx_a  sy_a  sx_b  sy_b  sx_c  sy_c  sx_d  sy_d [mm] | {:<55} | theta err |   MPC loss  est. loss |      ms",
        "Q1..Q7 [1/m^2]"
    );
    for (t, s) in run.iter().enumerate() {
        let sizes: String = s.y_mm.iter().map(|v| format!("{v:6.2}")).collect();
        let u: String = s.u.iter().map(|v| format!("{v:7.3} ")).collect();
        println!(
            "{t:4} |{sizes}      | {u}| {:9.2e} | {:10.3e} {:10.3e} | {:7.3}",
            s.theta_error, s.mpc_loss, s.estimation_loss, s.time_ms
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
