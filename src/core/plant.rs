//! The plant contract: one differentiable discrete-time map (paper eqs. 1–2)
//!
//!     (x_{t+1}, y_t) = step(x_t, u_t; phi, theta)
//!
//! with phi fixed in the plant (its config) and theta passed on every call. A static plant has
//! nx = 0 and y_t = h(u_t; phi, theta). The reverse-mode rule `step_vjp` maps cotangents
//! (x̄_{t+1}, ȳ_t) to (x̄_t, ū_t, θ̄) at the primal point (x_t, u_t, theta); it recomputes whatever
//! forward intermediates it needs, so the contract carries no tape between calls. Plants whose one
//! control step is thousands of solver sub-steps checkpoint those internally with
//! [`crate::core::checkpoint`], the same machinery the horizon rollout uses.

use std::sync::Arc;

use crate::error::{Error, Result};

/// The four dimensions of a plant (SPEC §1).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Dims {
    /// State dimension; 0 for a static plant.
    pub nx: usize,
    /// Input dimension.
    pub nu: usize,
    /// Measurement dimension.
    pub ny: usize,
    /// Unknown-parameter dimension.
    pub ntheta: usize,
}

/// Progress of a long operation, as a fraction in [0, 1]. Returning `false` asks the plant to
/// stop; it then fails with [`Error::Cancelled`]. Shared (`Arc`) so a cloned plant keeps it.
pub type Progress = Arc<dyn Fn(f64) -> bool + Send + Sync>;

/// One point of [`Plant::step_many`]: its (x, u, θ) and where x_{t+1} and y_t go.
pub struct StepJob<'a> {
    pub x: &'a [f64],
    pub u: &'a [f64],
    pub theta: &'a [f64],
    pub x_next: &'a mut [f64],
    pub y: &'a mut [f64],
}

/// One forward-mode run of [`Plant::step_jvp_many`]: a point, its tangent (ẋ, u̇, θ̇), where
/// (ẋ_{t+1}, ẏ_t) go, and with `value` also where x_{t+1} and y_t go (as
/// [`Plant::step_jvp_with_value`]).
pub struct JvpJob<'a> {
    pub x: &'a [f64],
    pub u: &'a [f64],
    pub theta: &'a [f64],
    pub x_dot: &'a [f64],
    pub u_dot: &'a [f64],
    pub theta_dot: &'a [f64],
    pub x_next_dot: &'a mut [f64],
    pub y_dot: &'a mut [f64],
    pub value: Option<(&'a mut [f64], &'a mut [f64])>,
}

/// A batch's failure: the index of the job that failed and its error.
pub type JobError = (usize, Error);

/// Runs one [`JvpJob`] by the plant's single-point rules.
pub fn run_jvp_job<P: Plant + ?Sized>(plant: &mut P, job: &mut JvpJob) -> Result<()> {
    match job.value.as_mut() {
        Some((x_next, y)) => plant.step_jvp_with_value(
            job.x,
            job.u,
            job.theta,
            job.x_dot,
            job.u_dot,
            job.theta_dot,
            x_next,
            y,
            job.x_next_dot,
            job.y_dot,
        ),
        None => plant.step_jvp(
            job.x,
            job.u,
            job.theta,
            job.x_dot,
            job.u_dot,
            job.theta_dot,
            job.x_next_dot,
            job.y_dot,
        ),
    }
}

/// [`Plant::step_many`] one job after another, stopping at the first failure (the default, and
/// the fallback of plants that run jobs concurrently).
pub fn step_each<P: Plant + ?Sized>(
    plant: &mut P,
    jobs: &mut [StepJob],
) -> std::result::Result<(), JobError> {
    for (k, job) in jobs.iter_mut().enumerate() {
        plant
            .step(job.x, job.u, job.theta, job.x_next, job.y)
            .map_err(|e| (k, e))?;
    }
    Ok(())
}

/// [`Plant::step_jvp_many`] one job after another, stopping at the first failure.
pub fn step_jvp_each<P: Plant + ?Sized>(
    plant: &mut P,
    jobs: &mut [JvpJob],
) -> std::result::Result<(), JobError> {
    for (k, job) in jobs.iter_mut().enumerate() {
        run_jvp_job(plant, job).map_err(|e| (k, e))?;
    }
    Ok(())
}

/// A discrete-time differentiable plant. Every slice argument has exactly the length its
/// dimension says (`x`: nx, `u`: nu, `theta`: ntheta, `y`: ny); callers check, plants may assume.
/// Outputs are overwritten, never accumulated. Plants own their scratch buffers, hence `&mut self`.
pub trait Plant: Send {
    /// The plant's kind as written in its config (`"linear"`, `"beamline"`, `"swimmer"`).
    fn kind(&self) -> &'static str;

