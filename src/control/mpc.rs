//! Receding-horizon MPC (paper eqs. 5–6, SPEC §1): at time t minimise J over the plan
//! u_{t..t+N−1} subject to the box and rate limits of [`PlanBounds`], apply only the first input,
//! and warm-start the next solve with the plan shifted by one (last input repeated).
//!
//! Three solvers:
//! - `ProjectedAdam`, exactly the paper: Adam on a free plan z; the objective is evaluated on the
//!   sequentially clamped plan v = P(z), and the gradient flows back through P.
//! - `AdamBacktracking`, the paper's fluid variant: the Adam step, projected, with Armijo
//!   backtracking, so every iterate is feasible and the loss never rises.
//! - `ProjectedQuasiNewton`: sequential quadratic programming with a BFGS model. Each
//!   direction solves min gᵀd + ½dᵀBd over the exact polytope (box ∩ rate) with the active-set
//!   QP, then an Armijo line search along the segment, which stays feasible by convexity. This is
//!   the "principled constrained solver" the paper names as future work: feasible iterates,
//!   superlinear convergence, a KKT-based stopping test. The model is kept as the inverse
//!   Hessian (BFGS inverse update), which is what the range-space QP needs.

use std::time::Instant;

use nalgebra::{DMatrix, DVector};

use crate::control::objective::Objective;
use crate::control::{SolveInfo, SolveStatus};
use crate::core::alloc::{checked_size, try_zeros};
use crate::core::checkpoint::MemoryBudget;
use crate::core::plant::{Dims, Plant};
use crate::core::rollout::{rollout, rollout_vjp};
use crate::error::{check_vector, Error, Result};
use crate::optim::adam::{Adam, AdamParameters};
use crate::optim::dense::{all_finite, dot, norm_inf};
use crate::optim::projection::{Clamp, PlanBounds};
use crate::optim::qp::{solve_qp, Constraint};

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
    /// States the gradient of a dynamic plant's rollout may hold at once.
    pub memory_budget: MemoryBudget,
    /// Hard output constraints (`hard_upper`/`hard_lower` terms): the largest violation accepted,
    /// in the objective's scaled output units.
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
}

