//! Moving-horizon state estimation (paper eq. 8). Over the last L records (u_k, y_k) of the plant,
//! find the state z at the window's start (and, fully coupled, θ) minimising
//!
//!     J(z, θ) = ‖z − x̄‖²_P + Σ_{k=t−L}^{t−1} ‖y_k − ŷ_k(z, θ)‖²_R  [+ λ ‖θ − θ̄‖²]
//!
//! by single shooting: ŷ_k are the outputs of the plant's rollout from z through the recorded
//! inputs, so ∂J/∂z is the rollout's exact VJP with respect to x0. The estimate returned is
//! x̂_{t|t} = z_t, the rollout's final state. P and R are diagonal (a 256² field needs that);
//! masked outputs of a record (a retracted screen, a dead probe) contribute nothing.
//!
//! A correlated arrival prior (a field's smoothness; [`Mhe::set_arrival_square_root`]) is given
//! by a square root S of its covariance instead of P: the window problem is then solved over the
//! whitened w with z = x̄ + S w and the arrival cost ‖w‖², which is also the preconditioning
//! the L-BFGS solve of a field state needs (see [`crate::core::prior`]).
//!
//! The arrival prior moves with the window in the standard way: when the window slides past a
//! record, the prior x̄ of the new first state is the best estimate of it available — the last
//! solve's trajectory through that record, x̄_{t−L+1} = f(ẑ_{t−L}, u_{t−L}; θ̂) — while P stays the
//! weight the user set (no covariance recursion: P is a tuning choice, as in most MHE codes).
//!
//! Solvers: Levenberg–Marquardt (Gauss–Newton with the Jacobian assembled exactly from JVPs or
//! VJPs) for small states, a matrix-free projected L-BFGS with the state's box bounds for field
//! states, both from [`crate::optim`].
//!
//! L-BFGS starts from H₀ = γ I, one scale for every unknown, so it is slow when the unknowns'
//! natural scales differ (a field in m/s next to a log-viscosity, a pose held to 1e-6 next to a
//! field free to 1). It therefore iterates in prior-scaled variables (by default; see
//! [`Mhe::set_preconditioning`]): z = x̄ + σ ⊙ v with σ_i = 1/√P_i (1 where P_i = 0), and in the
//! coupled problem θ = θ̄ + τ ⊙ v_θ with τ_j = √(h / c_j): c_j = λ + Σ R (∂ŷ/∂θ_j)² is the
//! Gauss–Newton curvature of θ_j's own direction (one JVP each) and h the scaled state's along
//! its steepest descent at the start (one rollout, VJP and JVP), so θ_j has the curvature
//! L-BFGS's γ is set by. A field's prior is scaled by its prior σ alone because a few readings
//! inform a few directions of thousands: its whitened Hessian is I plus a term of low rank, which
//! L-BFGS resolves in about that many iterations, where a P spread over decades leaves it a
//! spread spectrum. θ is not scaled to curvature 1 (τ = 1/√c_j) like the prior-dominated
//! directions: γ follows the data-dominated ones, whose curvature is h ≫ 1, and a θ at 1 would
//! hardly move in a budget of iterations. With a square root S the state part is already
//! whitened (z = x̄ + S w) and only θ is scaled. Box bounds stay boxes, and the minimiser is the
//! same: only the path to it changes.

use std::collections::VecDeque;
use std::time::Instant;

use faer::Mat;

use crate::control::{SolveInfo, SolveStatus};
use crate::core::checkpoint::MemoryBudget;
use crate::core::plant::{Dims, Plant};
pub use crate::core::prior::PriorSquareRoot;
use crate::core::rollout::{rollout, rollout_jvp, rollout_vjp, Trajectory};
use crate::core::snapshot::{
    malformed, open, plant_fingerprint, Fingerprint, SnapshotKind, Writer,
};
use crate::error::{check_len, check_vector, Error, Result};
use crate::optim::lbfgsb::{lbfgsb, LbfgsbOptions};
use crate::optim::levenberg_marquardt::{
    levenberg_marquardt, LeastSquares, LevenbergMarquardtOptions,
};
use crate::optim::problem::{validate_time_limit, BoxBounds, Deadline, Problem, Solution};

/// The largest window accepted: far beyond any real-time use, small enough that its records can
/// never exhaust memory.
pub const MAX_WINDOW: usize = 100_000;

/// How the window problem is solved.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MheSolver {
    /// Gauss–Newton with Marquardt damping: a handful of iterations for states of up to a few
    /// hundred entries (its Jacobian costs one JVP per unknown or one VJP per reading).
    LevenbergMarquardt,
    /// Matrix-free projected L-BFGS: one rollout and one VJP per iteration, for field states.
    Lbfgsb,
}

#[derive(Debug, Clone, PartialEq)]
pub struct MheOptions {
    /// L, the records in the window (≥ 1).
    pub window: usize,
    pub solver: MheSolver,
    pub max_iterations: usize,
    /// LM: relative cost decrease / step; L-BFGS: projected-gradient norm.
    pub tolerance: f64,
    /// P = arrival_weight · I until `set_arrival_prior` gives a diagonal.
    pub arrival_weight: f64,
    /// Fully coupled estimation (§III-F): θ is a decision variable of the window problem too.
    pub estimate_theta: bool,
    /// λ of the coupled problem's prior ‖θ − θ̄‖² (θ̄ = the θ passed to `estimate`).
    pub theta_weight: f64,
    /// States the gradient of a long rollout may hold at once.
    pub memory_budget: MemoryBudget,
    /// Wall-clock limit of one solve in seconds; None = no limit.
    pub time_limit_s: Option<f64>,
}

impl Default for MheOptions {
    fn default() -> Self {
        MheOptions {
            window: 10,
            solver: MheSolver::LevenbergMarquardt,
            max_iterations: 20,
            tolerance: 1e-12,
            arrival_weight: 1.0,
            estimate_theta: false,
            theta_weight: 0.0,
            memory_budget: MemoryBudget::Auto,
            time_limit_s: None,
        }
    }
}

/// One control step as the sensors saw it: the input applied and the outputs read (masked ones
/// stored as 0 and ignored).
#[derive(Debug, Clone, PartialEq)]
struct Record {
    u: Vec<f64>,
    y: Vec<f64>,
    valid: Vec<bool>,
}