    fn dims(&self) -> Dims;

    /// The config's default input (e.g. the lattice's quadrupole settings, the initial gait).
    fn nominal_input(&self) -> Vec<f64>;

    /// The config's default theta.
    fn nominal_theta(&self) -> Vec<f64>;

    /// The state the plant starts in (after any warm-up the config asks for). Empty when nx = 0.
    fn initial_state(&mut self) -> Result<Vec<f64>>;

    /// One control step: writes x_{t+1} into `x_next` (empty when nx = 0) and y_t into `y`.
    fn step(
        &mut self,
        x: &[f64],
        u: &[f64],
        theta: &[f64],
        x_next: &mut [f64],
        y: &mut [f64],
    ) -> Result<()>;

    /// Reverse-mode rule of [`Plant::step`] at (x, u, theta): from x̄_{t+1} and ȳ_t, writes x̄_t,
    /// ū_t and θ̄. Exact to the discrete forward computation.
    #[allow(clippy::too_many_arguments)]
    fn step_vjp(
        &mut self,
        x: &[f64],
        u: &[f64],
        theta: &[f64],
        x_next_bar: &[f64],
        y_bar: &[f64],
        x_bar: &mut [f64],
        u_bar: &mut [f64],
        theta_bar: &mut [f64],
    ) -> Result<()>;

    /// [`Plant::step_vjp`] when only θ̄ is wanted (parameter estimation): on return `x_bar` and
    /// `u_bar` hold unspecified values (they are scratch), θ̄ is exact. Plants that can skip the
    /// state and input cotangents override it (the beamline skips its element-key
    /// sensitivities); the default computes everything.
    #[allow(clippy::too_many_arguments)]
    fn step_vjp_theta(
        &mut self,
        x: &[f64],
        u: &[f64],
        theta: &[f64],
        x_next_bar: &[f64],
        y_bar: &[f64],
        x_bar: &mut [f64],
        u_bar: &mut [f64],
        theta_bar: &mut [f64],
    ) -> Result<()> {
        self.step_vjp(x, u, theta, x_next_bar, y_bar, x_bar, u_bar, theta_bar)
    }

    /// Forward-mode rule: the directional derivative (ẋ_{t+1}, ẏ_t) along (ẋ_t, u̇_t, θ̇).
    /// Optional; used by the dot-product tests and by Jacobian assembly when ntheta < ny.
    #[allow(clippy::too_many_arguments)]
    fn step_jvp(
        &mut self,
        _x: &[f64],
        _u: &[f64],
        _theta: &[f64],
        _x_dot: &[f64],
        _u_dot: &[f64],
        _theta_dot: &[f64],
        _x_next_dot: &mut [f64],
        _y_dot: &mut [f64],
    ) -> Result<()> {
        Err(Error::Unsupported(format!(
            "the {} plant has no forward-mode (JVP) rule",
            self.kind()
        )))
    }

    /// [`Plant::step_jvp`] that also writes the step's value (x_{t+1} into `x_next`, y_t into
    /// `y`, the same bits [`Plant::step`] writes). A plant whose forward-mode run carries the
    /// primal (dual numbers) overrides it and gets both for the price of the JVP; the default
    /// runs `step_jvp`, then `step`. Levenberg–Marquardt's estimator takes its first residuals
    /// from it.
    #[allow(clippy::too_many_arguments)]
    fn step_jvp_with_value(
        &mut self,
        x: &[f64],
        u: &[f64],
        theta: &[f64],
        x_dot: &[f64],
        u_dot: &[f64],
        theta_dot: &[f64],
        x_next: &mut [f64],
        y: &mut [f64],
        x_next_dot: &mut [f64],
        y_dot: &mut [f64],
    ) -> Result<()> {
        self.step_jvp(x, u, theta, x_dot, u_dot, theta_dot, x_next_dot, y_dot)?;
        self.step(x, u, theta, x_next, y)
    }