/// The fixed data of one solve: where the plan starts from.
struct Problem<'a> {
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
            plant,
            dims,
            options,
            objective,
        })
    }

    pub fn dims(&self) -> Dims {
        self.dims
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

    /// Forgets the warm start.
    pub fn reset(&mut self) {
        self.has_plan = false;
    }

    /// Replaces the warm-start plan (N × nu), e.g. to seed the first solve.
    pub fn set_plan(&mut self, plan: &[f64]) -> Result<()> {
        check_vector("plan", plan, self.plan.len())?;
        self.plan.copy_from_slice(plan);
        self.has_plan = true;
        Ok(())
    }

    /// The objective and its gradient at plan `v` (paper: roll the horizon out, evaluate J,
    /// differentiate through the simulator).
    pub fn loss_and_gradient(
        &mut self,
        x_hat: &[f64],
        theta_hat: &[f64],
        u_prev: &[f64],
        v: &[f64],
        gradient: &mut [f64],
    ) -> Result<f64> {
        let problem = Problem {
            x_hat,
            theta_hat,
            u_prev,
        };
        self.evaluate(&problem, v, Some(gradient))
    }

    fn evaluate(&mut self, p: &Problem, v: &[f64], gradient: Option<&mut [f64]>) -> Result<f64> {
        let trajectory = rollout(self.plant.as_mut(), p.x_hat, v, p.theta_hat)?;
        self.loss_evaluations += 1;
        let evaluation = self.objective.evaluate(
            &trajectory.y,
            v,
            p.u_prev,
            &mut self.y_bar,
            &mut self.u_bar,
        )?;
        self.constraint_values = evaluation.constraint_values;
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
                for ((gi, a), b) in gradient.iter_mut().zip(&g.u_bar).zip(&self.u_bar) {
                    *gi = a + b;
                }
            } else {
                gradient.fill(f64::NAN);
            }
        }
        Ok(evaluation.loss)
    }

    /// A trial evaluation in a line search: a numerical failure of the plant (a blow-up at a wild
    /// trial plan) counts as an infinite loss, so the search just shrinks the step.
    fn trial_loss(&mut self, p: &Problem, v: &[f64]) -> Result<f64> {
        match self.evaluate(p, v, None) {
            Ok(loss) => Ok(if loss.is_finite() {
                loss
            } else {
                f64::INFINITY
            }),
            Err(Error::Numerical(_)) => Ok(f64::INFINITY),
            Err(e) => Err(e),
        }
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
        let Dims { nx, nu, ntheta, .. } = self.dims;
        check_vector("mpc solve: x_hat", x_hat, nx)?;
        check_vector("mpc solve: theta_hat", theta_hat, ntheta)?;
        check_vector("mpc solve: u_prev", u_prev, nu)?;
        self.bounds.check_reachable(u_prev)?;
        let n = self.options.horizon;
        let mut initial = vec![0.0; n * nu];
        if self.options.warm_start && self.has_plan {
            // Receding-horizon shift; the new last stage repeats the old last one.
            initial[..(n - 1) * nu].copy_from_slice(&self.plan[nu..]);
            initial[(n - 1) * nu..].copy_from_slice(&self.plan[(n - 1) * nu..]);
        } else {
            for stage in initial.chunks_mut(nu) {
                stage.copy_from_slice(u_prev);
            }
        }
        self.loss_history.clear();
        self.loss_evaluations = 0;
        self.gradient_evaluations = 0;
        let problem = Problem {
            x_hat,
            theta_hat,
            u_prev,
        };
        let (plan, status, iterations, final_loss, optimality) =
            if self.objective.has_hard_constraints() {
                self.augmented_lagrangian(&problem, initial)?
            } else {
                self.run_solver(&problem, initial)?
            };
        self.plan = plan;
        self.has_plan = true;
        Ok(MpcSolution {
            u_apply: self.plan[..nu].to_vec(),
            info: SolveInfo {
                status,
                iterations,
                loss_evaluations: self.loss_evaluations,
                gradient_evaluations: self.gradient_evaluations,
                final_loss,
                optimality,
                solve_time_s: start.elapsed().as_secs_f64(),
            },
        })
    }

    fn run_solver(&mut self, p: &Problem, initial: Vec<f64>) -> Result<SolverOutcome> {
        match self.options.solver {
            MpcSolver::ProjectedAdam => self.projected_adam(p, initial),
            MpcSolver::AdamBacktracking => self.adam_backtracking(p, initial),
            MpcSolver::ProjectedQuasiNewton => self.quasi_newton(p, initial),
        }
    }

    /// Hard output constraints g(y) ≤ 0 by the method of multipliers: each outer iteration runs the
    /// chosen solver on J + Σ (ρ/2)[max(0, g + λ/ρ)² − (λ/ρ)²] from the previous plan, then
    /// λ ← max(0, λ + ρ g), and ρ grows tenfold whenever the violation did not shrink fourfold.
    /// Box and rate limits stay exact throughout (the inner solvers keep them); the output
    /// constraints hold to `constraint_tolerance` on convergence. The optimality measure reported is
    /// the final violation.
    fn augmented_lagrangian(&mut self, p: &Problem, initial: Vec<f64>) -> Result<SolverOutcome> {
        let count = self.objective.constraint_count(self.options.horizon);
        let mut multipliers = vec![0.0; count];
        let mut penalty = self.options.penalty;
        let mut plan = initial;
        let mut iterations = 0;
        let mut previous_violation = f64::INFINITY;
        let mut outcome_status = SolveStatus::MaxIterations;
        let mut final_loss = f64::NAN;
        let mut violation = f64::INFINITY;
        for _ in 0..self.options.max_outer_iterations {
            self.objective
                .set_augmented_lagrangian(&multipliers, penalty);
            let (next, status, inner, loss, _) = self.run_solver(p, plan)?;
            plan = next;
            iterations += inner;
            final_loss = loss;
            if status == SolveStatus::NonFinite {
                outcome_status = status;
                break;
            }
            // g at the returned plan (the inner solvers end on an evaluated or projected plan).
            self.evaluate(p, &plan, None)?;
            violation = self.constraint_values.iter().fold(0.0f64, |m, g| m.max(*g));
            for (lambda, g) in multipliers.iter_mut().zip(&self.constraint_values) {
                *lambda = (*lambda + penalty * g).max(0.0);
            }
            if violation <= self.options.constraint_tolerance {
                outcome_status = if status == SolveStatus::MaxIterations {
                    SolveStatus::MaxIterations
                } else {
                    SolveStatus::Converged
                };
                if outcome_status == SolveStatus::Converged {
                    break;
                }
            }
            // ρ is capped: an infeasible horizon (the rate limit cannot reach the set in time)
            // would otherwise grow it without bound; the multipliers still push the violation down.
            if violation > 0.25 * previous_violation && penalty < 1e6 * self.options.penalty {
                penalty *= 10.0;
            }
            previous_violation = violation;
        }
        self.objective.set_augmented_lagrangian(&[], 0.0);
        // Report J itself, not the augmented terms (huge when the horizon cannot be made feasible).
        if final_loss.is_finite() {
            final_loss = self.evaluate(p, &plan, None)?;
        }
        Ok((plan, outcome_status, iterations, final_loss, violation))
    }

    fn rates_over_plan(&self) -> Vec<f64> {
        (0..self.options.horizon)
            .flat_map(|_| self.learning_rates.iter().copied())
            .collect()
    }

    fn adam(&self, len: usize) -> Adam {
        Adam::new(
            len,
            AdamParameters {
                beta1: self.options.beta1,
                beta2: self.options.beta2,
                epsilon: self.options.epsilon,
            },
        )
    }

    fn converged(&self, step: &[f64], v: &[f64]) -> bool {
        norm_inf(step) <= self.options.tolerance * (1.0 + norm_inf(v))
    }

    /// The paper's solver (§VI-D): Adam on a free plan, J evaluated on its projection.
    fn projected_adam(&mut self, p: &Problem, mut z: Vec<f64>) -> Result<SolverOutcome> {
        let len = z.len();
        let rates = self.rates_over_plan();
        let mut adam = self.adam(len);
        let mut v = vec![0.0; len];
        let mut active = vec![Clamp::Free; len];
        let (mut g_v, mut g_z, mut step) = (vec![0.0; len], vec![0.0; len], vec![0.0; len]);
        let mut status = SolveStatus::MaxIterations;
        let mut last_loss = f64::NAN;
        let mut last_finite = None;
        let mut iterations = 0;
        for _ in 0..self.options.max_iterations {
            self.bounds
                .sequential_clamp(&z, p.u_prev, &mut v, &mut active);
            let loss = self.evaluate(p, &v, Some(&mut g_v))?;
            iterations += 1;
            self.loss_history.push(loss);
            if !loss.is_finite() || !all_finite(&g_v) {
                status = SolveStatus::NonFinite;
                break;
            }
            last_loss = loss;
            last_finite = Some(z.clone());
            self.bounds.sequential_clamp_vjp(&active, &g_v, &mut g_z);
            adam.direction(&g_z, &rates, &mut step);
            for (zi, si) in z.iter_mut().zip(&step) {
                *zi += si;
            }
            if self.converged(&step, &z) {
                status = SolveStatus::Converged;
                break;
            }
        }
        if status == SolveStatus::NonFinite {
            z = last_finite.unwrap_or(z);
        }
        self.bounds
            .sequential_clamp(&z, p.u_prev, &mut v, &mut active);
        let step_size = norm_inf(&step);
        Ok((v, status, iterations, last_loss, step_size))
    }

    /// Adam directions with Armijo backtracking on the projected plan (the paper's fluid variant).
    fn adam_backtracking(&mut self, p: &Problem, initial: Vec<f64>) -> Result<SolverOutcome> {
        let len = initial.len();
        let rates = self.rates_over_plan();
        let mut adam = self.adam(len);
        let mut active = vec![Clamp::Free; len];
        let mut v = vec![0.0; len];
        self.bounds
            .sequential_clamp(&initial, p.u_prev, &mut v, &mut active);
        let mut g = vec![0.0; len];
        let mut loss = self.evaluate(p, &v, Some(&mut g))?;
        self.loss_history.push(loss);
        if !loss.is_finite() || !all_finite(&g) {
            return Ok((v, SolveStatus::NonFinite, 1, loss, f64::NAN));
        }
        let (mut step, mut trial, mut z) = (vec![0.0; len], vec![0.0; len], vec![0.0; len]);
        let mut status = SolveStatus::MaxIterations;
        let mut iterations = 1;
        let mut last_move = f64::NAN;
        while iterations < self.options.max_iterations {
            iterations += 1;
            adam.direction(&g, &rates, &mut step);
            let mut alpha = 1.0;
            let mut accepted = false;
            for _ in 0..=self.options.max_backtracks {
                for i in 0..len {
                    z[i] = v[i] + alpha * step[i];
                }
                self.bounds
                    .sequential_clamp(&z, p.u_prev, &mut trial, &mut active);
                let moved: Vec<f64> = trial.iter().zip(&v).map(|(a, b)| a - b).collect();
                let decrease = dot(&g, &moved).min(0.0);
                let trial_loss = self.trial_loss(p, &trial)?;
                if trial_loss <= loss + self.options.armijo_c * decrease && trial_loss < loss {
                    accepted = true;
                    last_move = norm_inf(&moved);
                    break;
                }
                alpha *= self.options.backtrack_factor;
            }
            if !accepted {
                status = SolveStatus::Stalled;
                break;
            }
            std::mem::swap(&mut v, &mut trial);
            loss = self.evaluate(p, &v, Some(&mut g))?;
            self.loss_history.push(loss);
            if !all_finite(&g) {
                status = SolveStatus::NonFinite;
                break;
            }
            if last_move <= self.options.tolerance * (1.0 + norm_inf(&v)) {
                status = SolveStatus::Converged;
                break;
            }
        }
        Ok((v, status, iterations, loss, last_move))
    }

    /// SQP with a BFGS Hessian model over the exact box ∩ rate polytope.
    fn quasi_newton(&mut self, p: &Problem, initial: Vec<f64>) -> Result<SolverOutcome> {
        let len = initial.len();
        let horizon = self.options.horizon;
        let constraints = self.bounds.constraints(horizon, p.u_prev);
        let mut v = self.project_exact(&initial, p.u_prev, &constraints)?;
        let mut g = vec![0.0; len];
        let mut loss = self.evaluate(p, &v, Some(&mut g))?;
        self.loss_history.push(loss);
        if !loss.is_finite() || !all_finite(&g) {
            return Ok((v, SolveStatus::NonFinite, 1, loss, f64::NAN));
        }
        let rates = self.rates_over_plan();
        // The inverse-Hessian model H ≈ ∇²J⁻¹, first diag(learning rates): a gradient step of
        // those sizes.
        let mut h = DMatrix::<f64>::from_diagonal(&DVector::from_column_slice(&rates));
        let mut first_update = true;
        let mut status = SolveStatus::MaxIterations;
        let mut iterations = 1;
        let mut optimality = f64::INFINITY;
        let mut shifted: Vec<Constraint> = constraints.clone();
        let mut working: Vec<usize> = Vec::new();
        let mut g_new = vec![0.0; len];
        while iterations <= self.options.max_iterations {
            // Constraints on the step d: a(v + d) ≥ b ⇔ a d ≥ b − a v.
            for (s, c) in shifted.iter_mut().zip(&constraints) {
                s.rhs = (c.rhs - c.dot(&v)).min(0.0);
            }
            let mut d = vec![0.0; len];
            solve_qp(&h, &g, &shifted, &mut d, &mut working)?;
            optimality = norm_inf(&d);
            if optimality <= self.options.tolerance * (1.0 + norm_inf(&v)) {
                status = SolveStatus::Converged;
                break;
            }
            if iterations == self.options.max_iterations {
                break;
            }
            iterations += 1;
            let slope = dot(&g, &d);
            let mut alpha = 1.0;
            let mut accepted = None;
            for _ in 0..=self.options.max_backtracks {
                let trial: Vec<f64> = v.iter().zip(&d).map(|(vi, di)| vi + alpha * di).collect();
                let trial_loss = self.trial_loss(p, &trial)?;
                if trial_loss <= loss + self.options.armijo_c * alpha * slope {
                    accepted = Some(trial);
                    break;
                }
                alpha *= self.options.backtrack_factor;
            }
            let Some(trial) = accepted else {
                // No decrease along a tiny direction means the loss is flat to round-off there.
                status = if optimality <= 1e-8 * (1.0 + norm_inf(&v)) {
                    SolveStatus::Converged
                } else {
                    SolveStatus::Stalled
                };
                break;
            };
            let new_loss = self.evaluate(p, &trial, Some(&mut g_new))?;
            self.loss_history.push(new_loss);
            if !new_loss.is_finite() || !all_finite(&g_new) {
                status = SolveStatus::NonFinite;
                break;
            }
            let s = DVector::from_iterator(len, trial.iter().zip(&v).map(|(a, b)| a - b));
            let y = DVector::from_iterator(len, g_new.iter().zip(&g).map(|(a, b)| a - b));
            let sy = s.dot(&y);
            if first_update && sy > 0.0 {
                // Shanno–Phua scaling: start the curvature model at the observed scale.
                h = DMatrix::identity(len, len) * (sy / y.dot(&y));
                first_update = false;
            }
            bfgs_inverse_update(&mut h, &s, &y);
            v = trial;
            std::mem::swap(&mut g, &mut g_new);
            loss = new_loss;
        }
        Ok((v, status, iterations, loss, optimality))
    }

    /// The Euclidean projection onto the feasible polytope, started from the sequential clamp
    /// (which is feasible).
    fn project_exact(
        &self,
        z: &[f64],
        u_prev: &[f64],
        constraints: &[Constraint],
    ) -> Result<Vec<f64>> {
        let len = z.len();
        let mut v = vec![0.0; len];
        let mut active = vec![Clamp::Free; len];
        self.bounds.sequential_clamp(z, u_prev, &mut v, &mut active);
        let identity = DMatrix::<f64>::identity(len, len);
        let linear: Vec<f64> = z.iter().map(|x| -x).collect();
        solve_qp(&identity, &linear, constraints, &mut v, &mut Vec::new())?;
        Ok(v)
    }
}

/// (plan, status, iterations, final loss, optimality measure)
type SolverOutcome = (Vec<f64>, SolveStatus, usize, f64, f64);

/// The BFGS update of the inverse Hessian, H⁺ = (I − ρ s yᵀ) H (I − ρ y sᵀ) + ρ s sᵀ with
/// ρ = 1/(sᵀy), skipped when the curvature sᵀy is not clearly positive (an Armijo step on a
/// non-convex loss does not guarantee it), which keeps H positive definite.
fn bfgs_inverse_update(h: &mut DMatrix<f64>, s: &DVector<f64>, y: &DVector<f64>) {
    let sy = s.dot(y);
    if sy.is_nan() || sy <= 1e-12 * s.norm() * y.norm() {
        return;
    }
    let rho = 1.0 / sy;
    let hy = &*h * y;
    let yhy = y.dot(&hy);
    // Expanded form: H − ρ (H y sᵀ + s yᵀ H) + (ρ² yᵀHy + ρ) s sᵀ (H symmetric).
    *h -= (&hy * s.transpose() + s * hy.transpose()) * rho;
    *h += s * s.transpose() * (rho * rho * yhy + rho);
}