/// The moving-horizon estimator.
pub struct Mhe {
    plant: Box<dyn Plant>,
    dims: Dims,
    options: MheOptions,
    records: VecDeque<Record>,
    /// x̄, the prior of the window's first state, and P's diagonal.
    prior: Vec<f64>,
    arrival_weights: Vec<f64>,
    /// R's diagonal.
    output_weights: Vec<f64>,
    /// S of a correlated arrival prior (P unused while set) and the whitened ŵ of the last solve
    /// (zero whenever the prior is set or moved, i.e. ẑ = x̄).
    square_root: Option<Box<dyn PriorSquareRoot>>,
    whitened_start: Vec<f64>,
    /// Whether L-BFGS iterates in the prior-scaled variables (see the module doc), and the
    /// curvature pairs it keeps.
    precondition: bool,
    lbfgs_memory: usize,
    state_lower: Vec<f64>,
    state_upper: Vec<f64>,
    theta_lower: Vec<f64>,
    theta_upper: Vec<f64>,
    /// ẑ, the last solve's window-start state (x̄ before any solve).
    start_estimate: Vec<f64>,
    /// x̂_{t|t} and θ̂ of the last solve.
    estimate: Vec<f64>,
    theta_estimate: Vec<f64>,
    history: Vec<f64>,
    info: Option<SolveInfo>,
}

impl Mhe {
    /// An estimator on its own copy of the plant; the prior starts as the plant's initial state.
    pub fn new(mut plant: Box<dyn Plant>, options: MheOptions) -> Result<Mhe> {
        let dims = plant.dims();
        if dims.nx == 0 {
            return Err(Error::InvalidArgument(format!(
                "MHE: the {} plant is static (nx = 0): it has no state to estimate",
                plant.kind()
            )));
        }
        check_options(&options, dims)?;
        let prior = plant.initial_state()?;
        let arrival_weights = vec![options.arrival_weight; dims.nx];
        Ok(Mhe {
            dims,
            records: VecDeque::new(),
            start_estimate: prior.clone(),
            estimate: prior.clone(),
            prior,
            arrival_weights,
            output_weights: vec![1.0; dims.ny],
            square_root: None,
            whitened_start: Vec::new(),
            precondition: true,
            lbfgs_memory: LbfgsbOptions::default().memory,
            state_lower: vec![f64::NEG_INFINITY; dims.nx],
            state_upper: vec![f64::INFINITY; dims.nx],
            theta_lower: vec![f64::NEG_INFINITY; dims.ntheta],
            theta_upper: vec![f64::INFINITY; dims.ntheta],
            theta_estimate: plant.nominal_theta(),
            history: Vec::new(),
            info: None,
            options,
            plant,
        })
    }

    pub fn dims(&self) -> Dims {
        self.dims
    }

    pub fn options(&self) -> &MheOptions {
        &self.options
    }

    /// Records held (≤ the window once a solve has slid it).
    pub fn record_count(&self) -> usize {
        self.records.len()
    }

    /// Sets the prior x̄ of the current window's first state and P: one weight for every state
    /// (`weights.len() == 1`) or one per state. Weights are finite and ≥ 0.
    pub fn set_arrival_prior(&mut self, state: &[f64], weights: &[f64]) -> Result<()> {
        let nx = self.dims.nx;
        check_vector("MHE arrival prior: state", state, nx)?;
        let weights = broadcast("MHE arrival prior: weights", weights, nx)?;
        self.prior = state.to_vec();
        self.start_estimate = state.to_vec();
        self.arrival_weights = weights;
        self.whitened_start.fill(0.0);
        Ok(())
    }

    /// A correlated arrival prior: covariance S Sᵀ around x̄ (the prior state stays the one set by
    /// [`Mhe::set_arrival_prior`] and moves with the window as before), replacing P; `None` goes
    /// back to P. The window problem is solved over w, z = x̄ + S w, with the arrival cost ‖w‖²:
    /// only the L-BFGS solver, and no finite state bounds (they are not boxes in w; a state held
    /// at its prior is one S does not move, a zero row of S). θ bounds stay as they are.
    pub fn set_arrival_square_root(
        &mut self,
        square_root: Option<Box<dyn PriorSquareRoot>>,
    ) -> Result<()> {
        if let Some(s) = &square_root {
            if self.options.solver != MheSolver::Lbfgsb {
                return Err(Error::Unsupported(
                    "MHE: a correlated arrival prior (square root) needs the L-BFGS solver".into(),
                ));
            }
            // A probe of the operator's lengths: S maps w (its whitened_len) onto the state.
            let m = s.whitened_len();
            let mut dz = vec![0.0; self.dims.nx];
            s.apply(&vec![0.0; m], &mut dz);
            if dz.iter().any(|v| *v != 0.0) {
                return Err(Error::InvalidArgument(
                    "MHE arrival square root: S·0 must be 0 (S is linear)".into(),
                ));
            }
            self.whitened_start = vec![0.0; m];
        } else {
            self.whitened_start.clear();
        }
        self.square_root = square_root;
        Ok(())
    }

    /// Whether the L-BFGS solve iterates in the scaled variables of the module doc (z = x̄ + σ ⊙ v,
    /// σ_i = 1/√P_i; θ = θ̄ + τ ⊙ v_θ, τ from θ's and the state's Gauss–Newton curvatures; on by
    /// default). The minimiser is the same either way; off is the plain solve over (z, θ), kept
    /// to compare against. Levenberg–Marquardt is not affected (its Marquardt damping is its own
    /// scaling).
    pub fn set_preconditioning(&mut self, enabled: bool) {
        self.precondition = enabled;
    }

    /// The curvature pairs (s, y) the L-BFGS solve keeps (default 10). In the whitened variables
    /// the Hessian is I plus a term of rank ≤ the readings in the window, which L-BFGS resolves
    /// in about as many iterations when it keeps that many pairs (as conjugate gradients would);
    /// each pair costs two vectors of the decision vector's length.
    pub fn set_lbfgs_memory(&mut self, memory: usize) -> Result<()> {
        if memory == 0 || memory > 10_000 {
            return Err(Error::InvalidArgument(format!(
                "MHE: the L-BFGS memory must be between 1 and 10000 pairs, got {memory}"
            )));
        }
        self.lbfgs_memory = memory;
        Ok(())
    }

