//! Receding-horizon MPC (paper eqs. 5–6, SPEC §1): at time t minimise J over the plan
//! u_{t..t+N−1} subject to the box and rate limits of [`PlanBounds`], apply only the first input,
//! and warm-start the next solve with the plan shifted by one (last input repeated).
//!
//! This file formulates the problem (the plan's loss J(v) and its gradient through the simulator,
//! the feasible set, the hard output constraints); the loops are `optim`'s. Three solvers:
//! - `ProjectedAdam`, exactly the paper: Adam on a free plan z; the objective is evaluated on the
//!   sequentially clamped plan v = P(z), and the gradient flows back through P
//!   ([`crate::optim::first_order`], composite mode).
//! - `AdamBacktracking`, the paper's fluid variant: the Adam step, projected, with Armijo
//!   backtracking, so every iterate is feasible and the loss never rises
//!   ([`crate::optim::backtracking`]).
//! - `ProjectedQuasiNewton`: sequential quadratic programming with a BFGS model over the exact
//!   polytope (box ∩ rate) ([`crate::optim::sqp`]), the "principled constrained solver" the paper
//!   names as future work.
//!
//! Constraints g ≤ 0 beyond the input box and rate limits (hard output bounds, linear constraints
//! on outputs and inputs, constraint callbacks: the objective's constraint list, paper eq. 5e)
//! wrap the chosen solver in [`crate::optim::augmented_lagrangian`], except that the SQP holds
//! the input-only linear constraints (linear in the plan) exactly as rows of its polytope; the
//! solve reports the largest violation left at the returned plan.

use std::time::Instant;

use crate::control::excitation::{
    evaluate_excitation, ExcitationInput, ExcitationSpec, SecondOrder,
};
use crate::control::objective::{Evaluation, Objective};
use crate::control::SolveInfo;
use crate::core::alloc::{checked_size, try_zeros};
use crate::core::checkpoint::MemoryBudget;
use crate::core::plant::{Dims, Plant, Progress};
use crate::core::rollout::{rollout, rollout_vjp};
use crate::core::snapshot::{
    malformed, open, plant_fingerprint, Fingerprint, SnapshotKind, Writer,
};
use crate::error::{check_vector, Error, Result};
use crate::optim::adam::{Adam, AdamParameters};
use crate::optim::augmented_lagrangian::{
    augmented_lagrangian, AugmentedLagrangianOptions, Constrained,
};
use crate::optim::backtracking::{
    adam_backtracking, adam_backtracking_continued, BacktrackingOptions,
};
use crate::optim::dense::all_finite;
use crate::optim::first_order::{
    projected_adam_continued, projected_first_order, FirstOrderOptions, ProjectionMode, StepRule,
};
use crate::optim::line_search::Armijo;
use crate::optim::problem::{
    validate_time_limit, Deadline, Problem as OptimProblem, Projection, Solution,
};
use crate::optim::projection::{Clamp, PlanBounds};
use crate::optim::sqp::{euclidean_projection, quasi_newton, QuasiNewtonOptions};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MpcSolver {
    ProjectedAdam,
    AdamBacktracking,
    ProjectedQuasiNewton,
}

impl MpcSolver {
    pub fn from_name(name: &str) -> Result<Self> {
        match name {
            "projected_adam" => Ok(MpcSolver::ProjectedAdam),
            "adam_backtracking" => Ok(MpcSolver::AdamBacktracking),
            "projected_quasi_newton" => Ok(MpcSolver::ProjectedQuasiNewton),
            other => Err(Error::InvalidArgument(format!(
                "unknown MPC solver \"{other}\" (known: projected_adam, adam_backtracking, \
                 projected_quasi_newton)"
            ))),
        }
    }
}

