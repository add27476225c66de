//! Windowed parameter estimation (paper eqs. 10, 17; SPEC §1):
//!
//!     min_{θ ∈ Θ}  Σ_{records in window} Σ_o w_o (s (y_o − ŷ_o(θ)))²  +  λ ‖θ − θ̄‖²
//!
//! where a record is (x_start, u, y_measured) of one control step, ŷ is re-simulated from its
//! x_start (dynamic plants) or evaluated as h(u; θ) (static ones), s is `output_scale` and w the
//! per-output weights (R = diag w). The search runs in φ with θ = T(φ) per component (identity,
//! θ = c φ, or θ = e^φ for positive parameters), the box mapped into φ.
//!
//! Solvers: `Adam` (the paper's accelerator: a fixed number of Adam steps, each projected onto the
//! box), `GradientDescent` (the paper's swimmer: plain projected gradient steps) and
//! `LevenbergMarquardt` (Gauss–Newton with Marquardt damping on the stacked residuals, the
//! Jacobian assembled exactly from one VJP per output or one JVP per parameter, whichever is fewer).

use std::collections::VecDeque;
use std::time::Instant;

use nalgebra::DMatrix;

use crate::control::SolveInfo;
use crate::core::plant::{Dims, Plant};
use crate::error::{check_vector, Error, Result};
use crate::optim::adam::AdamParameters;
use crate::optim::first_order::{
    projected_first_order, FirstOrderOptions, ProjectionMode, StepRule,
};
use crate::optim::levenberg_marquardt::{
    levenberg_marquardt, sum_of_squares, LeastSquares, LevenbergMarquardtOptions,
};
use crate::optim::problem::{validate_time_limit, BoxBounds, Deadline, Problem};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EstimatorSolver {
    Adam,
    LevenbergMarquardt,
    /// Plain projected gradient steps in φ (the paper's swimmer: one step of a large rate).
    GradientDescent,
}

impl EstimatorSolver {
    pub fn from_name(name: &str) -> Result<Self> {
        match name {
            "adam" => Ok(EstimatorSolver::Adam),
            "levenberg_marquardt" => Ok(EstimatorSolver::LevenbergMarquardt),
            "gradient_descent" => Ok(EstimatorSolver::GradientDescent),
            other => Err(Error::InvalidArgument(format!(
                "unknown estimator solver \"{other}\" (known: adam, levenberg_marquardt, \
                 gradient_descent)"
            ))),
        }
    }
}

/// How one component of theta is searched: θ = φ, θ = c φ (work in units of c, e.g. relative to
/// a guess), or θ = e^φ (positive parameters, the paper's log η).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Reparameterization {
    Identity,
    Scale(f64),
    Log,
}

impl Reparameterization {
    fn to_theta(self, phi: f64) -> f64 {
        match self {
            Reparameterization::Identity => phi,
            Reparameterization::Scale(c) => c * phi,
            Reparameterization::Log => phi.exp(),
        }
    }

    fn to_phi(self, theta: f64) -> f64 {
        match self {
            Reparameterization::Identity => theta,
            Reparameterization::Scale(c) => theta / c,
            Reparameterization::Log => theta.ln(),
        }
    }

    /// dθ/dφ at φ.
    fn derivative(self, phi: f64) -> f64 {
        match self {
            Reparameterization::Identity => 1.0,
            Reparameterization::Scale(c) => c,
            Reparameterization::Log => phi.exp(),
        }
    }

    /// The image of a θ-interval in φ (monotone increasing maps).
    fn interval(self, lo: f64, hi: f64) -> (f64, f64) {
        match self {
            Reparameterization::Log => (
                if lo > 0.0 { lo.ln() } else { f64::NEG_INFINITY },
                if hi > 0.0 { hi.ln() } else { f64::NEG_INFINITY },
            ),
            other => (other.to_phi(lo), other.to_phi(hi)),
        }
    }
}

/// The most records an estimator keeps (each holds one control step's x_start, u and y).
pub const MAX_CAPACITY: usize = 10_000_000;