    /// R: one weight per output (finite, ≥ 0), or one for all.
    pub fn set_output_weights(&mut self, weights: &[f64]) -> Result<()> {
        self.output_weights = broadcast("MHE output weights", weights, self.dims.ny)?;
        Ok(())
    }

    /// Box bounds on the window's first state (±∞ for none); the L-BFGS solver keeps them and LM
    /// clamps its trial points into them.
    pub fn set_state_bounds(&mut self, lower: &[f64], upper: &[f64]) -> Result<()> {
        let (lower, upper) = check_bounds("MHE state bounds", lower, upper, self.dims.nx)?;
        self.state_lower = lower;
        self.state_upper = upper;
        Ok(())
    }

    /// Box bounds on θ for the coupled problem.
    pub fn set_theta_bounds(&mut self, lower: &[f64], upper: &[f64]) -> Result<()> {
        let (lower, upper) = check_bounds("MHE theta bounds", lower, upper, self.dims.ntheta)?;
        self.theta_lower = lower;
        self.theta_upper = upper;
        Ok(())
    }

    /// Adds one control step's record: the input applied and what was measured. `valid` (one flag
    /// per output, or None for all valid) masks readings that are missing; a valid reading must be
    /// finite, a masked one is ignored whatever it holds.
    pub fn push(&mut self, u: &[f64], y: &[f64], valid: Option<&[bool]>) -> Result<()> {
        let Dims { nu, ny, .. } = self.dims;
        check_vector("MHE record: u", u, nu)?;
        check_len("MHE record: y", y, ny)?;
        let valid = match valid {
            None => vec![true; ny],
            Some(mask) if mask.len() == ny => mask.to_vec(),
            Some(mask) => {
                return Err(Error::LengthMismatch(format!(
                    "MHE record: the mask has {} flags, expected ny = {ny}",
                    mask.len()
                )))
            }
        };
        if let Some(j) = (0..ny).find(|&j| valid[j] && !y[j].is_finite()) {
            return Err(Error::NonFinite(format!(
                "MHE record: y[{j}] is {} (mask a missing reading instead)",
                y[j]
            )));
        }
        let y = y
            .iter()
            .zip(&valid)
            .map(|(&v, &ok)| if ok { v } else { 0.0 })
            .collect();
        if self.records.len() > MAX_WINDOW {
            return Err(Error::InvalidArgument(format!(
                "MHE: {} records are waiting: call estimate to slide the window",
                self.records.len()
            )));
        }
        self.records.push_back(Record {
            u: u.to_vec(),
            y,
            valid,
        });
        Ok(())
    }

    /// Slides the window to the last L records, moving the arrival prior through every record
    /// dropped (x̄ ← f(ẑ, u_dropped; θ)).
    fn slide(&mut self, theta: &[f64]) -> Result<()> {
        let (nx, ny) = (self.dims.nx, self.dims.ny);
        let mut x_next = vec![0.0; nx];
        let mut y = vec![0.0; ny];
        while self.records.len() > self.options.window {
            let dropped = self
                .records
                .pop_front()
                .expect("more records than the window");
            self.plant
                .step(&self.start_estimate, &dropped.u, theta, &mut x_next, &mut y)
                .map_err(|e| e.context("MHE: moving the arrival prior"))?;
            std::mem::swap(&mut self.start_estimate, &mut x_next);
            self.prior.clone_from(&self.start_estimate);
            self.whitened_start.fill(0.0);
        }
        Ok(())
    }