/// Controller settings. Defaults are the paper's accelerator experiment.
#[derive(Debug, Clone, PartialEq)]
pub struct MpcOptions {
    /// N, the number of planned stages (≥ 1).
    pub horizon: usize,
    pub solver: MpcSolver,
    pub max_iterations: usize,
    /// Adam's step size (per input, unless overridden by `Mpc::set_learning_rates`); for the
    /// quasi-Newton solver the first model is B = I / learning_rate, i.e. the first step is a
    /// gradient step of that size.
    pub learning_rate: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub epsilon: f64,
    /// Stop when the step (Adam) or the quasi-Newton direction is below this, relative to 1 + ‖u‖∞.
    pub tolerance: f64,
    /// Armijo's sufficient-decrease constant c in J(v + αd) ≤ J(v) + c α gᵀd.
    pub armijo_c: f64,
    /// Step shrink factor of the backtracking line search.
    pub backtrack_factor: f64,
    pub max_backtracks: usize,
    /// Start from the previous plan shifted by one (the paper); otherwise from u_prev repeated.
    pub warm_start: bool,
    /// The Adam solvers only, with `warm_start`: carry Adam's moments from one solve into the
    /// next (shifted with the plan), so that the controller continues one Adam run across cycles
    /// instead of restarting it each solve (the paper restarts). A restarted Adam's first step
    /// is ±rate in every input whatever the gradient's size, so the plan jumps when a small
    /// gradient component changes sign; a continued one's step is a continuous function of the
    /// state planned from.
    pub warm_start_moments: bool,
    /// States the gradient of a dynamic plant's rollout may hold at once.
    pub memory_budget: MemoryBudget,
    /// Constraints (hard output bounds, linear constraints, constraint callbacks): the largest
    /// violation accepted, in each constraint's units (scaled outputs for hard output bounds).
    pub constraint_tolerance: f64,
    /// Augmented-Lagrangian outer iterations (each a full run of the chosen solver).
    pub max_outer_iterations: usize,
    /// The first penalty ρ of the augmented Lagrangian (multiplied by 10 when the violation
    /// does not shrink fourfold in an outer iteration).
    pub penalty: f64,
    /// Wall-clock limit of one solve in seconds; None = no limit.
    pub time_limit_s: Option<f64>,
}

impl Default for MpcOptions {
    fn default() -> Self {
        MpcOptions {
            horizon: 5,
            solver: MpcSolver::ProjectedAdam,
            max_iterations: 50,
            learning_rate: 1e-2,
            beta1: 0.9,
            beta2: 0.999,
            epsilon: 1e-8,
            tolerance: 1e-10,
            armijo_c: 1e-4,
            backtrack_factor: 0.5,
            max_backtracks: 20,
            warm_start: true,
            warm_start_moments: false,
            memory_budget: MemoryBudget::Auto,
            constraint_tolerance: 1e-6,
            max_outer_iterations: 20,
            penalty: 10.0,
            time_limit_s: None,
        }
    }
}

/// The longest horizon a controller accepts (its buffers are horizon × nu and horizon × ny).
pub const MAX_HORIZON: usize = 1_000_000;

impl MpcOptions {
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::InvalidArgument(format!("mpc options: {m}")));
        if self.horizon == 0 {
            return bad("horizon must be ≥ 1, got 0".into());
        }
        if self.horizon > MAX_HORIZON {
            return bad(format!(
                "horizon must be ≤ {MAX_HORIZON}, got {}",
                self.horizon
            ));
        }
        if self.max_iterations == 0 {
            return bad("max_iterations must be ≥ 1".into());
        }
        if !(self.learning_rate.is_finite() && self.learning_rate > 0.0) {
            return bad(format!(
                "learning_rate must be > 0, got {}",
                self.learning_rate
            ));
        }
        if !(0.0..1.0).contains(&self.beta1) || !(0.0..1.0).contains(&self.beta2) {
            return bad(format!(
                "beta1 and beta2 must lie in [0, 1), got {} and {}",
                self.beta1, self.beta2
            ));
        }
        if !(self.epsilon.is_finite() && self.epsilon > 0.0) {
            return bad(format!("epsilon must be > 0, got {}", self.epsilon));
        }
        if !(self.tolerance.is_finite() && self.tolerance >= 0.0) {
            return bad(format!("tolerance must be ≥ 0, got {}", self.tolerance));
        }
        if !(self.armijo_c > 0.0 && self.armijo_c < 1.0) {
            return bad(format!(
                "armijo_c must lie in (0, 1), got {}",
                self.armijo_c
            ));
        }
        if !(self.backtrack_factor > 0.0 && self.backtrack_factor < 1.0) {
            return bad(format!(
                "backtrack_factor must lie in (0, 1), got {}",
                self.backtrack_factor
            ));
        }
        if !(self.constraint_tolerance.is_finite() && self.constraint_tolerance > 0.0) {
            return bad(format!(
                "constraint_tolerance must be > 0, got {}",
                self.constraint_tolerance
            ));
        }
        if self.max_outer_iterations == 0 {
            return bad("max_outer_iterations must be ≥ 1".into());
        }
        if !(self.penalty.is_finite() && self.penalty > 0.0) {
            return bad(format!("penalty must be > 0, got {}", self.penalty));
        }
        validate_time_limit("mpc options", self.time_limit_s)?;
        if self.warm_start_moments {
            if self.solver == MpcSolver::ProjectedQuasiNewton {
                return bad("warm_start_moments carries Adam's moments, and the \
                            projected_quasi_newton solver has none (use projected_adam or \
                            adam_backtracking)"
                    .into());
            }
            if !self.warm_start {
                return bad(
                    "warm_start_moments needs warm_start (the moments follow the \
                            shifted plan)"
                        .into(),
                );
            }
        }
        if let MemoryBudget::States(k) = self.memory_budget {
            if k < 3 {
                return bad(format!("memory budget of {k} states is below 3"));
            }
        }
        Ok(())
    }
}