/// Estimator settings. Defaults are the paper's accelerator experiment.
#[derive(Debug, Clone, PartialEq)]
pub struct EstimatorOptions {
    /// W: the number of most recent records fitted; 0 = all records so far (expanding window).
    pub window: usize,
    /// The most records kept (oldest dropped first).
    pub capacity: usize,
    pub solver: EstimatorSolver,
    pub max_iterations: usize,
    /// Adam's step size in φ.
    pub learning_rate: f64,
    /// LM stops when the relative cost decrease or the step (relative to 1 + ‖φ‖∞) is below this.
    pub tolerance: f64,
    /// s: outputs and measurements are multiplied by it before the mismatch (e.g. 1e3 for mm).
    pub output_scale: f64,
    /// Wall-clock limit of one solve in seconds; None = no limit.
    pub time_limit_s: Option<f64>,
}

impl Default for EstimatorOptions {
    fn default() -> Self {
        EstimatorOptions {
            window: 0,
            capacity: 10_000,
            solver: EstimatorSolver::Adam,
            max_iterations: 50,
            learning_rate: 1e-3,
            tolerance: 1e-12,
            output_scale: 1.0,
            time_limit_s: None,
        }
    }
}

struct Record {
    x_start: Vec<f64>,
    u: Vec<f64>,
    y: Vec<f64>,
}

/// A windowed least-squares estimator of theta over its own copy of the plant.
pub struct Estimator {
    plant: Box<dyn Plant>,
    dims: Dims,
    options: EstimatorOptions,
    records: VecDeque<Record>,
    theta_min: Vec<f64>,
    theta_max: Vec<f64>,
    prior: Option<(Vec<f64>, f64)>,
    weights: Vec<f64>,
    reparameterization: Vec<Reparameterization>,
    loss_history: Vec<f64>,
    /// Whether the plant has a JVP (learned on first use; None = not yet tried).
    has_jvp: Option<bool>,
    evaluations: usize,
    gradients: usize,
}

impl Estimator {
    pub fn new(plant: Box<dyn Plant>, options: EstimatorOptions) -> Result<Estimator> {
        let bad = |m: String| Err(Error::InvalidArgument(format!("estimator options: {m}")));
        if options.capacity == 0 || options.capacity > MAX_CAPACITY {
            return bad(format!(
                "capacity must be between 1 and {MAX_CAPACITY}, got {}",
                options.capacity
            ));
        }
        if options.window > options.capacity {
            return bad(format!(
                "window {} exceeds capacity {}",
                options.window, options.capacity
            ));
        }
        if options.max_iterations == 0 {
            return bad("max_iterations must be ≥ 1".into());
        }
        if !(options.learning_rate.is_finite() && options.learning_rate > 0.0) {
            return bad(format!(
                "learning_rate must be > 0, got {}",
                options.learning_rate
            ));
        }
        if !(options.tolerance.is_finite() && options.tolerance >= 0.0) {
            return bad(format!("tolerance must be ≥ 0, got {}", options.tolerance));
        }
        if !(options.output_scale.is_finite() && options.output_scale != 0.0) {
            return bad(format!(
                "output_scale must be finite and non-zero, got {}",
                options.output_scale
            ));
        }
        validate_time_limit("estimator options", options.time_limit_s)?;
        let dims = plant.dims();
        if dims.ntheta == 0 {
            return Err(Error::InvalidArgument(
                "estimator: the plant has no unknown parameters (ntheta = 0)".into(),
            ));
        }
        Ok(Estimator {
            theta_min: vec![f64::NEG_INFINITY; dims.ntheta],
            theta_max: vec![f64::INFINITY; dims.ntheta],
            prior: None,
            weights: vec![1.0; dims.ny],
            reparameterization: vec![Reparameterization::Identity; dims.ntheta],
            records: VecDeque::new(),
            loss_history: Vec::new(),
            has_jvp: None,
            evaluations: 0,
            gradients: 0,
            plant,
            dims,
            options,
        })
    }

    pub fn dims(&self) -> Dims {
        self.dims
    }