    /// Solves the window problem. `theta` is the parameter vector the model runs with (and, in the
    /// coupled mode, θ̄ and the starting guess; the estimate is written back into it). Returns how
    /// the solve ended; the state estimate is [`Mhe::state_estimate`].
    pub fn estimate(&mut self, theta: &mut [f64]) -> Result<SolveInfo> {
        let start = Instant::now();
        let Dims { ntheta, .. } = self.dims;
        check_vector("MHE: theta", theta, ntheta)?;
        if self.records.is_empty() {
            return Err(Error::InvalidArgument(
                "MHE: no records yet: push at least one before estimating".into(),
            ));
        }
        self.slide(theta)?;
        let coupled = self.options.estimate_theta && ntheta > 0;
        let whitened = self.square_root.is_some();
        let scaled = self.precondition && self.options.solver == MheSolver::Lbfgsb;
        // σ of a diagonal prior's state part and τ of θ: the prior-scaled variables (a square
        // root's w is already whitened).
        let state_scale = (scaled && !whitened).then(|| prior_scales(&self.arrival_weights));
        let (mut start_point, mut lower, mut upper) = if whitened {
            if self
                .state_lower
                .iter()
                .chain(&self.state_upper)
                .any(|b| b.is_finite())
            {
                return Err(Error::InvalidArgument(
                    "MHE: state bounds cannot be kept with a correlated arrival prior (hold a \
                     state at its prior with a zero row of S instead)"
                        .into(),
                ));
            }
            let m = self.whitened_start.len();
            (
                self.whitened_start.clone(),
                vec![f64::NEG_INFINITY; m],
                vec![f64::INFINITY; m],
            )
        } else {
            let mut start_point = self.start_estimate.clone();
            clamp_into(&mut start_point, &self.state_lower, &self.state_upper);
            let (mut lower, mut upper) = (self.state_lower.clone(), self.state_upper.clone());
            if let Some(sigma) = &state_scale {
                for v in [&mut start_point, &mut lower, &mut upper] {
                    to_scaled(v, &self.prior, sigma);
                }
            }
            (start_point, lower, upper)
        };
        let u_seq: Vec<f64> = self.records.iter().flat_map(|r| r.u.clone()).collect();
        let mut theta_scale = None;
        if coupled {
            let mut theta_start = theta.to_vec();
            clamp_into(&mut theta_start, &self.theta_lower, &self.theta_upper);
            if scaled {
                let z_start = match &self.square_root {
                    Some(s) => {
                        let mut z = vec![0.0; self.dims.nx];
                        s.apply(&self.whitened_start, &mut z);
                        z.iter_mut().zip(&self.prior).for_each(|(zi, p)| *zi += p);
                        z
                    }
                    None => {
                        let mut z = self.start_estimate.clone();
                        clamp_into(&mut z, &self.state_lower, &self.state_upper);
                        z
                    }
                };
                let state = StartPoint {
                    z: &z_start,
                    variables: &start_point,
                    pinned: &lower
                        .iter()
                        .zip(&upper)
                        .map(|(l, u)| l >= u)
                        .collect::<Vec<bool>>(),
                    scale: state_scale.as_deref(),
                };
                theta_scale = Some(self.theta_scales(&state, &u_seq, &theta_start)?);
            }
            let (mut theta_lower, mut theta_upper) =
                (self.theta_lower.clone(), self.theta_upper.clone());
            if let Some(tau) = &theta_scale {
                for v in [&mut theta_start, &mut theta_lower, &mut theta_upper] {
                    to_scaled(v, theta, tau);
                }
            }
            start_point.extend_from_slice(&theta_start);
            lower.extend_from_slice(&theta_lower);
            upper.extend_from_slice(&theta_upper);
        }
        let deadline = Deadline::after(start, self.options.time_limit_s);
        let (solver, max_iterations, tolerance, memory) = (
            self.options.solver,
            self.options.max_iterations,
            self.options.tolerance,
            self.lbfgs_memory,
        );
        let mut problem = WindowProblem {
            mhe: self,
            u_seq,
            theta_bar: theta.to_vec(),
            coupled,
            state_scale,
            theta_scale,
            last_rollout: None,
            loss_evaluations: 0,
            gradient_evaluations: 0,
            has_jvp: None,
        };
        let solution: Solution = match solver {
            MheSolver::LevenbergMarquardt => levenberg_marquardt(
                &mut problem,
                &start_point,
                &LevenbergMarquardtOptions {
                    lower,
                    upper,
                    max_iterations,
                    tolerance,
                    deadline,
                },
            )?,
            MheSolver::Lbfgsb => {
                let options = LbfgsbOptions {
                    memory,
                    max_iterations,
                    gradient_tolerance: tolerance,
                    deadline,
                    ..LbfgsbOptions::default()
                };
                lbfgsb(
                    &mut problem,
                    &mut BoxBounds::new(lower, upper),
                    &start_point,
                    &options,
                )?
            }
        };
        let z = problem.state_of(&solution.x);
        let theta_hat = problem.theta_of(&solution.x);
        // Usually the last gradient's rollout, kept: no further pass.
        let trajectory = problem
            .trajectory(&solution.x)
            .map_err(|e| e.context("MHE: the estimate's rollout"))?;
        let (loss_evaluations, gradient_evaluations) =
            (problem.loss_evaluations, problem.gradient_evaluations);
        if let Some(i) = trajectory.x_final.iter().position(|v| !v.is_finite()) {
            return Err(Error::Numerical(format!(
                "MHE: the estimated state x̂[{i}] is {}",
                trajectory.x_final[i]
            )));
        }
        if whitened {
            self.whitened_start = solution.x[..self.whitened_start.len()].to_vec();
        }
        self.start_estimate = z;
        self.estimate = trajectory.x_final;
        theta.copy_from_slice(&theta_hat);
        self.theta_estimate = theta_hat;
        self.history = solution.history;
        let info = SolveInfo {
            status: SolveStatus::from(solution.termination),
            iterations: solution.iterations,
            loss_evaluations,
            gradient_evaluations,
            final_loss: solution.loss,
            optimality: solution.optimality,
            solve_time_s: start.elapsed().as_secs_f64(),
            max_constraint_violation: 0.0,
        };
        self.info = Some(info.clone());
        Ok(info)
    }

    /// τ_j = √(h / c_j) at the solve's start, where c_j = λ + Σ_k Σ_i R_i (∂ŷ_ki/∂θ_j)² is the
    /// Gauss–Newton curvature of θ_j's own direction (one rollout JVP per parameter) and h that of
    /// the scaled state along its steepest descent d, h = 1 + ‖√R ∂ŷ/∂z · S d‖² / ‖d‖² (one
    /// rollout, one VJP for d and one JVP; S the prior's square root or diag σ): in the scaled
    /// variables θ_j then has the curvature L-BFGS's first steps measure, and moves at the rate
    /// its H₀ = γ I sets. Scaled to curvature 1 instead (τ = 1/√c), θ sits far below the
    /// data-dominated state directions that set γ and hardly moves in a budget of iterations
    /// (swimmer: η̂ 2.0 → 1.9993 in 20 where the readings call for 1.0). A plant without a forward
    /// rule falls back to c_j = λ and h = 1 (τ = σ, the prior's); an entry with no curvature at
    /// all to 1.
    fn theta_scales(
        &mut self,
        state: &StartPoint<'_>,
        u_seq: &[f64],
        theta: &[f64],
    ) -> Result<Vec<f64>> {
        let Dims { nx, ntheta, .. } = self.dims;
        let lambda = self.options.theta_weight;
        let (x_dot, u_dot) = (vec![0.0; nx], vec![0.0; u_seq.len()]);
        let mut scales = Vec::with_capacity(ntheta);
        let mut supported = true;
        for j in 0..ntheta {
            let mut theta_dot = vec![0.0; ntheta];
            theta_dot[j] = 1.0;
            let curvature = match rollout_jvp(
                self.plant.as_mut(),
                state.z,
                u_seq,
                theta,
                &x_dot,
                &u_dot,
                &theta_dot,
            ) {
                Ok(t) => lambda + self.weighted_square(&t.y),
                Err(Error::Unsupported(_)) => {
                    supported = false;
                    lambda
                }
                Err(e) => return Err(e.context("MHE: the θ scaling's JVP")),
            };
            scales.push(curvature);
        }
        let h = if supported {
            self.state_descent_curvature(state, u_seq, theta)?
        } else {
            1.0
        };
        Ok(scales
            .into_iter()
            .map(|c| {
                if c.is_finite() && c > 0.0 && h.is_finite() {
                    (h / c).sqrt()
                } else {
                    1.0
                }
            })
            .collect())
    }

    /// Σ_k Σ_i R_i v_ki² over the window's valid readings (v laid out as ŷ).
    fn weighted_square(&self, v: &[f64]) -> f64 {
        let ny = self.dims.ny;
        let mut sum = 0.0;
        for (k, record) in self.records.iter().enumerate() {
            for i in 0..ny {
                if record.valid[i] {
                    sum += self.output_weights[i] * v[k * ny + i].powi(2);
                }
            }
        }
        sum
    }