/// The result of one receding-horizon solve.
#[derive(Debug, Clone, PartialEq)]
pub struct MpcSolution {
    /// u_t = u*_{t|t}, the input to apply now (nu values).
    pub u_apply: Vec<f64>,
    pub info: SolveInfo,
}

/// A receding-horizon controller over its own copy of the plant.
pub struct Mpc {
    plant: Box<dyn Plant>,
    dims: Dims,
    options: MpcOptions,
    objective: Objective,
    bounds: PlanBounds,
    learning_rates: Vec<f64>,
    plan: Vec<f64>,
    has_plan: bool,
    loss_history: Vec<f64>,
    loss_evaluations: usize,
    gradient_evaluations: usize,
    // Scratch for the objective's gradients.
    y_bar: Vec<f64>,
    u_bar: Vec<f64>,
    /// Hard-constraint values g at the last evaluated plan.
    constraint_values: Vec<f64>,
    /// How the excitation term gets its second-order part from this plant (None: not yet asked).
    excitation_second_order: Option<SecondOrder>,
    /// Told k / max_iterations after the k-th gradient evaluation of a solve ([`Mpc::set_progress`]).
    progress: Option<Progress>,
    /// With `warm_start_moments`: Adam's moments where the last solve ended, over its plan
    /// (None before the first solve, after `reset` and `set_plan`).
    moments: Option<Adam>,
    /// The last and the lowest-loss evaluation of the solve in progress: the returned plan is
    /// one of them whenever the solver evaluated it (a re-evaluated last step, or the best
    /// iterate at a time limit).
    last_evaluated: Option<Evaluated>,
    best_evaluated: Option<Evaluated>,
    /// The model's outputs over the horizon at the plan the last solve returned, from the
    /// solve's own evaluation of that plan (None when it returned a plan it did not evaluate).
    predicted_outputs: Option<Vec<f64>>,
}

/// One evaluation of the objective: the plan, the outputs its rollout predicted, the loss.
#[derive(Debug, Clone)]
struct Evaluated {
    plan: Vec<f64>,
    outputs: Vec<f64>,
    loss: f64,
}

fn same_bits(a: &[f64], b: &[f64]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}

/// The fixed data of one solve: where the plan starts from.
struct Origin<'a> {
    x_hat: &'a [f64],
    theta_hat: &'a [f64],
    u_prev: &'a [f64],
}

impl Mpc {
    pub fn new(plant: Box<dyn Plant>, options: MpcOptions, objective: Objective) -> Result<Mpc> {
        options.validate()?;
        let dims = plant.dims();
        if objective.ny() != dims.ny || objective.nu() != dims.nu {
            return Err(Error::InvalidArgument(format!(
                "mpc: objective was built for ny = {}, nu = {}, the plant has ny = {}, nu = {}",
                objective.ny(),
                objective.nu(),
                dims.ny,
                dims.nu
            )));
        }
        objective.check_horizon(options.horizon)?;
        // The SQP holds input-only linear constraints exactly, as rows of its polytope; the
        // other solvers' feasible set is the sequential clamp, so they leave them to the
        // augmented Lagrangian.
        let mut objective = objective;
        objective
            .set_input_constraints_in_polytope(options.solver == MpcSolver::ProjectedQuasiNewton);
        let plan_len = checked_size("mpc: plan (horizon × nu)", options.horizon, dims.nu)?;
        let outputs_len = checked_size("mpc: outputs (horizon × ny)", options.horizon, dims.ny)?;
        Ok(Mpc {
            learning_rates: vec![options.learning_rate; dims.nu],
            bounds: PlanBounds::unbounded(dims.nu),
            plan: try_zeros("mpc: plan (horizon × nu)", plan_len)?,
            has_plan: false,
            loss_history: Vec::new(),
            loss_evaluations: 0,
            gradient_evaluations: 0,
            y_bar: try_zeros("mpc: outputs (horizon × ny)", outputs_len)?,
            u_bar: try_zeros("mpc: plan (horizon × nu)", plan_len)?,
            constraint_values: Vec::new(),
            excitation_second_order: None,
            progress: None,
            moments: None,
            last_evaluated: None,
            best_evaluated: None,
            predicted_outputs: None,
            plant,
            dims,
            options,
            objective,
        })
    }