    /// The box Θ (ntheta values each; ±∞ = unbounded).
    pub fn set_bounds(&mut self, theta_min: &[f64], theta_max: &[f64]) -> Result<()> {
        let n = self.dims.ntheta;
        for (name, v) in [("theta_min", theta_min), ("theta_max", theta_max)] {
            if v.len() != n {
                return Err(Error::LengthMismatch(format!(
                    "estimator bounds: {name} has {} values, expected ntheta = {n}",
                    v.len()
                )));
            }
            if let Some(i) = v.iter().position(|x| x.is_nan()) {
                return Err(Error::NonFinite(format!(
                    "estimator bounds: {name}[{i}] is NaN"
                )));
            }
        }
        if let Some(i) = (0..n).find(|&i| theta_min[i] > theta_max[i]) {
            return Err(Error::InvalidArgument(format!(
                "estimator bounds: theta_min[{i}] = {} > theta_max[{i}] = {} (inverted bounds)",
                theta_min[i], theta_max[i]
            )));
        }
        self.theta_min = theta_min.to_vec();
        self.theta_max = theta_max.to_vec();
        Ok(())
    }

    /// The prior θ̄ and its weight λ ≥ 0.
    pub fn set_prior(&mut self, theta_bar: &[f64], lambda: f64) -> Result<()> {
        check_vector("estimator prior: theta_bar", theta_bar, self.dims.ntheta)?;
        if !(lambda.is_finite() && lambda >= 0.0) {
            return Err(Error::InvalidArgument(format!(
                "estimator prior: lambda must be finite and ≥ 0, got {lambda}"
            )));
        }
        self.prior = Some((theta_bar.to_vec(), lambda));
        Ok(())
    }

    /// R = diag(weights), one non-negative weight per output.
    /// Changes W at run time (0 = every record kept; ≤ the capacity). Records are kept, so a
    /// larger window reaches back into older records still held.
    pub fn set_window(&mut self, window: usize) -> Result<()> {
        if window > self.options.capacity {
            return Err(Error::InvalidArgument(format!(
                "estimator window {window} exceeds the capacity {}",
                self.options.capacity
            )));
        }
        self.options.window = window;
        Ok(())
    }

    pub fn set_output_weights(&mut self, weights: &[f64]) -> Result<()> {
        check_vector("estimator output weights", weights, self.dims.ny)?;
        if let Some(i) = weights.iter().position(|w| *w < 0.0) {
            return Err(Error::InvalidArgument(format!(
                "estimator output weight {i} must be ≥ 0, got {}",
                weights[i]
            )));
        }
        self.weights = weights.to_vec();
        Ok(())
    }

    pub fn set_reparameterization(&mut self, kinds: &[Reparameterization]) -> Result<()> {
        if kinds.len() != self.dims.ntheta {
            return Err(Error::LengthMismatch(format!(
                "estimator reparameterization has {} entries, expected ntheta = {}",
                kinds.len(),
                self.dims.ntheta
            )));
        }
        for (i, k) in kinds.iter().enumerate() {
            if let Reparameterization::Scale(c) = k {
                if !(c.is_finite() && *c > 0.0) {
                    return Err(Error::InvalidArgument(format!(
                        "estimator reparameterization {i}: scale must be finite and > 0, got {c}"
                    )));
                }
            }
        }
        self.reparameterization = kinds.to_vec();
        Ok(())
    }

    /// Adds one record (x_start empty for a static plant). The oldest is dropped at capacity.
    pub fn push(&mut self, x_start: &[f64], u: &[f64], y: &[f64]) -> Result<()> {
        check_vector("estimator push: x_start", x_start, self.dims.nx)?;
        check_vector("estimator push: u", u, self.dims.nu)?;
        check_vector("estimator push: y", y, self.dims.ny)?;
        if self.records.len() == self.options.capacity {
            self.records.pop_front();
        }
        self.records.push_back(Record {
            x_start: x_start.to_vec(),
            u: u.to_vec(),
            y: y.to_vec(),
        });
        Ok(())
    }

    /// Records stored.
    pub fn len(&self) -> usize {
        self.records.len()
    }

    pub fn is_empty(&self) -> bool {
        self.records.is_empty()
    }

    pub fn clear(&mut self) {
        self.records.clear();
    }

    /// The loss at every iteration of the last estimate.
    pub fn loss_history(&self) -> &[f64] {
        &self.loss_history
    }

    fn window(&self) -> std::ops::Range<usize> {
        let n = self.records.len();
        let w = if self.options.window == 0 {
            n
        } else {
            self.options.window.min(n)
        };
        n - w..n
    }

    fn theta_of(&self, phi: &[f64]) -> Vec<f64> {
        phi.iter()
            .zip(&self.reparameterization)
            .map(|(p, r)| r.to_theta(*p))
            .collect()
    }