    /// h = 1 + ‖√R ∂ŷ/∂z · S d‖² / ‖d‖², the Gauss–Newton curvature (halved) of the window's
    /// cost in the scaled state variables along d, their steepest descent at the start (the
    /// prior part of that curvature is 1 in whitened variables). Pinned entries (lower = upper,
    /// e.g. a known pose) do not move and are left out of d. 1 where d = 0.
    fn state_descent_curvature(
        &mut self,
        state: &StartPoint<'_>,
        u_seq: &[f64],
        theta: &[f64],
    ) -> Result<f64> {
        let Dims { nx, ny, .. } = self.dims;
        let trajectory = rollout(self.plant.as_mut(), state.z, u_seq, theta)?;
        let mut y_bar = vec![0.0; self.records.len() * ny];
        for (k, record) in self.records.iter().enumerate() {
            for i in 0..ny {
                if record.valid[i] {
                    y_bar[k * ny + i] =
                        2.0 * self.output_weights[i] * (trajectory.y[k * ny + i] - record.y[i]);
                }
            }
        }
        let g = rollout_vjp(
            self.plant.as_mut(),
            state.z,
            u_seq,
            theta,
            &y_bar,
            None,
            self.options.memory_budget,
        )?;
        // d = ∂J/∂(state variables) = 2 v + Sᵀ z̄ (the prior's part of J is ‖v‖² or ‖w‖²).
        let m = state.pinned.len();
        let mut d = vec![0.0; m];
        match (&self.square_root, state.scale) {
            (Some(root), _) => root.apply_transpose(&g.x0_bar, &mut d),
            (None, Some(sigma)) => {
                for i in 0..m {
                    d[i] = sigma[i] * g.x0_bar[i];
                }
            }
            (None, None) => d.copy_from_slice(&g.x0_bar),
        }
        for i in 0..m {
            d[i] = if state.pinned[i] {
                0.0
            } else {
                d[i] + 2.0 * state.variables[i]
            };
        }
        let norm2: f64 = d.iter().map(|v| v * v).sum();
        if !(norm2 > 0.0 && norm2.is_finite()) {
            return Ok(1.0);
        }
        let mut x_dot = vec![0.0; nx];
        match (&self.square_root, state.scale) {
            (Some(root), _) => root.apply(&d, &mut x_dot),
            (None, Some(sigma)) => {
                for i in 0..nx {
                    x_dot[i] = sigma[i] * d[i];
                }
            }
            (None, None) => x_dot.copy_from_slice(&d),
        }
        let t = rollout_jvp(
            self.plant.as_mut(),
            state.z,
            u_seq,
            theta,
            &x_dot,
            &vec![0.0; u_seq.len()],
            &vec![0.0; theta.len()],
        )?;
        Ok(1.0 + self.weighted_square(&t.y) / norm2)
    }

    /// x̂_{t|t}: the state after the last record, from the last solve (the prior before any).
    pub fn state_estimate(&self) -> &[f64] {
        &self.estimate
    }

    /// ẑ: the estimate of the window's first state.
    pub fn window_start_estimate(&self) -> &[f64] {
        &self.start_estimate
    }

    /// The prior x̄ of the current window's first state.
    pub fn arrival_prior(&self) -> &[f64] {
        &self.prior
    }

    /// θ̂ of the last solve (the θ it ran with, when not coupled).
    pub fn theta_estimate(&self) -> &[f64] {
        &self.theta_estimate
    }

    /// J at every iteration of the last solve.
    pub fn loss_history(&self) -> &[f64] {
        &self.history
    }

    pub fn last_info(&self) -> Option<&SolveInfo> {
        self.info.as_ref()
    }
}

fn check_options(options: &MheOptions, dims: Dims) -> Result<()> {
    if options.window == 0 || options.window > MAX_WINDOW {
        return Err(Error::InvalidArgument(format!(
            "MHE: window must be between 1 and {MAX_WINDOW} records, got {}",
            options.window
        )));
    }
    if options.max_iterations == 0 {
        return Err(Error::InvalidArgument(
            "MHE: max_iterations must be at least 1".into(),
        ));
    }
    for (name, v) in [
        ("tolerance", options.tolerance),
        ("arrival_weight", options.arrival_weight),
        ("theta_weight", options.theta_weight),
    ] {
        if !(v.is_finite() && v >= 0.0) {
            return Err(Error::InvalidArgument(format!(
                "MHE: {name} must be finite and ≥ 0, got {v}"
            )));
        }
    }
    if options.estimate_theta && dims.ntheta == 0 {
        return Err(Error::InvalidArgument(
            "MHE: estimate_theta needs a plant with parameters (ntheta = 0)".into(),
        ));
    }
    validate_time_limit("MHE", options.time_limit_s)
}

/// One weight for all, or one per entry; each finite and ≥ 0.
fn broadcast(what: &str, weights: &[f64], n: usize) -> Result<Vec<f64>> {
    let weights = match weights.len() {
        1 => vec![weights[0]; n],
        len if len == n => weights.to_vec(),
        len => {
            return Err(Error::LengthMismatch(format!(
                "{what}: has {len} values, expected 1 or {n}"
            )))
        }
    };
    if let Some(i) = weights.iter().position(|w| !(w.is_finite() && *w >= 0.0)) {
        return Err(Error::InvalidArgument(format!(
            "{what}[{i}] must be finite and ≥ 0, got {}",
            weights[i]
        )));
    }
    Ok(weights)
}

fn check_bounds(
    what: &str,
    lower: &[f64],
    upper: &[f64],
    n: usize,
) -> Result<(Vec<f64>, Vec<f64>)> {
    check_len(&format!("{what}: lower"), lower, n)?;
    check_len(&format!("{what}: upper"), upper, n)?;
    for i in 0..n {
        if lower[i].is_nan() || upper[i].is_nan() || lower[i] > upper[i] {
            return Err(Error::InvalidArgument(format!(
                "{what}: entry {i} has lower {} > upper {} (or NaN)",
                lower[i], upper[i]
            )));
        }
    }
    Ok((lower.to_vec(), upper.to_vec()))
}

fn clamp_into(x: &mut [f64], lower: &[f64], upper: &[f64]) {
    for ((v, &l), &u) in x.iter_mut().zip(lower).zip(upper) {
        *v = v.clamp(l, u);
    }
}

/// σ_i = 1/√P_i of a prior weight, 1 where the weight is 0 (no prior: nothing to scale by).
fn prior_scales(weights: &[f64]) -> Vec<f64> {
    weights
        .iter()
        .map(|&p| if p > 0.0 { 1.0 / p.sqrt() } else { 1.0 })
        .collect()
}