    pub fn dims(&self) -> Dims {
        self.dims
    }

    /// The objective, for run-time changes of set points, bounds and weights (SPEC: operators
    /// move them while the loop runs); the warm start and every other setting survive.
    pub fn objective_mut(&mut self) -> &mut Objective {
        &mut self.objective
    }

    pub fn horizon(&self) -> usize {
        self.options.horizon
    }

    pub fn options(&self) -> &MpcOptions {
        &self.options
    }

    /// Box limits u_min ≤ u ≤ u_max and rate limit |Δu| ≤ du_max, each nu values (±∞ = none).
    pub fn set_bounds(&mut self, u_min: &[f64], u_max: &[f64], du_max: &[f64]) -> Result<()> {
        let nu = self.dims.nu;
        for (name, v) in [("u_min", u_min), ("u_max", u_max), ("du_max", du_max)] {
            if v.len() != nu {
                return Err(Error::LengthMismatch(format!(
                    "bounds: {name} has {} values, expected nu = {nu}",
                    v.len()
                )));
            }
        }
        self.bounds = PlanBounds::new(u_min, u_max, du_max)?;
        Ok(())
    }

    pub fn bounds(&self) -> &PlanBounds {
        &self.bounds
    }

    /// One learning rate per input (the swimmer's pitch and heave coefficients need different ones).
    pub fn set_learning_rates(&mut self, rates: &[f64]) -> Result<()> {
        check_vector("learning rates", rates, self.dims.nu)?;
        if let Some(j) = rates.iter().position(|r| *r <= 0.0) {
            return Err(Error::InvalidArgument(format!(
                "learning rate of input {j} must be > 0, got {}",
                rates[j]
            )));
        }
        self.learning_rates = rates.to_vec();
        Ok(())
    }

    /// The plan of the last solve (N × nu, feasible).
    pub fn plan(&self) -> &[f64] {
        &self.plan
    }

    /// The loss at every iteration of the last solve.
    pub fn loss_history(&self) -> &[f64] {
        &self.loss_history
    }

    /// The model's outputs y_{t|t}..y_{t+N−1|t} (N × ny, row-major) at the plan the last solve
    /// returned, from (x̂, θ̂) of that solve: the solve's own rollout of that plan, so the same
    /// bits as rolling it out again, at no cost. None before the first solve, after a failed
    /// one, after `set_plan`/`reset`/`restore`, and when the solver returned a plan it had not
    /// evaluated (then roll it out: `core::rollout::rollout`).
    pub fn predicted_outputs(&self) -> Option<&[f64]> {
        self.predicted_outputs.as_deref()
    }

    /// Forgets the warm start (and the carried Adam moments).
    pub fn reset(&mut self) {
        self.has_plan = false;
        self.moments = None;
        self.predicted_outputs = None;
    }

    /// Replaces the warm-start plan (N × nu), e.g. to seed the first solve. Carried Adam moments
    /// belong to the plan they were gathered on and are dropped.
    pub fn set_plan(&mut self, plan: &[f64]) -> Result<()> {
        check_vector("plan", plan, self.plan.len())?;
        self.plan.copy_from_slice(plan);
        self.has_plan = true;
        self.moments = None;
        self.predicted_outputs = None;
        Ok(())
    }

    /// With `warm_start_moments`: Adam's (m, v, steps taken) where the last solve ended, over
    /// the plan (N × nu each); None before the first solve.
    pub fn moments(&self) -> Option<(&[f64], &[f64], u64)> {
        self.moments.as_ref().map(Adam::state)
    }

    /// The objective and its gradient at plan `v` (paper: roll the horizon out, evaluate J,
    /// differentiate through the simulator).
    /// Installs (or removes) a progress/cancel callback for long solves (a swimmer plan's
    /// gradient is minutes): after the k-th gradient evaluation of a solve it is told
    /// k / max_iterations, capped at 1 (one gradient per iteration for the first-order solvers,
    /// about one for the line-search ones; an augmented-Lagrangian solve's outer iterations keep
    /// counting). Returning `false` ends the solve with [`Error::Cancelled`].
    pub fn set_progress(&mut self, progress: Option<Progress>) {
        self.progress = progress;
    }

    fn report_progress(&self) -> Result<()> {
        let Some(progress) = &self.progress else {
            return Ok(());
        };
        let fraction =
            (self.gradient_evaluations as f64 / self.options.max_iterations as f64).min(1.0);
        if progress(fraction) {
            Ok(())
        } else {
            Err(Error::Cancelled(format!(
                "mpc solve: cancelled by the progress callback after {} gradient evaluations",
                self.gradient_evaluations
            )))
        }
    }

