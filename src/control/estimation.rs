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

use faer::linalg::solvers::DenseSolveCore;
use faer::{Mat, Side};

use crate::control::identifiability::{diagnose, Diagnostics};
use crate::control::SolveInfo;
use crate::core::plant::{step_each, step_jvp_each, Dims, JvpJob, Plant, StepJob};
use crate::core::snapshot::{
    malformed, open, plant_fingerprint, Fingerprint, SnapshotKind, Writer,
};
use crate::error::{check_len, check_vector, Error, Result};
use crate::optim::adam::AdamParameters;
use crate::optim::first_order::{
    projected_first_order, FirstOrderOptions, ProjectionMode, StepRule,
};
use crate::optim::levenberg_marquardt::{
    levenberg_marquardt, sum_of_squares, LeastSquares, LevenbergMarquardtOptions,
};
use crate::optim::problem::{validate_time_limit, BoxBounds, Deadline, Problem, Solution};

/// Records handed to the plant per call ([`Plant::step_many`], [`Plant::step_jvp_many`]): the
/// buffers of one call hold this many states, however long an expanding window grows.
const RECORDS_PER_CALL: usize = 64;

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

/// One control step: where it started, the input applied, what was measured. Masked outputs
/// (`valid[o] == false`: a retracted screen, a dead probe) are stored as 0 and contribute nothing.
struct Record {
    x_start: Vec<f64>,
    u: Vec<f64>,
    y: Vec<f64>,
    valid: Vec<bool>,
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
    /// Whether estimates may run on the plant's record batch ([`Plant::batch_prepare`]).
    record_batching: bool,
    /// Whether a gradient may come from forward-mode runs when θ has one entry
    /// ([`Estimator::set_gradient_by_jvp`]).
    gradient_by_jvp: bool,
    /// Whether the estimate in progress runs on it (the plant accepted the window).
    batched: bool,
    /// The batch's outputs, their cotangents and its Jacobian, window-major.
    batch_y: Vec<f64>,
    batch_y_bar: Vec<f64>,
    batch_jacobian: Vec<f64>,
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
            record_batching: true,
            gradient_by_jvp: true,
            batched: false,
            batch_y: vec![],
            batch_y_bar: vec![],
            batch_jacobian: vec![],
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
        self.push_masked(x_start, u, y, None)
    }

    /// Adds one record whose outputs may be partly missing, as [`crate::control::mhe::Mhe::push`]
    /// does: `valid` (one flag per output, None = all valid) masks readings that do not exist; a
    /// masked output contributes nothing to the fit (its residual and Jacobian row are zero) and
    /// may hold anything, NaN included; a valid one must be finite.
    pub fn push_masked(
        &mut self,
        x_start: &[f64],
        u: &[f64],
        y: &[f64],
        valid: Option<&[bool]>,
    ) -> Result<()> {
        let ny = self.dims.ny;
        check_vector("estimator push: x_start", x_start, self.dims.nx)?;
        check_vector("estimator push: u", u, self.dims.nu)?;
        check_len("estimator push: y", y, ny)?;
        let valid = match valid {
            None => vec![true; ny],
            Some(mask) if mask.len() == ny => mask.to_vec(),
            Some(mask) => {
                return Err(Error::LengthMismatch(format!(
                    "estimator push: the mask has {} flags, expected ny = {ny}",
                    mask.len()
                )))
            }
        };
        if let Some(o) = (0..ny).find(|&o| valid[o] && !y[o].is_finite()) {
            return Err(Error::NonFinite(format!(
                "estimator push: y[{o}] is {} (mask a missing reading instead)",
                y[o]
            )));
        }
        let y = y
            .iter()
            .zip(&valid)
            .map(|(&v, &ok)| if ok { v } else { 0.0 })
            .collect();
        if self.records.len() == self.options.capacity {
            self.records.pop_front();
        }
        self.records.push_back(Record {
            x_start: x_start.to_vec(),
            u: u.to_vec(),
            y,
            valid,
        });
        Ok(())
    }

    /// Whether estimates run on the plant's record batch where the plant offers one (on by
    /// default): the window's records are handed to the plant once per estimate and every
    /// iteration evaluates them together ([`Plant::batch_prepare`]; the beamline's, when θ is
    /// only beam keys), and the records' forward and forward-mode runs go to the plant in one
    /// call ([`Plant::step_many`], [`Plant::step_jvp_many`]; the swimmer with
    /// `side_by_side_records` in its config runs them side by side on its pool). Off, every
    /// evaluation is one [`Plant::step`] per record, one after another. The results agree to
    /// rounding (the swimmer's: to the bit).
    pub fn set_record_batching(&mut self, on: bool) {
        self.record_batching = on;
    }

    /// Whether the first-order solvers (Adam, gradient descent) take the loss's gradient from
    /// one JVP per record when θ has a single entry and the plant has a JVP (on by default);
    /// off, or with more entries, it is one forward run and one VJP per record. With one
    /// parameter the JVP is the whole derivative, and a forward-mode run costs less than a
    /// forward run followed by a reverse sweep (the swimmer at 256²: ≈ 2.4 forward runs against
    /// ≈ 3.5, and no checkpoints). The loss is the same to the bit (the JVP's value parts are
    /// the forward run's), the gradient the same to rounding.
    pub fn set_gradient_by_jvp(&mut self, on: bool) {
        self.gradient_by_jvp = on;
    }

    /// Hands the window to the plant as a record batch, if batching is on and the plant
    /// accepts it; sizes the batch buffers.
    fn prepare_batch(&mut self, theta: &[f64]) -> Result<bool> {
        if !self.record_batching {
            return Ok(false);
        }
        let window = self.window();
        let x_starts: Vec<&[f64]> = window
            .clone()
            .map(|k| self.records[k].x_start.as_slice())
            .collect();
        let inputs: Vec<&[f64]> = window
            .clone()
            .map(|k| self.records[k].u.as_slice())
            .collect();
        if !self.plant.batch_prepare(&x_starts, &inputs, theta)? {
            return Ok(false);
        }
        let n = window.len();
        self.batch_y.resize(n * self.dims.ny, 0.0);
        self.batch_y_bar.resize(n * self.dims.ny, 0.0);
        self.batch_jacobian
            .resize(n * self.dims.ny * self.dims.ntheta, 0.0);
        Ok(true)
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
        if self.batched {
            // A failing batch evaluation is redone record by record, which reports the
            // failure as every evaluation does (with its record).
            if let Ok(r) = self.batch_residuals(theta) {
                return Ok(r);
            }
        }
        let Dims { nx, ny, .. } = self.dims;
        let window = self.window();
        let mut r = Vec::with_capacity(window.len() * ny + self.dims.ntheta);
        // The records in groups, each group in one call: a plant with workers runs them side
        // by side. (Strides of at least 1, so that a static plant's empty x_next still chunks.)
        let (x_stride, y_stride) = (nx.max(1), ny.max(1));
        let group_len = window.len().min(RECORDS_PER_CALL);
        let mut x_next = vec![0.0; group_len * x_stride];
        let mut y_hat = vec![0.0; group_len * y_stride];
        for group in window.clone().step_by(RECORDS_PER_CALL) {
            let group = group..(group + RECORDS_PER_CALL).min(window.end);
            let mut jobs: Vec<StepJob> = self
                .records
                .range(group.clone())
                .zip(x_next.chunks_mut(x_stride))
                .zip(y_hat.chunks_mut(y_stride))
                .map(|((record, x_next), y)| StepJob {
                    x: &record.x_start,
                    u: &record.u,
                    theta,
                    x_next: &mut x_next[..nx],
                    y: &mut y[..ny],
                })
                .collect();
            let run = if self.record_batching {
                self.plant.step_many(&mut jobs)
            } else {
                step_each(self.plant.as_mut(), &mut jobs)
            };
            run.map_err(|(j, e)| e.context(&format!("estimator record {}", group.start + j)))?;
            drop(jobs);
            self.evaluations += group.len();
            for (k, y_hat) in group.zip(y_hat.chunks_exact(y_stride)) {
                self.push_record_residuals(k, &y_hat[..ny], &mut r);
            }
        }
        self.push_prior_residuals(theta, &mut r);
        Ok(r)
    }

    /// [`Estimator::residuals`] on the record batch.
    fn batch_residuals(&mut self, theta: &[f64]) -> Result<Vec<f64>> {
        let ny = self.dims.ny;
        self.plant.batch_outputs(theta, &mut self.batch_y)?;
        let window = self.window();
        self.evaluations += window.len();
        let mut r = Vec::with_capacity(self.batch_y.len() + self.dims.ntheta);
        for (k, y_hat) in window.zip(self.batch_y.chunks_exact(ny)) {
            self.push_record_residuals(k, y_hat, &mut r);
        }
        self.push_prior_residuals(theta, &mut r);
        Ok(r)
    }

    /// Record k's weighted residuals at its prediction ŷ onto `r` (0 where an output is masked).
    fn push_record_residuals(&self, k: usize, y_hat: &[f64], r: &mut Vec<f64>) {
        let s = self.options.output_scale;
        let record = &self.records[k];
        for (o, &y_hat) in y_hat.iter().enumerate() {
            r.push(if record.valid[o] {
                self.weights[o].sqrt() * s * (y_hat - record.y[o])
            } else {
                0.0
            });
        }
    }

    fn push_prior_residuals(&self, theta: &[f64], r: &mut Vec<f64>) {
        if let Some((theta_bar, lambda)) = &self.prior {
            if *lambda > 0.0 {
                let sl = lambda.sqrt();
                r.extend(theta.iter().zip(theta_bar).map(|(t, b)| sl * (t - b)));
            }
        }
    }

    /// The prior's share of the cost, added into `cost` and `grad`.
    fn add_prior(&self, theta: &[f64], cost: &mut f64, grad: &mut [f64]) {
        if let Some((theta_bar, lambda)) = &self.prior {
            if *lambda > 0.0 {
                let sl = lambda.sqrt();
                for i in 0..theta.len() {
                    let d = theta[i] - theta_bar[i];
                    let r = sl * d;
                    *cost += r * r;
                    grad[i] += 2.0 * lambda * d;
                }
            }
        }
    }

    /// [`Estimator::cost_and_gradient`] on the record batch: the plant sums the records' θ̄.
    fn batch_cost_and_gradient(&mut self, theta: &[f64], grad: &mut [f64]) -> Result<f64> {
        let ny = self.dims.ny;
        let s = self.options.output_scale;
        self.plant.batch_outputs(theta, &mut self.batch_y)?;
        let window = self.window();
        let mut cost = 0.0;
        let blocks = self
            .batch_y
            .chunks_exact(ny)
            .zip(self.batch_y_bar.chunks_exact_mut(ny));
        for (k, (y_hat, y_bar)) in window.clone().zip(blocks) {
            let record = &self.records[k];
            for o in 0..ny {
                if !record.valid[o] {
                    y_bar[o] = 0.0;
                    continue;
                }
                let e = s * (y_hat[o] - record.y[o]);
                let r = self.weights[o].sqrt() * s * (y_hat[o] - record.y[o]);
                cost += r * r;
                y_bar[o] = 2.0 * self.weights[o] * s * e;
            }
        }
        self.plant.batch_vjp_theta(theta, &self.batch_y_bar, grad)?;
        self.evaluations += window.len();
        self.gradients += window.len();
        self.add_prior(theta, &mut cost, grad);
        Ok(cost)
    }

    /// Cost and its gradient w.r.t. θ: by one JVP per record when θ has one entry (see
    /// [`Estimator::set_gradient_by_jvp`]), otherwise by one VJP per record.
    fn cost_and_gradient(&mut self, theta: &[f64], grad: &mut [f64]) -> Result<f64> {
        if self.batched {
            // As in `residuals`: a failure is reported by the record-by-record path.
            if let Ok(cost) = self.batch_cost_and_gradient(theta, grad) {
                return Ok(cost);
            }
        }
        if let Some(cost) = self.cost_and_gradient_by_jvp(theta, grad)? {
            return Ok(cost);
        }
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
                if !record.valid[o] {
                    y_bar[o] = 0.0;
                    continue;
                }
                let e = s * (y_hat[o] - record.y[o]);
                // The cost as Σ r² of the same residuals LM sees, so every solver reports the
                // same number at the same θ.
                let r = self.weights[o].sqrt() * s * (y_hat[o] - record.y[o]);
                cost += r * r;
                y_bar[o] = 2.0 * self.weights[o] * s * e;
            }
            self.plant.step_vjp_theta(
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
        self.add_prior(theta, &mut cost, grad);
        Ok(cost)
    }

    /// [`Estimator::cost_and_gradient`] from the records' JVPs along the one parameter: the
    /// data rows r and their Jacobian J (the same rows Levenberg–Marquardt sees), cost Σ r²,
    /// gradient 2 Jᵀr. None where θ has more entries, the option is off, or the plant turns
    /// out to have no JVP (remembered; the caller then takes VJPs).
    fn cost_and_gradient_by_jvp(&mut self, theta: &[f64], grad: &mut [f64]) -> Result<Option<f64>> {
        if !(self.gradient_by_jvp && self.dims.ntheta == 1 && self.has_jvp != Some(false)) {
            return Ok(None);
        }
        let rows = self.window().len() * self.dims.ny;
        let mut jac = Mat::<f64>::zeros(rows, 1);
        let mut r = Vec::with_capacity(rows);
        if !self.jvp_rows(theta, &mut jac, Some(&mut r))? {
            return Ok(None);
        }
        self.gradients += self.window().len();
        // The sums in record order, as `cost_and_gradient` adds them (the same cost bits).
        let mut cost = 0.0;
        grad[0] = 0.0;
        for (k, r) in r.iter().enumerate() {
            cost += r * r;
            grad[0] += 2.0 * r * jac[(k, 0)];
        }
        self.add_prior(theta, &mut cost, grad);
        Ok(Some(cost))
    }

    /// [`Estimator::jacobian`] on the record batch (the plant's ∂y/∂θ of every record at once).
    fn batch_jacobian(&mut self, theta: &[f64]) -> Result<Mat<f64>> {
        let Dims { ny, ntheta, .. } = self.dims;
        let s = self.options.output_scale;
        let window = self.window();
        let prior_rows = match &self.prior {
            Some((_, l)) if *l > 0.0 => ntheta,
            _ => 0,
        };
        self.plant
            .batch_jacobian_theta(theta, &mut self.batch_jacobian)?;
        let mut jac = Mat::<f64>::zeros(window.len() * ny + prior_rows, ntheta);
        for (row_block, k) in window.clone().enumerate() {
            for o in (0..ny).filter(|&o| self.records[k].valid[o]) {
                let row = (row_block * ny + o) * ntheta;
                for i in 0..ntheta {
                    jac[(row_block * ny + o, i)] =
                        self.weights[o].sqrt() * s * self.batch_jacobian[row + i];
                }
            }
        }
        self.gradients += window.len();
        if prior_rows > 0 {
            let sl = self.prior.as_ref().map(|(_, l)| l.sqrt()).unwrap_or(0.0);
            for i in 0..ntheta {
                jac[(window.len() * ny + i, i)] = sl;
            }
        }
        Ok(jac)
    }

    /// The Jacobian of [`Estimator::residuals`] w.r.t. θ (rows × ntheta, row-major).
    fn jacobian(&mut self, theta: &[f64]) -> Result<Mat<f64>> {
        Ok(self.jacobian_rows(theta, false)?.0)
    }

    /// [`Estimator::residuals`] and [`Estimator::jacobian`] at θ. Where the Jacobian is
    /// assembled by JVPs, the first direction's run also gives each record's outputs
    /// ([`crate::Plant::step_jvp_with_value`]), and the residuals cost no forward runs of their
    /// own; otherwise they are evaluated as usual, first.
    fn residuals_and_jacobian(&mut self, theta: &[f64]) -> Result<(Vec<f64>, Mat<f64>)> {
        if self.batched || !self.assembles_by_jvp() {
            let r = self.residuals(theta)?;
            return Ok((r, self.jacobian(theta)?));
        }
        match self.jacobian_rows(theta, true)? {
            (jac, Some(r)) => Ok((r, jac)),
            (jac, None) => Ok((self.residuals(theta)?, jac)),
        }
    }

    /// Whether [`Estimator::jacobian`] takes JVPs (fewer parameters than outputs, and a plant
    /// not yet found to lack them).
    fn assembles_by_jvp(&self) -> bool {
        self.dims.ntheta < self.dims.ny && self.has_jvp != Some(false)
    }

    /// The Jacobian, and with `with_residuals` the residuals from the JVPs' value parts (None
    /// where the Jacobian was not assembled by JVPs).
    fn jacobian_rows(
        &mut self,
        theta: &[f64],
        with_residuals: bool,
    ) -> Result<(Mat<f64>, Option<Vec<f64>>)> {
        if self.batched {
            if let Ok(jac) = self.batch_jacobian(theta) {
                return Ok((jac, None));
            }
        }
        let Dims { nx, nu, ny, ntheta } = self.dims;
        let s = self.options.output_scale;
        let window = self.window();
        let prior_rows = match &self.prior {
            Some((_, l)) if *l > 0.0 => ntheta,
            _ => 0,
        };
        let mut jac = Mat::<f64>::zeros(window.len() * ny + prior_rows, ntheta);
        let mut residuals = (with_residuals && self.assembles_by_jvp()).then(Vec::new);
        let by_jvp =
            self.assembles_by_jvp() && self.jvp_rows(theta, &mut jac, residuals.as_mut())?;
        if !by_jvp {
            residuals = None;
            let (zeros_x, mut x_bar, mut u_bar) = (vec![0.0; nx], vec![0.0; nx], vec![0.0; nu]);
            let (mut theta_bar, mut y_bar) = (vec![0.0; ntheta], vec![0.0; ny]);
            for (row_block, k) in window.clone().enumerate() {
                let record = &self.records[k];
                for o in (0..ny).filter(|&o| record.valid[o]) {
                    y_bar.fill(0.0);
                    y_bar[o] = 1.0;
                    self.plant.step_vjp_theta(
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
        }
        self.gradients += window.len();
        if prior_rows > 0 {
            let sl = self.prior.as_ref().map(|(_, l)| l.sqrt()).unwrap_or(0.0);
            for i in 0..ntheta {
                jac[(window.len() * ny + i, i)] = sl;
            }
        }
        if let Some(r) = residuals.as_mut() {
            self.push_prior_residuals(theta, r);
        }
        Ok((jac, residuals))
    }

    /// The data rows of the Jacobian by one JVP per record and parameter, every run handed to
    /// the plant at once ([`Plant::step_jvp_many`]: a plant with workers runs them side by
    /// side); with `residuals`, also the records' residuals from the first direction's value
    /// parts. `Ok(false)`: the plant has no JVP (remembered; the caller takes VJPs).
    fn jvp_rows(
        &mut self,
        theta: &[f64],
        jac: &mut Mat<f64>,
        mut residuals: Option<&mut Vec<f64>>,
    ) -> Result<bool> {
        let window = self.window();
        let records_per_call = (RECORDS_PER_CALL / self.dims.ntheta.max(1)).max(1);
        for group in window.clone().step_by(records_per_call) {
            let group = group..(group + records_per_call).min(window.end);
            let row_block = group.start - window.start;
            if !self.jvp_rows_of(theta, group, row_block, jac, residuals.as_deref_mut())? {
                return Ok(false);
            }
        }
        self.has_jvp = Some(true);
        Ok(true)
    }

    /// [`Estimator::jvp_rows`] for the records `group`, whose rows start at block `row_block`.
    fn jvp_rows_of(
        &mut self,
        theta: &[f64],
        group: std::ops::Range<usize>,
        row_block: usize,
        jac: &mut Mat<f64>,
        residuals: Option<&mut Vec<f64>>,
    ) -> Result<bool> {
        let Dims { nx, nu, ny, ntheta } = self.dims;
        let s = self.options.output_scale;
        let runs = group.len() * ntheta;
        let with_value = residuals.is_some();
        let (x_stride, y_stride) = (nx.max(1), ny.max(1));
        let (zeros_x, zeros_u) = (vec![0.0; nx], vec![0.0; nu]);
        let directions: Vec<Vec<f64>> = (0..ntheta)
            .map(|i| {
                (0..ntheta)
                    .map(|j| if i == j { 1.0 } else { 0.0 })
                    .collect()
            })
            .collect();
        let mut x_next_dot = vec![0.0; runs * x_stride];
        let mut y_dot = vec![0.0; runs * y_stride];
        let values = if with_value { group.len() } else { 0 };
        let mut x_next = vec![0.0; values * x_stride];
        let mut y_hat = vec![0.0; values * y_stride];
        let mut value_slots = x_next.chunks_mut(x_stride).zip(y_hat.chunks_mut(y_stride));
        let mut tangent_slots = x_next_dot
            .chunks_mut(x_stride)
            .zip(y_dot.chunks_mut(y_stride));
        let mut jobs = Vec::with_capacity(runs);
        for record in self.records.range(group.clone()) {
            for (i, direction) in directions.iter().enumerate() {
                let (x_next_dot, y_dot) = tangent_slots.next().expect("one slot per run");
                let value = (i == 0 && with_value).then(|| {
                    let (x_next, y) = value_slots.next().expect("one slot per record");
                    (&mut x_next[..nx], &mut y[..ny])
                });
                jobs.push(JvpJob {
                    x: &record.x_start,
                    u: &record.u,
                    theta,
                    x_dot: &zeros_x,
                    u_dot: &zeros_u,
                    theta_dot: direction,
                    x_next_dot: &mut x_next_dot[..nx],
                    y_dot: &mut y_dot[..ny],
                    value,
                });
            }
        }
        let run = if self.record_batching {
            self.plant.step_jvp_many(&mut jobs)
        } else {
            step_jvp_each(self.plant.as_mut(), &mut jobs)
        };
        match run {
            Ok(()) => {}
            Err((_, Error::Unsupported(_))) => {
                self.has_jvp = Some(false);
                return Ok(false);
            }
            Err((j, e)) => {
                return Err(e.context(&format!("estimator record {}", group.start + j / ntheta)))
            }
        }
        drop(jobs);
        for (b, k) in group.clone().enumerate() {
            let record = &self.records[k];
            for i in 0..ntheta {
                let run = b * ntheta + i;
                let y_dot = &y_dot[run * y_stride..run * y_stride + ny];
                for o in 0..ny {
                    jac[((row_block + b) * ny + o, i)] = if record.valid[o] {
                        self.weights[o].sqrt() * s * y_dot[o]
                    } else {
                        0.0
                    };
                }
            }
        }
        if let Some(r) = residuals {
            // As in `residuals`, from the same bits of ŷ.
            self.evaluations += group.len();
            for (k, y_hat) in group.zip(y_hat.chunks_exact(y_stride)) {
                self.push_record_residuals(k, &y_hat[..ny], r);
            }
        }
        Ok(true)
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
        let theta_start = self.theta_of(&phi);
        // A window the plant cannot batch (or fails to: its records are then evaluated one by
        // one, which reports the failure as usual) runs record by record.
        self.batched = self.prepare_batch(&theta_start).unwrap_or(false);
        let result = self.solve_from(phi, lo, hi, deadline);
        self.batched = false;
        let solution = result?;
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

    /// The configured solver from φ in the box [lo, hi].
    fn solve_from(
        &mut self,
        phi: Vec<f64>,
        lo: Vec<f64>,
        hi: Vec<f64>,
        deadline: Deadline,
    ) -> Result<Solution> {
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
        Ok(solution)
    }

    /// Asymptotic standard errors of θ at `theta` (Gauss–Newton covariance σ² (JᵀJ)⁻¹ of the data
    /// rows, σ² = SSR / (m − p)). Needs more residuals than parameters.
    pub fn standard_errors(&mut self, theta: &[f64]) -> Result<Vec<f64>> {
        check_vector("standard errors: theta", theta, self.dims.ntheta)?;
        let saved = self.prior.take();
        let result = (|| {
            let r = self.residuals(theta)?;
            let jac = self.jacobian(theta)?;
            // Masked readings are zero rows: they are not observations.
            let m = self
                .window()
                .map(|k| self.records[k].valid.iter().filter(|v| **v).count())
                .sum::<usize>();
            let p = self.dims.ntheta;
            if m <= p {
                return Err(Error::InvalidArgument(format!(
                    "standard errors need more residuals ({m}) than parameters ({p})"
                )));
            }
            let sigma2 = sum_of_squares(&r) / (m - p) as f64;
            let jtj = jac.transpose() * &jac;
            if jtj
                .col_iter()
                .flat_map(|c| c.iter())
                .any(|v| !v.is_finite())
            {
                return Err(Error::Numerical(
                    "standard errors (se): JᵀJ is not finite (the scaled residuals overflow)"
                        .into(),
                ));
            }
            let inv = jtj
                .llt(Side::Lower)
                .map_err(|_| Error::Numerical("standard errors (se): JᵀJ is singular".into()))?
                .inverse();
            Ok((0..p).map(|i| (sigma2 * inv[(i, i)]).sqrt()).collect())
        })();
        self.prior = saved;
        result
    }
}

impl Estimator {
    /// The data rows' Jacobian J_θ and sum of squared residuals at θ, the prior left out (its
    /// rows are information from outside the window).
    fn data_jacobian(
        &mut self,
        what: &str,
        theta: &[f64],
    ) -> Result<(nalgebra::DMatrix<f64>, f64)> {
        check_vector(&format!("{what}: theta"), theta, self.dims.ntheta)?;
        if self.records.is_empty() {
            return Err(Error::InvalidArgument(format!(
                "{what}: the window is empty (push records first)"
            )));
        }
        let saved = self.prior.take();
        let result = (|| {
            let r = self.residuals(theta)?;
            // The p × p analysis (crate::control::identifiability) works on nalgebra's
            // matrices; the Jacobian is built on faer as the solvers use it.
            let jac = self.jacobian(theta)?;
            let jac = nalgebra::DMatrix::from_fn(jac.nrows(), jac.ncols(), |i, j| jac[(i, j)]);
            Ok((jac, sum_of_squares(&r)))
        })();
        self.prior = saved;
        result
    }

    /// The Gauss–Newton information matrix F_θ = J_θᵀ J_θ of the window at θ (ntheta × ntheta),
    /// J_θ the Jacobian of the weighted residuals √w s (ŷ − y) w.r.t. θ itself (not φ), the prior
    /// rows left out. Costs one Jacobian (one JVP per parameter or one VJP per output, per record).
    pub fn information(&mut self, theta: &[f64]) -> Result<nalgebra::DMatrix<f64>> {
        let (jac, _) = self.data_jacobian("estimator information", theta)?;
        Ok(jac.transpose() * jac)
    }

    /// Identifiability of θ at `theta` from the window: F_θ, its eigenvalues, condition number,
    /// standard errors (as [`Estimator::standard_errors`]), correlations, and F in the search
    /// variable φ ([`crate::control::identifiability`]). Needs more residuals than parameters.
    /// A singular F is not an error: it is what the diagnostics are for.
    pub fn diagnostics(&mut self, theta: &[f64]) -> Result<Diagnostics> {
        let (jac, ssr) = self.data_jacobian("estimator diagnostics", theta)?;
        let (m, p) = jac.shape();
        if m <= p {
            return Err(Error::InvalidArgument(format!(
                "estimator diagnostics need more residuals ({m}) than parameters ({p})"
            )));
        }
        let mut dtheta_dphi = Vec::with_capacity(p);
        for (i, r) in self.reparameterization.iter().enumerate() {
            if *r == Reparameterization::Log && theta[i] <= 0.0 {
                return Err(Error::InvalidArgument(format!(
                    "estimator diagnostics: theta[{i}] = {} must be > 0 under a log \
                     parameterisation",
                    theta[i]
                )));
            }
            dtheta_dphi.push(r.derivative(r.to_phi(theta[i])));
        }
        Ok(diagnose(&jac, ssr, &dtheta_dphi))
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

    fn jacobian(&mut self, phi: &[f64]) -> Result<Mat<f64>> {
        let theta = self.estimator.theta_of(phi);
        let jac = self.estimator.jacobian(&theta)?;
        Ok(self.to_phi_columns(phi, jac))
    }

    fn residuals_and_jacobian(&mut self, phi: &[f64]) -> Result<(Vec<f64>, Mat<f64>)> {
        let theta = self.estimator.theta_of(phi);
        let (r, jac) = self.estimator.residuals_and_jacobian(&theta)?;
        Ok((r, self.to_phi_columns(phi, jac)))
    }
}

impl PhiFit<'_> {
    /// The chain rule into φ: column i of a Jacobian in θ times dθ_i/dφ_i.
    fn to_phi_columns(&self, phi: &[f64], mut jac: Mat<f64>) -> Mat<f64> {
        for i in 0..phi.len() {
            let d = self.estimator.reparameterization[i].derivative(phi[i]);
            for row in 0..jac.nrows() {
                jac[(row, i)] *= d;
            }
        }
        jac
    }
}

/// Save and restore (see [`crate::core::snapshot`]). Saved: every record held (with its mask),
/// the window W, the box, the prior, the output weights, the reparameterisation, the loss
/// history and whether the plant was found to have a JVP (it picks how the Jacobian is
/// assembled). θ itself is the caller's (passed to every estimate); the solvers start afresh
/// each estimate. The options other than the window must match.
impl Estimator {
    fn snapshot_fingerprints(&self) -> (u64, u64) {
        let mut fixed = self.options.clone();
        fixed.window = 0; // changes at run time (`set_window`): saved, not fingerprinted
        let setup = Fingerprint::new().str(&format!("{fixed:?}")).finish();
        (plant_fingerprint(self.plant.as_ref()), setup)
    }

    /// The estimator's run-time state as a versioned, checksummed blob.
    pub fn save(&self) -> Vec<u8> {
        let mut w = Writer::new();
        w.usize(self.options.window);
        w.f64s(&self.theta_min);
        w.f64s(&self.theta_max);
        match &self.prior {
            None => w.bool(false),
            Some((theta_bar, lambda)) => {
                w.bool(true);
                w.f64s(theta_bar);
                w.f64(*lambda);
            }
        }
        w.f64s(&self.weights);
        w.usize(self.reparameterization.len());
        for r in &self.reparameterization {
            let (code, scale) = match r {
                Reparameterization::Identity => (0, 1.0),
                Reparameterization::Scale(c) => (1, *c),
                Reparameterization::Log => (2, 1.0),
            };
            w.u64(code);
            w.f64(scale);
        }
        w.u64(match self.has_jvp {
            None => 0,
            Some(false) => 1,
            Some(true) => 2,
        });
        w.f64s(&self.loss_history);
        w.usize(self.records.len());
        for record in &self.records {
            w.f64s(&record.x_start);
            w.f64s(&record.u);
            w.f64s(&record.y);
            w.bools(&record.valid);
        }
        let (plant, setup) = self.snapshot_fingerprints();
        w.seal(SnapshotKind::Estimator, plant, setup)
    }

    /// Replaces the run-time state with a blob from [`Estimator::save`] of an estimator built
    /// from the same plant and options. A truncated, corrupted or foreign blob is an error and
    /// changes nothing.
    pub fn restore(&mut self, blob: &[u8]) -> Result<()> {
        let (plant, setup) = self.snapshot_fingerprints();
        let mut r = open(blob, SnapshotKind::Estimator, plant, setup)?;
        let Dims { nx, nu, ny, ntheta } = self.dims;
        let window = r.usize("estimator: window")?;
        if window > self.options.capacity {
            return Err(malformed(format!(
                "estimator: window {window} exceeds the capacity {}",
                self.options.capacity
            )));
        }
        let theta_min = r.f64s_of("estimator: theta_min", ntheta)?;
        let theta_max = r.f64s_of("estimator: theta_max", ntheta)?;
        if (0..ntheta)
            .any(|i| theta_min[i].is_nan() || theta_max[i].is_nan() || theta_min[i] > theta_max[i])
        {
            return Err(malformed("estimator: inverted or NaN theta bounds".into()));
        }
        let prior = if r.bool("estimator: has prior")? {
            let theta_bar = r.f64s_of("estimator: prior theta", ntheta)?;
            let lambda = r.f64("estimator: prior weight")?;
            if theta_bar.iter().any(|x| !x.is_finite()) || !(lambda.is_finite() && lambda >= 0.0) {
                return Err(malformed("estimator: prior".into()));
            }
            Some((theta_bar, lambda))
        } else {
            None
        };
        let weights = r.f64s_of("estimator: output weights", ny)?;
        if weights.iter().any(|w| !(w.is_finite() && *w >= 0.0)) {
            return Err(malformed("estimator: output weights".into()));
        }
        let n = r.usize("estimator: reparameterisation count")?;
        if n != ntheta {
            return Err(malformed(format!(
                "estimator: {n} reparameterisations, expected ntheta = {ntheta}"
            )));
        }
        let mut reparameterization = Vec::with_capacity(n);
        for _ in 0..n {
            let code = r.u64("estimator: reparameterisation")?;
            let scale = r.f64("estimator: reparameterisation scale")?;
            reparameterization.push(match code {
                0 => Reparameterization::Identity,
                1 if scale.is_finite() && scale > 0.0 => Reparameterization::Scale(scale),
                2 => Reparameterization::Log,
                _ => return Err(malformed(format!("estimator: reparameterisation {code}"))),
            });
        }
        let has_jvp = match r.u64("estimator: has_jvp")? {
            0 => None,
            1 => Some(false),
            2 => Some(true),
            other => return Err(malformed(format!("estimator: has_jvp = {other}"))),
        };
        let loss_history = r.f64s("estimator: loss history")?;
        let count = r.usize("estimator: record count")?;
        if count > self.options.capacity {
            return Err(malformed(format!(
                "estimator: {count} records exceed the capacity {}",
                self.options.capacity
            )));
        }
        let mut records = VecDeque::new();
        for _ in 0..count {
            let x_start = r.f64s_of("estimator: record x_start", nx)?;
            let u = r.f64s_of("estimator: record u", nu)?;
            let y = r.f64s_of("estimator: record y", ny)?;
            let valid = r.bools("estimator: record mask")?;
            if valid.len() != ny
                || x_start.iter().chain(&u).chain(&y).any(|v| !v.is_finite())
                || (0..ny).any(|o| !valid[o] && y[o] != 0.0)
            {
                return Err(malformed(
                    "estimator: a record does not fit the plant".into(),
                ));
            }
            records.push_back(Record {
                x_start,
                u,
                y,
                valid,
            });
        }
        r.finish()?;
        self.options.window = window;
        self.theta_min = theta_min;
        self.theta_max = theta_max;
        self.prior = prior;
        self.weights = weights;
        self.reparameterization = reparameterization;
        self.has_jvp = has_jvp;
        self.loss_history = loss_history;
        self.records = records;
        Ok(())
    }
}