/// The window's start as the θ scaling reads it: z, its solve variables (v, w or z), which of
/// them the bounds pin, and σ of a diagonal prior's scaling.
struct StartPoint<'a> {
    z: &'a [f64],
    variables: &'a [f64],
    pinned: &'a [bool],
    scale: Option<&'a [f64]>,
}

/// x ← (x − centre) / scale, entry by entry (±∞ stays ±∞).
fn to_scaled(x: &mut [f64], centre: &[f64], scale: &[f64]) {
    for ((v, c), s) in x.iter_mut().zip(centre).zip(scale) {
        *v = (*v - c) / s;
    }
}

/// The window problem over the decision vector [state part | θ part, coupled only]: the state
/// part is z itself, v with z = x̄ + σ ⊙ v (prior-scaled), or w with z = x̄ + S w (a square
/// root); the θ part is θ itself or v_θ with θ = θ̄ + τ ⊙ v_θ.
struct WindowProblem<'a> {
    mhe: &'a mut Mhe,
    u_seq: Vec<f64>,
    theta_bar: Vec<f64>,
    coupled: bool,
    /// σ of the prior-scaled state part (diagonal prior only) and τ of the θ part.
    state_scale: Option<Vec<f64>>,
    theta_scale: Option<Vec<f64>>,
    /// The last rollout and the decision vector it ran from: the line search's accepted trial is
    /// the next gradient's point and the solution the last gradient's, so keeping it saves one
    /// forward pass per iteration and the estimate's final pass.
    last_rollout: Option<(Vec<f64>, Trajectory)>,
    loss_evaluations: usize,
    gradient_evaluations: usize,
    /// Whether the plant has a forward-mode rule (found out on first use).
    has_jvp: Option<bool>,
}

impl WindowProblem<'_> {
    /// The state part's length: nx, or m of the whitened variable.
    fn state_len(&self) -> usize {
        match &self.mhe.square_root {
            Some(s) => s.whitened_len(),
            None => self.mhe.dims.nx,
        }
    }

    /// The state part of the decision vector.
    fn state_part<'v>(&self, v: &'v [f64]) -> &'v [f64] {
        &v[..self.state_len()]
    }

    /// z: the state part itself, x̄ + σ ⊙ v (kept in the state bounds, which it leaves by a
    /// rounding at most), or x̄ + S w.
    fn state_of(&self, v: &[f64]) -> Vec<f64> {
        let part = self.state_part(v);
        let mhe = &*self.mhe;
        match (&mhe.square_root, &self.state_scale) {
            (Some(s), _) => {
                let mut z = vec![0.0; mhe.dims.nx];
                s.apply(part, &mut z);
                for (zi, p) in z.iter_mut().zip(&mhe.prior) {
                    *zi += p;
                }
                z
            }
            (None, Some(sigma)) => {
                let mut z: Vec<f64> = (0..part.len())
                    .map(|i| mhe.prior[i] + sigma[i] * part[i])
                    .collect();
                clamp_into(&mut z, &mhe.state_lower, &mhe.state_upper);
                z
            }
            (None, None) => part.to_vec(),
        }
    }

    /// θ: θ̄ when not coupled, else the θ part itself or θ̄ + τ ⊙ v_θ.
    fn theta_of(&self, v: &[f64]) -> Vec<f64> {
        if !self.coupled {
            return self.theta_bar.clone();
        }
        let part = &v[self.state_len()..];
        match &self.theta_scale {
            Some(tau) => (0..part.len())
                .map(|i| self.theta_bar[i] + tau[i] * part[i])
                .collect(),
            None => part.to_vec(),
        }
    }

    /// The window's rollout from (z, θ) of v (the last one again if v is its point).
    fn trajectory(&mut self, v: &[f64]) -> Result<Trajectory> {
        if let Some((at, trajectory)) = &self.last_rollout {
            if at.as_slice() == v {
                return Ok(trajectory.clone());
            }
        }
        let (z, theta) = (self.state_of(v), self.theta_of(v));
        self.loss_evaluations += 1;
        let trajectory = rollout(self.mhe.plant.as_mut(), &z, &self.u_seq, &theta)?;
        self.last_rollout = Some((v.to_vec(), trajectory.clone()));
        Ok(trajectory)
    }

    /// ŷ over the window from (z, θ).
    fn predict(&mut self, v: &[f64]) -> Result<Vec<f64>> {
        Ok(self.trajectory(v)?.y)
    }

    /// Weighted residuals [√P (z − x̄), or w | √R (ŷ − y) for valid readings | √λ (θ − θ̄)].
    fn residuals_of(&self, v: &[f64], y_hat: &[f64]) -> Vec<f64> {
        let mhe = &*self.mhe;
        let ny = mhe.dims.ny;
        let mut r = Vec::with_capacity(v.len() + y_hat.len());
        if mhe.square_root.is_some() {
            r.extend_from_slice(self.state_part(v));
        } else {
            let z = self.state_of(v);
            for i in 0..z.len() {
                r.push(mhe.arrival_weights[i].sqrt() * (z[i] - mhe.prior[i]));
            }
        }
        for (k, record) in mhe.records.iter().enumerate() {
            for j in 0..ny {
                r.push(if record.valid[j] {
                    mhe.output_weights[j].sqrt() * (y_hat[k * ny + j] - record.y[j])
                } else {
                    0.0
                });
            }
        }
        if self.coupled {
            let s = mhe.options.theta_weight.sqrt();
            for (t, b) in self.theta_of(v).iter().zip(&self.theta_bar) {
                r.push(s * (t - b));
            }
        }
        r
    }

    /// √R_j for a valid reading (k, j), 0 for a masked one.
    fn reading_weight(&self, k: usize, j: usize) -> f64 {
        if self.mhe.records[k].valid[j] {
            self.mhe.output_weights[j].sqrt()
        } else {
            0.0
        }
    }
}