    fn phi_box(&self) -> (Vec<f64>, Vec<f64>) {
        (0..self.dims.ntheta)
            .map(|i| self.reparameterization[i].interval(self.theta_min[i], self.theta_max[i]))
            .unzip()
    }

    /// The stacked weighted residuals r(θ) (data rows, then prior rows when λ > 0).
    fn residuals(&mut self, theta: &[f64]) -> Result<Vec<f64>> {
        let ny = self.dims.ny;
        let s = self.options.output_scale;
        let mut r = Vec::new();
        let mut x_next = vec![0.0; self.dims.nx];
        let mut y_hat = vec![0.0; ny];
        for k in self.window() {
            let record = &self.records[k];
            self.plant
                .step(&record.x_start, &record.u, theta, &mut x_next, &mut y_hat)
                .map_err(|e| e.context(&format!("estimator record {k}")))?;
            self.evaluations += 1;
            for o in 0..ny {
                r.push(self.weights[o].sqrt() * s * (y_hat[o] - record.y[o]));
            }
        }
        if let Some((theta_bar, lambda)) = &self.prior {
            if *lambda > 0.0 {
                let sl = lambda.sqrt();
                r.extend(theta.iter().zip(theta_bar).map(|(t, b)| sl * (t - b)));
            }
        }
        Ok(r)
    }

    /// Cost and its gradient w.r.t. θ by one VJP per record.
    fn cost_and_gradient(&mut self, theta: &[f64], grad: &mut [f64]) -> Result<f64> {
        let Dims { nx, ny, ntheta, .. } = self.dims;
        let s = self.options.output_scale;
        grad.fill(0.0);
        let (mut x_next, mut y_hat, mut y_bar) = (vec![0.0; nx], vec![0.0; ny], vec![0.0; ny]);
        let (zeros_x, mut x_bar, mut u_bar) =
            (vec![0.0; nx], vec![0.0; nx], vec![0.0; self.dims.nu]);
        let mut theta_bar = vec![0.0; ntheta];
        let mut cost = 0.0;
        for k in self.window() {
            let record = &self.records[k];
            self.plant
                .step(&record.x_start, &record.u, theta, &mut x_next, &mut y_hat)
                .map_err(|e| e.context(&format!("estimator record {k}")))?;
            for o in 0..ny {
                let e = s * (y_hat[o] - record.y[o]);
                // The cost as Σ r² of the same residuals LM sees, so every solver reports the
                // same number at the same θ.
                let r = self.weights[o].sqrt() * s * (y_hat[o] - record.y[o]);
                cost += r * r;
                y_bar[o] = 2.0 * self.weights[o] * s * e;
            }
            self.plant.step_vjp(
                &record.x_start,
                &record.u,
                theta,
                &zeros_x,
                &y_bar,
                &mut x_bar,
                &mut u_bar,
                &mut theta_bar,
            )?;
            self.evaluations += 1;
            self.gradients += 1;
            for (g, t) in grad.iter_mut().zip(&theta_bar) {
                *g += t;
            }
        }
        if let Some((theta_bar, lambda)) = &self.prior {
            if *lambda > 0.0 {
                let sl = lambda.sqrt();
                for i in 0..ntheta {
                    let d = theta[i] - theta_bar[i];
                    let r = sl * d;
                    cost += r * r;
                    grad[i] += 2.0 * lambda * d;
                }
            }
        }
        Ok(cost)
    }