    pub fn loss_and_gradient(
        &mut self,
        x_hat: &[f64],
        theta_hat: &[f64],
        u_prev: &[f64],
        v: &[f64],
        gradient: &mut [f64],
    ) -> Result<f64> {
        let problem = Origin {
            x_hat,
            theta_hat,
            u_prev,
        };
        self.evaluate(&problem, v, Some(gradient))
    }

    fn evaluate(&mut self, p: &Origin, v: &[f64], gradient: Option<&mut [f64]>) -> Result<f64> {
        let trajectory = rollout(self.plant.as_mut(), p.x_hat, v, p.theta_hat)?;
        self.loss_evaluations += 1;
        let evaluation = self.objective.evaluate(
            &trajectory.y,
            v,
            p.u_prev,
            &mut self.y_bar,
            &mut self.u_bar,
        )?;
        let mut evaluation = evaluation;
        let excitation_u_bar = self.add_excitation(p, v, &mut evaluation, gradient.is_some())?;
        self.constraint_values = evaluation.constraint_values;
        let evaluated = Evaluated {
            plan: v.to_vec(),
            outputs: trajectory.y,
            loss: evaluation.loss,
        };
        let best = self
            .best_evaluated
            .as_ref()
            .map_or(f64::INFINITY, |b| b.loss);
        if evaluated.loss < best {
            self.best_evaluated = Some(evaluated.clone());
        }
        self.last_evaluated = Some(evaluated);
        if let Some(gradient) = gradient {
            if evaluation.loss.is_finite() && all_finite(&self.y_bar) {
                let g = rollout_vjp(
                    self.plant.as_mut(),
                    p.x_hat,
                    v,
                    p.theta_hat,
                    &self.y_bar,
                    None,
                    self.options.memory_budget,
                )?;
                self.gradient_evaluations += 1;
                self.report_progress()?;
                for ((gi, a), b) in gradient.iter_mut().zip(&g.u_bar).zip(&self.u_bar) {
                    *gi = a + b;
                }
                if let Some(e) = excitation_u_bar {
                    for (gi, b) in gradient.iter_mut().zip(&e) {
                        *gi += b;
                    }
                }
            } else {
                gradient.fill(f64::NAN);
            }
        }
        Ok(evaluation.loss)
    }

    /// Adds the objective's excitation terms (which need the plant and θ̂) to `evaluation`;
    /// returns their plan gradient when asked for. Terms of weight 0 cost nothing.
    fn add_excitation(
        &mut self,
        p: &Origin,
        v: &[f64],
        evaluation: &mut Evaluation,
        gradient: bool,
    ) -> Result<Option<Vec<f64>>> {
        let terms = self.objective.excitation_terms();
        let mut u_bar: Option<Vec<f64>> = None;
        for (j, weight, spec) in terms.iter().filter(|t| t.1 > 0.0) {
            let e = self.excitation(p, v, spec, *weight, gradient)?;
            evaluation.terms[*j] = e.loss;
            evaluation.loss += e.loss;
            if gradient {
                let acc = u_bar.get_or_insert_with(|| vec![0.0; v.len()]);
                for (a, b) in acc.iter_mut().zip(&e.u_bar) {
                    *a += b;
                }
            }
        }
        Ok(u_bar)
    }

    fn excitation(
        &mut self,
        p: &Origin,
        v: &[f64],
        spec: &ExcitationSpec,
        weight: f64,
        gradient: bool,
    ) -> Result<crate::control::excitation::ExcitationEvaluation> {
        let output_scale = self.objective.output_scale().to_vec();
        let input = ExcitationInput {
            x0: p.x_hat,
            plan: v,
            theta: p.theta_hat,
            output_scale: &output_scale,
            weight,
        };
        evaluate_excitation(
            self.plant.as_mut(),
            spec,
            &input,
            gradient,
            &mut self.excitation_second_order,
        )
    }

    /// The information ε I + Σ_k J_kᵀ R J_k of plan `v` (N × nu) from (x̂, θ̂) as the first
    /// excitation term of the objective sees it (None when the objective has none): what the
    /// plan would teach the estimator about θ.
    pub fn plan_information(
        &mut self,
        x_hat: &[f64],
        theta_hat: &[f64],
        v: &[f64],
    ) -> Result<Option<nalgebra::DMatrix<f64>>> {
        check_vector("plan information: x_hat", x_hat, self.dims.nx)?;
        check_vector("plan information: theta_hat", theta_hat, self.dims.ntheta)?;
        check_vector("plan information: plan", v, self.plan.len())?;
        let Some((_, _, spec)) = self.objective.excitation_terms().into_iter().next() else {
            return Ok(None);
        };
        let origin = Origin {
            x_hat,
            theta_hat,
            u_prev: &[],
        };
        Ok(Some(
            self.excitation(&origin, v, &spec, 1.0, false)?.information,
        ))
    }