impl LeastSquares for WindowProblem<'_> {
    fn residuals(&mut self, v: &[f64]) -> Result<Vec<f64>> {
        let y_hat = self.predict(v)?;
        Ok(self.residuals_of(v, &y_hat))
    }

    /// J = ∂r/∂v: the prior rows are diagonal; the reading rows are ∂ŷ/∂(z, θ), assembled column
    /// by column from JVPs when the decision vector is shorter than the readings (and the plant
    /// has a forward rule), row by row from VJPs otherwise.
    fn jacobian(&mut self, v: &[f64]) -> Result<Mat<f64>> {
        if self.mhe.square_root.is_some() {
            // set_arrival_square_root admits only the L-BFGS solver.
            return Err(Error::Unsupported(
                "MHE: Gauss–Newton with a correlated arrival prior".into(),
            ));
        }
        // Only L-BFGS iterates in prior-scaled variables: LM's columns are ∂r/∂(z, θ).
        debug_assert!(self.state_scale.is_none() && self.theta_scale.is_none());
        let Dims { nx, ny, .. } = self.mhe.dims;
        let records = self.mhe.records.len();
        let readings = records * ny;
        let n = v.len();
        let theta_rows = if self.coupled { n - nx } else { 0 };
        let mut jac = Mat::<f64>::zeros(nx + readings + theta_rows, n);
        for i in 0..nx {
            jac[(i, i)] = self.mhe.arrival_weights[i].sqrt();
        }
        if self.coupled {
            let s = self.mhe.options.theta_weight.sqrt();
            for i in 0..theta_rows {
                jac[(nx + readings + i, nx + i)] = s;
            }
        }
        let (z, theta) = (self.state_of(v), self.theta_of(v));
        let plant = self.mhe.plant.as_mut();
        let ntheta = theta.len();
        let by_columns = n <= readings && self.has_jvp != Some(false);
        if by_columns {
            let zeros_u = vec![0.0; self.u_seq.len()];
            for c in 0..n {
                let (mut z_dot, mut theta_dot) = (vec![0.0; nx], vec![0.0; ntheta]);
                if c < nx {
                    z_dot[c] = 1.0;
                } else {
                    theta_dot[c - nx] = 1.0;
                }
                match rollout_jvp(plant, &z, &self.u_seq, &theta, &z_dot, &zeros_u, &theta_dot) {
                    Ok(t) => {
                        self.has_jvp = Some(true);
                        for k in 0..records {
                            for j in 0..ny {
                                jac[(nx + k * ny + j, c)] = t.y[k * ny + j];
                            }
                        }
                    }
                    Err(Error::Unsupported(_)) if c == 0 => {
                        self.has_jvp = Some(false);
                        break;
                    }
                    Err(e) => return Err(e),
                }
            }
        }
        // Columns were assembled unless the plant turned out to have no forward rule.
        if by_columns && self.has_jvp == Some(true) {
            for k in 0..records {
                for j in 0..ny {
                    let w = self.reading_weight(k, j);
                    for c in 0..n {
                        jac[(nx + k * ny + j, c)] *= w;
                    }
                }
            }
        } else {
            let mut y_bar = vec![0.0; readings];
            for k in 0..records {
                for j in 0..ny {
                    let w = self.reading_weight(k, j);
                    if w == 0.0 {
                        continue;
                    }
                    y_bar.fill(0.0);
                    y_bar[k * ny + j] = 1.0;
                    let plant = self.mhe.plant.as_mut();
                    // Outputs before record k do not depend on later inputs: rolling out k + 1
                    // steps is enough for this row.
                    let steps = (k + 1) * self.mhe.dims.nu;
                    let g = rollout_vjp(
                        plant,
                        &z,
                        &self.u_seq[..steps],
                        &theta,
                        &y_bar[..(k + 1) * ny],
                        None,
                        self.mhe.options.memory_budget,
                    )?;
                    self.gradient_evaluations += 1;
                    for c in 0..nx {
                        jac[(nx + k * ny + j, c)] = w * g.x0_bar[c];
                    }
                    if self.coupled {
                        for c in 0..ntheta {
                            jac[(nx + k * ny + j, nx + c)] = w * g.theta_bar[c];
                        }
                    }
                }
            }
        }
        Ok(jac)
    }
}

impl Problem for WindowProblem<'_> {
    fn loss(&mut self, v: &[f64]) -> Result<f64> {
        let r = LeastSquares::residuals(self, v)?;
        Ok(r.iter().map(|x| x * x).sum())
    }

    /// ∇J = 2 Jᵀ r, with the reading part from one VJP of the window's rollout.
    fn loss_and_gradient(&mut self, v: &[f64], gradient: &mut [f64]) -> Result<f64> {
        let y_hat = self.predict(v)?;
        let r = self.residuals_of(v, &y_hat);
        let ny = self.mhe.dims.ny;
        let nx = self.state_len();
        let records = self.mhe.records.len();
        let mut y_bar = vec![0.0; records * ny];
        for k in 0..records {
            for j in 0..ny {
                let w = self.reading_weight(k, j);
                y_bar[k * ny + j] = 2.0 * w * r[nx + k * ny + j];
            }
        }
        let (z, theta) = (self.state_of(v), self.theta_of(v));
        let g = rollout_vjp(
            self.mhe.plant.as_mut(),
            &z,
            &self.u_seq,
            &theta,
            &y_bar,
            None,
            self.mhe.options.memory_budget,
        )?;
        self.gradient_evaluations += 1;
        match &self.mhe.square_root {
            // ∂/∂w of ‖w‖² + data(x̄ + S w) = 2 w + Sᵀ z̄.
            Some(s) => {
                s.apply_transpose(&g.x0_bar, &mut gradient[..nx]);
                for i in 0..nx {
                    gradient[i] += 2.0 * r[i];
                }
            }
            None => {
                for i in 0..nx {
                    gradient[i] = 2.0 * self.mhe.arrival_weights[i].sqrt() * r[i] + g.x0_bar[i];
                }
                // ∂/∂v = σ ⊙ ∂/∂z.
                if let Some(sigma) = &self.state_scale {
                    for i in 0..nx {
                        gradient[i] *= sigma[i];
                    }
                }
            }
        }
        if self.coupled {
            let s = self.mhe.options.theta_weight.sqrt();
            let offset = nx + records * ny;
            for i in 0..theta.len() {
                let tau = self.theta_scale.as_ref().map_or(1.0, |t| t[i]);
                gradient[nx + i] = tau * (2.0 * s * r[offset + i] + g.theta_bar[i]);
            }
        }
        Ok(r.iter().map(|x| x * x).sum())
    }
}