    /// Second-order rule, the reverse mode of [`Plant::step_jvp`] with respect to the primal
    /// point: along the tangent t = (ẋ, u̇, θ̇) and with cotangents c = (ẋ̄', ẏ̄) on the JVP's
    /// outputs, writes ∇_(x,u,θ) ⟨c, ∂step(x, u, θ)·t⟩ = (∂²step[t])ᵀ c into `x_bar`, `u_bar`,
    /// `theta_bar`. (The cotangents of the tangents themselves are `step_vjp` of c, the JVP
    /// being linear in t.) Optional; the MPC's excitation term uses it, and falls back to
    /// central differences of `step_vjp` along t where a plant has none.
    #[allow(clippy::too_many_arguments)]
    fn step_jvp_vjp(
        &mut self,
        _x: &[f64],
        _u: &[f64],
        _theta: &[f64],
        _x_dot: &[f64],
        _u_dot: &[f64],
        _theta_dot: &[f64],
        _x_next_dot_bar: &[f64],
        _y_dot_bar: &[f64],
        _x_bar: &mut [f64],
        _u_bar: &mut [f64],
        _theta_bar: &mut [f64],
    ) -> Result<()> {
        Err(Error::Unsupported(format!(
            "the {} plant has no second-order rule (step_jvp_vjp)",
            self.kind()
        )))
    }

    /// Record batches: an estimator re-evaluates the same records (x_start, u) at a new θ every
    /// iteration. A plant whose outputs, for fixed records, are a cheap function of θ (the
    /// beamline when θ is only beam keys: each record's maps are fixed, its outputs a fixed
    /// function of the incoming beam's moments) can build that function once per record here,
    /// and [`Plant::batch_outputs`] / [`Plant::batch_vjp_theta`] then serve every record at
    /// once. `Ok(false)`: no batch here for these records (θ moves the maps, a dynamic plant,
    /// the plant's default); the caller steps record by record. A batch stays valid, whatever
    /// else is called in between, until the next `batch_prepare`; its results equal
    /// [`Plant::step`] / [`Plant::step_vjp_theta`] on the same records to rounding.
    /// `theta` is a point at which building may evaluate the plant.
    fn batch_prepare(
        &mut self,
        _x_starts: &[&[f64]],
        _inputs: &[&[f64]],
        _theta: &[f64],
    ) -> Result<bool> {
        Ok(false)
    }

    /// Every prepared record's y at θ, record after record (records × ny values).
    fn batch_outputs(&mut self, _theta: &[f64], _y: &mut [f64]) -> Result<()> {
        Err(Error::Unsupported(format!(
            "the {} plant has no record batch",
            self.kind()
        )))
    }

    /// θ̄ = Σ_k (∂y_k/∂θ)ᵀ ȳ_k over the prepared records at θ, `y_bar` holding the records' ȳ
    /// one after the other (records × ny): the gradient of an estimator's data term in one call.
    fn batch_vjp_theta(
        &mut self,
        _theta: &[f64],
        _y_bar: &[f64],
        _theta_bar: &mut [f64],
    ) -> Result<()> {
        Err(Error::Unsupported(format!(
            "the {} plant has no record batch",
            self.kind()
        )))
    }

    /// ∂y_k/∂θ of every prepared record at θ: (records × ny) rows of ntheta, row-major.
    fn batch_jacobian_theta(&mut self, _theta: &[f64], _jacobian: &mut [f64]) -> Result<()> {
        Err(Error::Unsupported(format!(
            "the {} plant has no record batch",
            self.kind()
        )))
    }

    /// [`Plant::step`] at several independent points (an estimator's records). A plant with
    /// worker threads may run them concurrently; every job's results are the bits its own
    /// [`Plant::step`] call would write. On failure the plant reports one failed job (the lowest
    /// index among those that failed by themselves) and the other jobs' outputs are unspecified.
    /// The default runs them one after another.
    fn step_many(&mut self, jobs: &mut [StepJob]) -> std::result::Result<(), JobError> {
        step_each(self, jobs)
    }

    /// [`Plant::step_jvp`] (or [`Plant::step_jvp_with_value`] where a job asks for values) at
    /// several independent points, under the contract of [`Plant::step_many`]. An unsupported
    /// JVP fails with [`Error::Unsupported`] as the single-point call does.
    fn step_jvp_many(&mut self, jobs: &mut [JvpJob]) -> std::result::Result<(), JobError> {
        step_jvp_each(self, jobs)
    }

    /// An independent copy (own scratch buffers), so an MPC and an estimator each own theirs.
    fn clone_box(&self) -> Box<dyn Plant>;

    /// Installs (or removes) a progress/cancel callback for long operations. Plants whose steps
    /// are fast ignore it.
    fn set_progress(&mut self, _progress: Option<Progress>) {}

    /// A short description of the state layout for users (which index means what).
    fn state_layout(&self) -> String {
        format!("{} opaque state values", self.dims().nx)
    }

    /// A short description of the outputs for users: their names in order, with units.
    fn output_layout(&self) -> String {
        format!("{} outputs", self.dims().ny)
    }
}

impl Clone for Box<dyn Plant> {
    fn clone(&self) -> Self {
        self.clone_box()
    }
}