    /// One receding-horizon solve at (x̂_t, θ̂_t) given the last applied input u_{t−1}.
    /// `x_hat` is empty for a static plant.
    pub fn solve(
        &mut self,
        x_hat: &[f64],
        theta_hat: &[f64],
        u_prev: &[f64],
    ) -> Result<MpcSolution> {
        let start = Instant::now();
        let deadline = Deadline::after(start, self.options.time_limit_s);
        let Dims { nx, nu, ntheta, .. } = self.dims;
        check_vector("mpc solve: x_hat", x_hat, nx)?;
        check_vector("mpc solve: theta_hat", theta_hat, ntheta)?;
        check_vector("mpc solve: u_prev", u_prev, nu)?;
        self.bounds.check_reachable(u_prev)?;
        let n = self.options.horizon;
        let mut initial = vec![0.0; n * nu];
        let warm = self.options.warm_start && self.has_plan;
        if warm {
            // Receding-horizon shift; the new last stage repeats the old last one.
            initial[..(n - 1) * nu].copy_from_slice(&self.plan[nu..]);
            initial[(n - 1) * nu..].copy_from_slice(&self.plan[(n - 1) * nu..]);
        } else {
            for stage in initial.chunks_mut(nu) {
                stage.copy_from_slice(u_prev);
            }
        }
        // The moments this solve continues (shifted like the plan), or None: Adam starts afresh.
        let mut moments = match (&self.moments, self.options.warm_start_moments) {
            (Some(carried), true) if warm => {
                let mut carried = carried.clone();
                carried.shift(nu);
                Some(carried)
            }
            (_, true) => Some(Adam::new(n * nu, self.adam_parameters())),
            (_, false) => None,
        };
        self.loss_history.clear();
        self.loss_evaluations = 0;
        self.gradient_evaluations = 0;
        self.last_evaluated = None;
        self.best_evaluated = None;
        self.predicted_outputs = None;
        let problem = Origin {
            x_hat,
            theta_hat,
            u_prev,
        };
        let solution = {
            let mut plan_loss = PlanLoss {
                mpc: self,
                problem: &problem,
            };
            if plan_loss.mpc.objective.has_hard_constraints() {
                let options = AugmentedLagrangianOptions {
                    max_outer_iterations: plan_loss.mpc.options.max_outer_iterations,
                    penalty: plan_loss.mpc.options.penalty,
                    constraint_tolerance: plan_loss.mpc.options.constraint_tolerance,
                    deadline,
                };
                augmented_lagrangian(&mut plan_loss, initial, &options, |p, x| {
                    run_solver(p, x, deadline, moments.as_mut())
                })?
            } else {
                run_solver(&mut plan_loss, initial, deadline, moments.as_mut())?
            }
        };
        // Only a solve that returns carries its moments on (a failed one leaves the last ones).
        if moments.is_some() {
            self.moments = moments;
        }
        let constrained = self.objective.has_hard_constraints();
        self.loss_history = solution.history;
        self.plan = solution.x;
        self.has_plan = true;
        // The violation at the returned plan itself (the last evaluation may have been a trial):
        // the augmented Lagrangian's constraints, and the input-only linear constraints the
        // polytope holds (b − a·v, in the same units as their g).
        let mut max_constraint_violation = if constrained {
            let plan = std::mem::take(&mut self.plan);
            let evaluated = self.evaluate(&problem, &plan, None);
            self.plan = plan;
            evaluated?;
            self.constraint_values.iter().fold(0.0f64, |m, g| m.max(*g))
        } else {
            0.0
        };
        for row in self.objective.input_constraint_rows(n) {
            max_constraint_violation = max_constraint_violation.max(-row.slack(&self.plan));
        }
        self.predicted_outputs = [self.last_evaluated.take(), self.best_evaluated.take()]
            .into_iter()
            .flatten()
            .find(|e| same_bits(&e.plan, &self.plan))
            .map(|e| e.outputs);
        Ok(MpcSolution {
            u_apply: self.plan[..nu].to_vec(),
            info: SolveInfo {
                status: solution.termination.into(),
                iterations: solution.iterations,
                loss_evaluations: self.loss_evaluations,
                gradient_evaluations: self.gradient_evaluations,
                final_loss: solution.loss,
                optimality: solution.optimality,
                solve_time_s: start.elapsed().as_secs_f64(),
                max_constraint_violation,
            },
        })
    }