/// Save and restore (see [`crate::core::snapshot`]). Saved: the records in (or waiting for) the
/// window with their masks, the arrival prior and P, R, the state and θ bounds, the last
/// solve's window-start state, x̂ and θ̂, its loss history and solve info. The solvers start
/// afresh each estimate (from the saved window-start state), so this is everything the next
/// estimate reads. The options must match. A correlated prior's S is set up, not saved (set it
/// again after restore, with the preconditioning switch and the L-BFGS memory); its whitened ŵ is not saved either: a restored MHE starts the next
/// solve from w = 0 (z = x̄), as every solve does after a new record slid the window.
impl Mhe {
    fn snapshot_fingerprints(&self) -> (u64, u64) {
        let setup = Fingerprint::new()
            .str(&format!("{:?}", self.options))
            .finish();
        (plant_fingerprint(self.plant.as_ref()), setup)
    }

    /// The estimator's run-time state as a versioned, checksummed blob.
    pub fn save(&self) -> Vec<u8> {
        let mut w = Writer::new();
        w.usize(self.records.len());
        for record in &self.records {
            w.f64s(&record.u);
            w.f64s(&record.y);
            w.bools(&record.valid);
        }
        for v in [
            &self.prior,
            &self.arrival_weights,
            &self.output_weights,
            &self.state_lower,
            &self.state_upper,
            &self.theta_lower,
            &self.theta_upper,
            &self.start_estimate,
            &self.estimate,
            &self.theta_estimate,
            &self.history,
        ] {
            w.f64s(v);
        }
        match &self.info {
            None => w.bool(false),
            Some(info) => {
                w.bool(true);
                w.u64(match info.status {
                    SolveStatus::Converged => 0,
                    SolveStatus::MaxIterations => 1,
                    SolveStatus::NonFinite => 2,
                    SolveStatus::Stalled => 3,
                    SolveStatus::TimeLimit => 4,
                });
                w.usize(info.iterations);
                w.usize(info.loss_evaluations);
                w.usize(info.gradient_evaluations);
                w.f64(info.final_loss);
                w.f64(info.optimality);
                w.f64(info.solve_time_s);
            }
        }
        let (plant, setup) = self.snapshot_fingerprints();
        w.seal(SnapshotKind::Mhe, plant, setup)
    }

    /// Replaces the run-time state with a blob from [`Mhe::save`] of an MHE built from the same
    /// plant and options. A truncated, corrupted or foreign blob is an error and changes nothing.
    pub fn restore(&mut self, blob: &[u8]) -> Result<()> {
        let (plant, setup) = self.snapshot_fingerprints();
        let mut r = open(blob, SnapshotKind::Mhe, plant, setup)?;
        let Dims { nx, nu, ny, ntheta } = self.dims;
        let count = r.usize("MHE: record count")?;
        if count > MAX_WINDOW + 1 {
            return Err(malformed(format!("MHE: {count} records")));
        }
        let mut records = VecDeque::new();
        for _ in 0..count {
            let u = r.f64s_of("MHE: record u", nu)?;
            let y = r.f64s_of("MHE: record y", ny)?;
            let valid = r.bools("MHE: record mask")?;
            if valid.len() != ny
                || u.iter().chain(&y).any(|v| !v.is_finite())
                || (0..ny).any(|j| !valid[j] && y[j] != 0.0)
            {
                return Err(malformed("MHE: a record does not fit the plant".into()));
            }
            records.push_back(Record { u, y, valid });
        }
        let finite = |v: &[f64]| v.iter().all(|x| x.is_finite());
        let weights = |v: &[f64]| v.iter().all(|x| x.is_finite() && *x >= 0.0);
        let prior = r.f64s_of("MHE: arrival prior", nx)?;
        let arrival_weights = r.f64s_of("MHE: arrival weights", nx)?;
        let output_weights = r.f64s_of("MHE: output weights", ny)?;
        let state_lower = r.f64s_of("MHE: state lower bounds", nx)?;
        let state_upper = r.f64s_of("MHE: state upper bounds", nx)?;
        let theta_lower = r.f64s_of("MHE: theta lower bounds", ntheta)?;
        let theta_upper = r.f64s_of("MHE: theta upper bounds", ntheta)?;
        let start_estimate = r.f64s_of("MHE: window-start estimate", nx)?;
        let estimate = r.f64s_of("MHE: state estimate", nx)?;
        let theta_estimate = r.f64s_of("MHE: theta estimate", ntheta)?;
        let history = r.f64s("MHE: loss history")?;
        let ordered = |lo: &[f64], hi: &[f64]| lo.iter().zip(hi).all(|(l, h)| l <= h);
        if !(finite(&prior)
            && weights(&arrival_weights)
            && weights(&output_weights)
            && ordered(&state_lower, &state_upper)
            && ordered(&theta_lower, &theta_upper)
            && finite(&start_estimate)
            && finite(&estimate)
            && finite(&theta_estimate))
        {
            return Err(malformed(
                "MHE: a prior, weight, bound or estimate is out of range".into(),
            ));
        }
        let info = if r.bool("MHE: has solve info")? {
            let status = match r.u64("MHE: solve status")? {
                0 => SolveStatus::Converged,
                1 => SolveStatus::MaxIterations,
                2 => SolveStatus::NonFinite,
                3 => SolveStatus::Stalled,
                4 => SolveStatus::TimeLimit,
                other => return Err(malformed(format!("MHE: solve status {other}"))),
            };
            Some(SolveInfo {
                status,
                iterations: r.usize("MHE: iterations")?,
                loss_evaluations: r.usize("MHE: loss evaluations")?,
                gradient_evaluations: r.usize("MHE: gradient evaluations")?,
                final_loss: r.f64("MHE: final loss")?,
                optimality: r.f64("MHE: optimality")?,
                solve_time_s: r.f64("MHE: solve time")?,
                max_constraint_violation: 0.0,
            })
        } else {
            None
        };
        r.finish()?;
        self.records = records;
        self.prior = prior;
        self.arrival_weights = arrival_weights;
        self.output_weights = output_weights;
        self.state_lower = state_lower;
        self.state_upper = state_upper;
        self.theta_lower = theta_lower;
        self.theta_upper = theta_upper;
        self.start_estimate = start_estimate;
        self.estimate = estimate;
        self.theta_estimate = theta_estimate;
        self.history = history;
        self.info = info;
        self.whitened_start.fill(0.0);
        Ok(())
    }
}