    /// The Jacobian of [`Estimator::residuals`] w.r.t. θ (rows × ntheta, row-major).
    fn jacobian(&mut self, theta: &[f64]) -> Result<DMatrix<f64>> {
        let Dims { nx, nu, ny, ntheta } = self.dims;
        let s = self.options.output_scale;
        let window = self.window();
        let prior_rows = match &self.prior {
            Some((_, l)) if *l > 0.0 => ntheta,
            _ => 0,
        };
        let mut jac = DMatrix::<f64>::zeros(window.len() * ny + prior_rows, ntheta);
        let use_jvp = ntheta < ny && self.has_jvp != Some(false);
        let (zeros_x, mut x_bar, mut u_bar) = (vec![0.0; nx], vec![0.0; nx], vec![0.0; nu]);
        let (mut theta_bar, mut y_bar) = (vec![0.0; ntheta], vec![0.0; ny]);
        let (zeros_u, mut theta_dot) = (vec![0.0; nu], vec![0.0; ntheta]);
        let (mut x_next_dot, mut y_dot) = (vec![0.0; nx], vec![0.0; ny]);
        for (row_block, k) in window.clone().enumerate() {
            let record = &self.records[k];
            let mut done = false;
            if use_jvp {
                for i in 0..ntheta {
                    theta_dot.fill(0.0);
                    theta_dot[i] = 1.0;
                    match self.plant.step_jvp(
                        &record.x_start,
                        &record.u,
                        theta,
                        &zeros_x,
                        &zeros_u,
                        &theta_dot,
                        &mut x_next_dot,
                        &mut y_dot,
                    ) {
                        Ok(()) => {
                            self.has_jvp = Some(true);
                            for o in 0..ny {
                                jac[(row_block * ny + o, i)] =
                                    self.weights[o].sqrt() * s * y_dot[o];
                            }
                        }
                        Err(Error::Unsupported(_)) => {
                            self.has_jvp = Some(false);
                            break;
                        }
                        Err(e) => return Err(e),
                    }
                }
                done = self.has_jvp == Some(true);
            }
            if !done {
                for o in 0..ny {
                    y_bar.fill(0.0);
                    y_bar[o] = 1.0;
                    self.plant.step_vjp(
                        &record.x_start,
                        &record.u,
                        theta,
                        &zeros_x,
                        &y_bar,
                        &mut x_bar,
                        &mut u_bar,
                        &mut theta_bar,
                    )?;
                    for i in 0..ntheta {
                        jac[(row_block * ny + o, i)] = self.weights[o].sqrt() * s * theta_bar[i];
                    }
                }
            }
            self.gradients += 1;
        }
        if prior_rows > 0 {
            let sl = self.prior.as_ref().map(|(_, l)| l.sqrt()).unwrap_or(0.0);
            for i in 0..ntheta {
                jac[(window.len() * ny + i, i)] = sl;
            }
        }
        Ok(jac)
    }

    /// The fitted loss at θ: Σ r² of [`Estimator::residuals`] over the window (the number every
    /// solver reports as `final_loss`).
    pub fn loss(&mut self, theta: &[f64]) -> Result<f64> {
        check_vector("estimator loss: theta", theta, self.dims.ntheta)?;
        if self.records.is_empty() {
            return Err(Error::InvalidArgument(
                "estimator loss: the window is empty (push records first)".into(),
            ));
        }
        Ok(sum_of_squares(&self.residuals(theta)?))
    }

    /// Runs the configured solver from `theta` (the starting guess) and writes the estimate back.
    pub fn estimate(&mut self, theta: &mut [f64]) -> Result<SolveInfo> {
        let start = Instant::now();
        let deadline = Deadline::after(start, self.options.time_limit_s);
        check_vector("estimate: theta", theta, self.dims.ntheta)?;
        if self.records.is_empty() {
            return Err(Error::InvalidArgument(
                "estimate: the window is empty (push records first)".into(),
            ));
        }
        for (i, r) in self.reparameterization.iter().enumerate() {
            if *r == Reparameterization::Log && theta[i] <= 0.0 {
                return Err(Error::InvalidArgument(format!(
                    "estimate: theta[{i}] = {} must be > 0 under a log parameterisation",
                    theta[i]
                )));
            }
        }
        self.loss_history.clear();
        self.evaluations = 0;
        self.gradients = 0;
        let (lo, hi) = self.phi_box();
        let phi: Vec<f64> = theta
            .iter()
            .zip(&self.reparameterization)
            .enumerate()
            .map(|(i, (t, r))| r.to_phi(*t).clamp(lo[i], hi[i]))
            .collect();
        let n = phi.len();
        let max_iterations = self.options.max_iterations;
        let tolerance = self.options.tolerance;
        let rates = vec![self.options.learning_rate; n];
        let solution = {
            let mut fit = PhiFit { estimator: self };
            match fit.estimator.options.solver {
                // The paper's estimators: Adam steps (accelerator) or plain gradient steps
                // (swimmer) in φ, each projected onto the box.
                EstimatorSolver::Adam | EstimatorSolver::GradientDescent => {
                    let step = if fit.estimator.options.solver == EstimatorSolver::Adam {
                        StepRule::Adam(AdamParameters::default())
                    } else {
                        StepRule::Gradient
                    };
                    let options = FirstOrderOptions {
                        step,
                        mode: ProjectionMode::Iterate,
                        rates,
                        max_iterations,
                        tolerance,
                        deadline,
                    };
                    let mut bounds = BoxBounds::new(lo, hi);
                    projected_first_order(&mut fit, &mut bounds, phi, &options)?
                }
                EstimatorSolver::LevenbergMarquardt => {
                    let options = LevenbergMarquardtOptions {
                        lower: lo,
                        upper: hi,
                        max_iterations,
                        tolerance,
                        deadline,
                    };
                    levenberg_marquardt(&mut fit, &phi, &options)?
                }
            }
        };
        self.loss_history = solution.history;
        theta.copy_from_slice(&self.theta_of(&solution.x));
        Ok(SolveInfo {
            status: solution.termination.into(),
            iterations: solution.iterations,
            loss_evaluations: self.evaluations,
            gradient_evaluations: self.gradients,
            final_loss: solution.loss,
            optimality: solution.optimality,
            solve_time_s: start.elapsed().as_secs_f64(),
            max_constraint_violation: 0.0,
        })
    }