    fn rates_over_plan(&self) -> Vec<f64> {
        (0..self.options.horizon)
            .flat_map(|_| self.learning_rates.iter().copied())
            .collect()
    }

    fn adam_parameters(&self) -> AdamParameters {
        AdamParameters {
            beta1: self.options.beta1,
            beta2: self.options.beta2,
            epsilon: self.options.epsilon,
        }
    }

    fn armijo(&self) -> Armijo {
        Armijo {
            c: self.options.armijo_c,
            shrink: self.options.backtrack_factor,
            max_backtracks: self.options.max_backtracks,
        }
    }
}

/// The MPC problem as `optim` sees it: J(v) over the plan v of one solve (paper: roll the horizon
/// out, evaluate J, differentiate through the simulator), with the hard output constraints.
struct PlanLoss<'a, 'p> {
    mpc: &'a mut Mpc,
    problem: &'a Origin<'p>,
}

impl OptimProblem for PlanLoss<'_, '_> {
    fn loss(&mut self, v: &[f64]) -> Result<f64> {
        self.mpc.evaluate(self.problem, v, None)
    }

    fn loss_and_gradient(&mut self, v: &[f64], gradient: &mut [f64]) -> Result<f64> {
        self.mpc.evaluate(self.problem, v, Some(gradient))
    }
}

impl Constrained for PlanLoss<'_, '_> {
    fn constraint_count(&self) -> usize {
        self.mpc
            .objective
            .constraint_count(self.mpc.options.horizon)
    }

    fn set_augmented_lagrangian(&mut self, multipliers: &[f64], penalty: f64) {
        self.mpc
            .objective
            .set_augmented_lagrangian(multipliers, penalty);
    }

    fn constraint_values(&mut self, v: &[f64]) -> Result<Vec<f64>> {
        self.mpc.evaluate(self.problem, v, None)?;
        Ok(self.mpc.constraint_values.clone())
    }
}

/// The paper's projection of a plan (the sequential clamp of [`PlanBounds`]) as `optim` sees it.
struct PlanProjection<'a> {
    bounds: PlanBounds,
    u_prev: &'a [f64],
    active: Vec<Clamp>,
}

impl Projection for PlanProjection<'_> {
    fn project(&mut self, z: &[f64], v: &mut [f64]) {
        self.bounds
            .sequential_clamp(z, self.u_prev, v, &mut self.active);
    }

    fn project_vjp(&self, v_bar: &[f64], z_bar: &mut [f64]) {
        self.bounds.sequential_clamp_vjp(&self.active, v_bar, z_bar);
    }
}

/// Runs the configured solver from `initial` (any plan; each solver makes it feasible first),
/// an Adam solver from `moments` when given (and leaving its last moments there).
fn run_solver(
    p: &mut PlanLoss,
    initial: Vec<f64>,
    deadline: Deadline,
    moments: Option<&mut Adam>,
) -> Result<Solution> {
    let mpc = &*p.mpc;
    let rates = mpc.rates_over_plan();
    let options = &mpc.options;
    let mut projection = PlanProjection {
        bounds: mpc.bounds.clone(),
        u_prev: p.problem.u_prev,
        active: vec![Clamp::Free; initial.len()],
    };
    match options.solver {
        // The paper's solver (§VI-D): Adam on a free plan, J evaluated on its projection.
        MpcSolver::ProjectedAdam => {
            let options = FirstOrderOptions {
                step: StepRule::Adam(mpc.adam_parameters()),
                mode: ProjectionMode::Composite,
                rates,
                max_iterations: options.max_iterations,
                tolerance: options.tolerance,
                deadline,
            };
            match moments {
                Some(moments) => {
                    projected_adam_continued(p, &mut projection, initial, &options, moments)
                }
                None => projected_first_order(p, &mut projection, initial, &options),
            }
        }
        MpcSolver::AdamBacktracking => {
            let options = BacktrackingOptions {
                adam: mpc.adam_parameters(),
                rates,
                max_iterations: options.max_iterations,
                tolerance: options.tolerance,
                armijo: mpc.armijo(),
                deadline,
            };
            match moments {
                Some(moments) => {
                    adam_backtracking_continued(p, &mut projection, &initial, &options, moments)
                }
                None => adam_backtracking(p, &mut projection, &initial, &options),
            }
        }
        MpcSolver::ProjectedQuasiNewton => {
            let mut constraints = projection
                .bounds
                .constraints(options.horizon, p.problem.u_prev);
            constraints.extend(mpc.objective.input_constraint_rows(options.horizon));
            let options = QuasiNewtonOptions {
                rates,
                max_iterations: options.max_iterations,
                tolerance: options.tolerance,
                armijo: mpc.armijo(),
                deadline,
            };
            // The Euclidean projection onto the polytope, started from the sequential clamp
            // (feasible for the box and rate limits; with input-only linear rows it may not be,
            // and the projection runs the dual method, which needs no feasible start and
            // reports an empty polytope).
            let mut clamped = vec![0.0; initial.len()];
            projection.project(&initial, &mut clamped);
            let start = euclidean_projection(&initial, clamped, &constraints).map_err(|e| {
                e.context(
                    "mpc solve: the input bounds, rate limits and input-only linear constraints",
                )
            })?;
            quasi_newton(p, &constraints, start, &options)
        }
    }
}