    /// Asymptotic standard errors of θ at `theta` (Gauss–Newton covariance σ² (JᵀJ)⁻¹ of the data
    /// rows, σ² = SSR / (m − p)). Needs more residuals than parameters.
    pub fn standard_errors(&mut self, theta: &[f64]) -> Result<Vec<f64>> {
        check_vector("standard errors: theta", theta, self.dims.ntheta)?;
        let saved = self.prior.take();
        let result = (|| {
            let r = self.residuals(theta)?;
            let jac = self.jacobian(theta)?;
            let (m, p) = (r.len(), self.dims.ntheta);
            if m <= p {
                return Err(Error::InvalidArgument(format!(
                    "standard errors need more residuals ({m}) than parameters ({p})"
                )));
            }
            let sigma2 = sum_of_squares(&r) / (m - p) as f64;
            let inv = (jac.transpose() * &jac)
                .try_inverse()
                .ok_or_else(|| Error::Numerical("standard errors: JᵀJ is singular".into()))?;
            Ok((0..p).map(|i| (sigma2 * inv[(i, i)]).sqrt()).collect())
        })();
        self.prior = saved;
        result
    }
}

/// Windowed estimation as `optim` sees it: the loss over φ (θ = T(φ)), with its gradient by one
/// VJP per record and its stacked residuals for Levenberg–Marquardt.
struct PhiFit<'a> {
    estimator: &'a mut Estimator,
}

impl Problem for PhiFit<'_> {
    fn loss(&mut self, phi: &[f64]) -> Result<f64> {
        let theta = self.estimator.theta_of(phi);
        Ok(sum_of_squares(&self.estimator.residuals(&theta)?))
    }

    fn loss_and_gradient(&mut self, phi: &[f64], gradient: &mut [f64]) -> Result<f64> {
        let theta = self.estimator.theta_of(phi);
        let mut grad_theta = vec![0.0; phi.len()];
        let cost = self.estimator.cost_and_gradient(&theta, &mut grad_theta)?;
        for i in 0..phi.len() {
            gradient[i] = grad_theta[i] * self.estimator.reparameterization[i].derivative(phi[i]);
        }
        Ok(cost)
    }
}

impl LeastSquares for PhiFit<'_> {
    fn residuals(&mut self, phi: &[f64]) -> Result<Vec<f64>> {
        let theta = self.estimator.theta_of(phi);
        self.estimator.residuals(&theta)
    }

    fn jacobian(&mut self, phi: &[f64]) -> Result<DMatrix<f64>> {
        let theta = self.estimator.theta_of(phi);
        let mut jac = self.estimator.jacobian(&theta)?;
        // Chain rule into φ: column i times dθ_i/dφ_i.
        for i in 0..phi.len() {
            let d = self.estimator.reparameterization[i].derivative(phi[i]);
            jac.column_mut(i).scale_mut(d);
        }
        Ok(jac)
    }
}