/// Save and restore (see [`crate::core::snapshot`]). Saved: the warm-start plan, whether there is
/// one, the plan bounds, the learning rates, the loss history, the objective's run-time values
/// (weights, references, bounds, augmented-Lagrangian state) and, with `warm_start_moments`,
/// Adam's carried moments. The plant holds no state between calls that changes a result (its
/// caches only change the cost, ARCHITECTURE.md), and otherwise the solvers start afresh each
/// solve, so this is everything the next solve reads.
impl Mpc {
    fn snapshot_fingerprints(&self) -> (u64, u64) {
        let mut setup = Fingerprint::new();
        setup.str(&format!("{:?}", self.options));
        self.objective.fingerprint(&mut setup);
        (plant_fingerprint(self.plant.as_ref()), setup.finish())
    }

    /// The controller's run-time state as a versioned, checksummed blob.
    pub fn save(&self) -> Vec<u8> {
        let mut w = Writer::new();
        w.f64s(&self.learning_rates);
        w.f64s(&self.bounds.u_min);
        w.f64s(&self.bounds.u_max);
        w.f64s(&self.bounds.du_max);
        w.f64s(&self.plan);
        w.bool(self.has_plan);
        w.f64s(&self.loss_history);
        self.objective.save_state(&mut w);
        w.bool(self.moments.is_some());
        if let Some(moments) = &self.moments {
            let (m, v, t) = moments.state();
            w.u64(t);
            w.f64s(m);
            w.f64s(v);
        }
        let (plant, setup) = self.snapshot_fingerprints();
        w.seal(SnapshotKind::Mpc, plant, setup)
    }

    /// Replaces the run-time state with a blob from [`Mpc::save`] of a controller built from the
    /// same plant, options and objective. A truncated, corrupted or foreign blob is an error and
    /// changes nothing.
    pub fn restore(&mut self, blob: &[u8]) -> Result<()> {
        let (plant, setup) = self.snapshot_fingerprints();
        let mut r = open(blob, SnapshotKind::Mpc, plant, setup)?;
        let nu = self.dims.nu;
        let learning_rates = r.f64s_of("mpc: learning rates", nu)?;
        if learning_rates.iter().any(|x| !(x.is_finite() && *x > 0.0)) {
            return Err(malformed(
                "mpc: a learning rate is not finite and > 0".into(),
            ));
        }
        let u_min = r.f64s_of("mpc: u_min", nu)?;
        let u_max = r.f64s_of("mpc: u_max", nu)?;
        let du_max = r.f64s_of("mpc: du_max", nu)?;
        let bounds = PlanBounds::new(&u_min, &u_max, &du_max)
            .map_err(|e| malformed(format!("mpc: bounds: {e}")))?;
        let plan = r.f64s_of("mpc: plan", self.plan.len())?;
        if plan.iter().any(|x| !x.is_finite()) {
            return Err(malformed("mpc: the plan holds a non-finite value".into()));
        }
        let has_plan = r.bool("mpc: has_plan")?;
        let loss_history = r.f64s("mpc: loss history")?;
        let objective = self.objective.read_state(&mut r)?;
        let moments = if r.bool("mpc: has moments")? {
            let t = r.u64("mpc: Adam steps")?;
            let m = r.f64s_of("mpc: Adam first moments", self.plan.len())?;
            let v = r.f64s_of("mpc: Adam second moments", self.plan.len())?;
            let adam = Adam::from_state(self.adam_parameters(), m, v, t)
                .map_err(|e| malformed(format!("mpc: Adam moments: {e}")))?;
            Some(adam)
        } else {
            None
        };
        r.finish()?;
        self.learning_rates = learning_rates;
        self.bounds = bounds;
        self.plan = plan;
        self.has_plan = has_plan;
        self.loss_history = loss_history;
        self.objective.apply_state(objective);
        self.moments = moments;
        self.predicted_outputs = None;
        Ok(())
    }

    /// Whether the next solve starts from a plan (a solve's, `set_plan`'s or a restored one).
    pub fn has_plan(&self) -> bool {
        self.has_plan
    }
}
