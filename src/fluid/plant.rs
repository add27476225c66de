//! The swimmer as a [`Plant`] (SPEC §4): one control step is `periods_per_step` flapping periods
//! of solver steps with the gait held, y = [P̄_thrust, P̄_osc] = [U·F̄_x, P̄_osc] averaged over the
//! last `measure_periods`, theta = the configured rheology paths.
//!
//! State layout (nx = 3·nx_grid·ny_grid + 4), fields indexed [i·ny + j] as in [`super::grid`]:
//!
//!     [ u_x (N) | u_y (N) | P (N) | t | x_c | y_c | ψ_end ]        N = nx_grid·ny_grid
//!
//! ψ_end is the pitch the body had at the end of the previous control step. A new gait u is made
//! continuous with it: the step runs ψ(t) = ψ_u(t) + δψ with δψ = ψ_end − ψ_u(t_start) (the
//! paper's phase matching). The heave needs no offset: the centre y_c is integrated from ḣ, so it
//! is continuous by construction. t is differentiable like the rest (it moves the gait's phase).

use std::sync::Arc;

use serde_json::Value;

use crate::core::checkpoint::{first_pass_checkpoints, MemoryBudget, SweepStats};
use crate::core::plant::{run_jvp_job, Dims, JobError, JvpJob, Plant, Progress, StepJob};
use crate::core::point_cache::PointCache;
use crate::error::{check_len, check_vector, Error, Result};

use super::config::SwimmerConfig;
use super::immersed::Forces;
use super::probes::{ProbeSampling, Probes};
use super::real::{Dual, Real};
use super::rheology::Rheology;
use super::rollout::{run, run_keeping, run_sampling, run_vjp_sampling, RunPlan, SweepStart};
use super::step::{Solver, SolverConfig, SolverState, StepControls};

/// Values of the state after the three fields.
pub const STATE_SCALARS: usize = 4;

/// Outputs before the probe readings: [P̄_thrust, P̄_osc].
pub const POWERS: usize = 2;

/// The swimmer plant.
pub struct SwimmerPlant {
    config: Arc<SwimmerConfig>,
    solver_config: Arc<SolverConfig>,
    pub(super) pool: Arc<rayon::ThreadPool>,
    solver: Solver<f64>,
    dual_solver: Option<Solver<Dual>>,
    state: SolverState<f64>,
    scratch: SolverState<f64>,
    pub(super) progress: Option<Progress>,
    budget: MemoryBudget,
    last_sweep: SweepStats,
    /// The checkpoints of the last forward control step, for a gradient at the same point.
    memo: ForwardMemo,
    /// Point sensors read from x_{t+1} or as window means, appended to y after the two powers.
    probes: Arc<Probes>,
    /// Copies that run a batch's other jobs beside this plant ([`super::batch`]); empty until
    /// the first batch.
    pub(super) batch_workers: Vec<SwimmerPlant>,
}

/// The first-pass checkpoints of the last [`Plant::step`], keyed by its exact (x, u, θ). Every
/// optimiser asks for the gradient right after evaluating the loss at the same point; the gradient
/// then starts from these states instead of re-running the forward pass (≈ 1/4 of its cost). A
/// step at any other point, or a changed budget, makes it stale; a gradient at a different point
/// just runs its own first pass. One entry: a 256² state is megabytes.
type ForwardMemo = PointCache<Vec<SolverState<f64>>>;

impl SwimmerPlant {
    pub fn from_config(value: &Value) -> Result<SwimmerPlant> {
        let config = SwimmerConfig::from_value(value)?;
        let mut builder = rayon::ThreadPoolBuilder::new();
        if config.threads > 0 {
            builder = builder.num_threads(config.threads);
        }
        let pool = builder
            .build()
            .map_err(|e| Error::Config(format!("threads: could not start the worker pool: {e}")))?;
        Ok(Self::with_pool(Arc::new(config), Arc::new(pool)))
    }

    fn with_pool(config: Arc<SwimmerConfig>, pool: Arc<rayon::ThreadPool>) -> SwimmerPlant {
        let solver_config = Arc::new(config.solver.clone());
        let grid = solver_config.grid;
        // The memo's key is (x, u, θ): nx + nu + ntheta values (see `dims`).
        let memo_key_len = 3 * grid.cells()
            + STATE_SCALARS
            + solver_config.gait.inputs()
            + config.parameters.len();
        let solver = pool.install(|| Solver::new(Arc::clone(&solver_config), &config.rheology));
        let probes = Arc::new(Probes::new(&grid, &config.probes));
        SwimmerPlant {
            probes,
            solver,
            dual_solver: None,
            state: SolverState::zeros(&grid),
            scratch: SolverState::zeros(&grid),
            progress: None,
            budget: config.memory_budget(),
            last_sweep: SweepStats::default(),
            memo: ForwardMemo::new(1, memo_key_len, Vec::new),
            config,
            solver_config,
            pool,
            batch_workers: Vec::new(),
        }
    }

    pub fn config(&self) -> &SwimmerConfig {
        &self.config
    }

    /// Solver steps per control step.
    pub fn solver_steps(&self) -> usize {
        self.config.steps_per_period * self.config.periods_per_step
    }

    fn plan(&self) -> RunPlan {
        let steps = self.solver_steps();
        RunPlan {
            steps,
            window_start: steps - self.config.steps_per_period * self.config.measure_periods,
        }
    }

    /// How many solver states the internal reverse sweep may hold (default: the config's
    /// `checkpoint_memory_mib`, [`SwimmerConfig::memory_budget`]; automatic, ≈ 2√steps, without it).
    pub fn set_memory_budget(&mut self, budget: MemoryBudget) {
        // The kept checkpoints were placed for the old budget.
        if budget != self.budget {
            self.memo.clear();
        }
        self.budget = budget;
    }

    /// Peak states and forward steps of the last gradient's internal sweep.
    pub fn last_sweep(&self) -> SweepStats {
        self.last_sweep
    }

    fn cells(&self) -> usize {
        self.solver_config.grid.cells()
    }

    /// The state vector of a solver state and its ψ_end.
    pub fn pack<T: Real>(&self, s: &SolverState<T>, psi_end: T, x: &mut [T]) {
        let n = self.cells();
        x[..n].copy_from_slice(&s.ux);
        x[n..2 * n].copy_from_slice(&s.uy);
        x[2 * n..3 * n].copy_from_slice(&s.p);
        x[3 * n] = s.time;
        x[3 * n + 1] = s.centre_x;
        x[3 * n + 2] = s.centre_y;
        x[3 * n + 3] = psi_end;
    }

    /// The solver state and ψ_end of a state vector.
    pub fn unpack<T: Real>(&self, x: &[T], s: &mut SolverState<T>) -> T {
        let n = self.cells();
        s.ux.copy_from_slice(&x[..n]);
        s.uy.copy_from_slice(&x[n..2 * n]);
        s.p.copy_from_slice(&x[2 * n..3 * n]);
        s.time = x[3 * n];
        s.centre_x = x[3 * n + 1];
        s.centre_y = x[3 * n + 2];
        x[3 * n + 3]
    }

    /// The rheology with theta written in.
    fn rheology<T: Real>(&self, theta: &[T]) -> Rheology<T> {
        let mut r = self.config.rheology.map(T::cst);
        for (path, &value) in self.config.parameters.iter().zip(theta) {
            r.set_parameter(path.index, if path.log { value.exp() } else { value });
        }
        r
    }

    fn controls<T: Real>(&self, u: &[T], theta: &[T], psi_end: T, time: T) -> StepControls<T> {
        let raw = self
            .solver_config
            .gait
            .kinematics(u, T::cst(0.0), time)
            .pitch;
        StepControls {
            gait: u.to_vec(),
            pitch_continuity: psi_end - raw,
            rheology: self.rheology(theta),
        }
    }

    fn check_inputs(&self, x: &[f64], u: &[f64], theta: &[f64]) -> Result<()> {
        let d = self.dims();
        check_vector("swimmer: state", x, d.nx)?;
        check_vector("swimmer: u", u, d.nu)?;
        check_vector("swimmer: theta", theta, d.ntheta)?;
        let rheology = self.rheology(theta);
        let values = rheology.parameters();
        for (k, name) in rheology.parameter_names().iter().enumerate() {
            // Viscosities may be zero (inviscid); λ, n and a must be positive.
            let viscosity_like = matches!(*name, "viscosity" | "eta_0" | "eta_inf");
            let ok = if viscosity_like {
                values[k] >= 0.0
            } else {
                values[k] > 0.0
            };
            if !ok {
                return Err(Error::InvalidArgument(format!(
                    "swimmer: theta puts rheology.{name} at {}, outside its physical range",
                    values[k]
                )));
            }
        }
        // Stability guards, before any solver step runs.
        let g = &self.solver_config.grid;
        let dt = self.solver_config.dt;
        let diffusion = dt * rheology.max_viscosity() / (g.h * g.h);
        if diffusion >= super::config::DIFFUSION_LIMIT {
            return Err(Error::Numerical(format!(
                "swimmer: explicit diffusion would be unstable: dt·η_max/h² = {diffusion:.3e} ≥ {} \
                 (η_max = {} m²/s from theta)",
                super::config::DIFFUSION_LIMIT,
                rheology.max_viscosity()
            )));
        }
        let n = self.cells();
        let max_abs = |f: &[f64]| f.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let body = self
            .solver_config
            .body
            .as_ref()
            .map_or(0.0, |b| b.semi_major);
        let speed =
            max_abs(&x[..n]) + max_abs(&x[n..2 * n]) + self.solver_config.gait.speed_bound(u, body);
        let courant = speed * dt / g.h;
        if courant >= 1.0 {
            return Err(Error::Numerical(format!(
                "swimmer: advective Courant number (max|u_x| + max|u_y| + max body speed)·dt/h = \
                 {courant:.3e} ≥ 1: this gait or state is too fast for dt = {dt} s"
            )));
        }
        Ok(())
    }

    /// ψ(t_end) of the gait with offset, where t_end is t accumulated over the control step
    /// exactly as the solver accumulates it.
    fn end_time<T: Real>(&self, t0: T) -> T {
        let mut t = t0;
        for _ in 0..self.solver_steps() {
            t = t + self.solver_config.dt;
        }
        t
    }
}

impl Clone for SwimmerPlant {
    fn clone(&self) -> Self {
        let mut p = SwimmerPlant::with_pool(Arc::clone(&self.config), Arc::clone(&self.pool));
        p.probes = Arc::clone(&self.probes);
        p.progress = self.progress.clone();
        p.budget = self.budget;
        p
    }
}

impl SwimmerPlant {
    /// The forward-mode run on dual numbers: the tangents (ẋ_{t+1}, ẏ_t), and with `value` the
    /// value parts (x_{t+1}, y_t) as well. The value parts are computed by the same operations
    /// as [`Plant::step`]'s (every operator is one generic source; the FFT solve and the sums
    /// run part by part), so they are its bits.
    #[allow(clippy::too_many_arguments)]
    fn forward_mode(
        &mut self,
        x: &[f64],
        u: &[f64],
        theta: &[f64],
        (x_dot, u_dot, theta_dot): (&[f64], &[f64], &[f64]),
        x_next_dot: &mut [f64],
        y_dot: &mut [f64],
        value: Option<(&mut [f64], &mut [f64])>,
    ) -> Result<()> {
        self.check_inputs(x, u, theta)?;
        let d = self.dims();
        check_vector("swimmer: x_dot", x_dot, d.nx)?;
        check_vector("swimmer: u_dot", u_dot, d.nu)?;
        check_vector("swimmer: theta_dot", theta_dot, d.ntheta)?;
        let grid = self.solver_config.grid;
        let dual = |v: &[f64], dv: &[f64]| -> Vec<Dual> {
            v.iter().zip(dv).map(|(&a, &b)| Dual::new(a, b)).collect()
        };
        let (xd, ud, thd) = (dual(x, x_dot), dual(u, u_dot), dual(theta, theta_dot));
        let mut state = SolverState::<Dual>::zeros(&grid);
        let psi_end = self.unpack(&xd, &mut state);
        let controls = self.controls(&ud, &thd, psi_end, state.time);
        let plan = self.plan();
        let config = Arc::clone(&self.solver_config);
        let rheology = self.config.rheology;
        let pool = Arc::clone(&self.pool);
        let solver = self
            .dual_solver
            .get_or_insert_with(|| pool.install(|| Solver::new(config, &rheology)));
        let mut scratch = SolverState::<Dual>::zeros(&grid);
        let window_probes = self.probes.sampling() == ProbeSampling::Mean;
        let mut probe_means = vec![Dual::default(); self.probes.len()];
        let means = pool.install(|| {
            run_sampling(
                solver,
                &mut state,
                &mut scratch,
                &controls,
                plan,
                &self.progress,
                &self.probes,
                &mut probe_means,
            )
        })?;
        let y = [
            means.fx * self.solver_config.background_velocity,
            means.p_osc,
        ];
        y_dot[0] = y[0].d;
        y_dot[1] = y[1].d;
        let psi = self
            .solver_config
            .gait
            .kinematics(&ud, controls.pitch_continuity, state.time)
            .pitch;
        let mut xn = vec![Dual::default(); d.nx];
        self.pack(&state, psi, &mut xn);
        for (o, v) in x_next_dot.iter_mut().zip(&xn) {
            *o = v.d;
        }
        if window_probes {
            for (o, v) in y_dot[POWERS..].iter_mut().zip(&probe_means) {
                *o = v.d;
            }
        } else {
            self.probes.sample(x_next_dot, &mut y_dot[POWERS..]);
        }
        if let Some((x_next, y_value)) = value {
            y_value[0] = y[0].v;
            y_value[1] = y[1].v;
            for (o, v) in x_next.iter_mut().zip(&xn) {
                *o = v.v;
            }
            if window_probes {
                for (o, v) in y_value[POWERS..].iter_mut().zip(&probe_means) {
                    *o = v.v;
                }
            } else {
                self.probes.sample(x_next, &mut y_value[POWERS..]);
            }
        }
        Ok(())
    }
}

impl SwimmerPlant {
    /// [`Plant::step`]; with `keep_for_gradient` the first-pass checkpoints go into the memo for
    /// a gradient at the same point (a batch's workers run without: a 256² step keeps ≈ 190 MB).
    pub(super) fn forward(
        &mut self,
        x: &[f64],
        u: &[f64],
        theta: &[f64],
        x_next: &mut [f64],
        y: &mut [f64],
        keep_for_gradient: bool,
    ) -> Result<()> {
        self.check_inputs(x, u, theta)?;
        let mut state = std::mem::replace(&mut self.state, SolverState::empty());
        let psi_end = self.unpack(x, &mut state);
        let controls = self.controls(u, theta, psi_end, state.time);
        let plan = self.plan();
        let (keep, entry) = if keep_for_gradient {
            let keep = first_pass_checkpoints(plan.steps, self.budget)?;
            (keep, Some(self.memo.claim()))
        } else {
            (Vec::new(), None)
        };
        let mut unkept = Vec::new();
        let (solver, scratch, progress) = (&mut self.solver, &mut self.scratch, &self.progress);
        let kept = match entry {
            Some(entry) => self.memo.value_mut(entry),
            None => &mut unkept,
        };
        let window_probes =
            self.probes.sampling() == ProbeSampling::Mean && !self.probes.is_empty();
        let probes = &*self.probes;
        let probe_means = window_probes.then(|| (probes, &mut y[POWERS..]));
        let means = self.pool.install(|| {
            run_keeping(
                solver,
                &mut state,
                scratch,
                &controls,
                plan,
                progress,
                &keep,
                kept,
                probe_means,
            )
        });
        if let (true, Some(entry)) = (means.is_ok(), entry) {
            self.memo.commit(entry, &[x, u, theta]);
        }
        let result = means.map(|means| {
            y[0] = self.solver_config.background_velocity * means.fx;
            y[1] = means.p_osc;
            let psi = self
                .solver_config
                .gait
                .kinematics(u, controls.pitch_continuity, state.time)
                .pitch;
            self.pack(&state, psi, x_next);
            if !window_probes {
                self.probes.sample(x_next, &mut y[POWERS..]);
            }
        });
        self.state = state;
        result
    }
}

impl Plant for SwimmerPlant {
    fn kind(&self) -> &'static str {
        "swimmer"
    }

    fn dims(&self) -> Dims {
        Dims {
            nx: 3 * self.cells() + STATE_SCALARS,
            nu: self.solver_config.gait.inputs(),
            ny: POWERS + self.probes.len(),
            ntheta: self.config.parameters.len(),
        }
    }

    fn nominal_input(&self) -> Vec<f64> {
        self.config.initial_gait.clone()
    }

    fn nominal_theta(&self) -> Vec<f64> {
        let p = self.config.rheology.parameters();
        self.config
            .parameters
            .iter()
            .map(|path| {
                if path.log {
                    p[path.index].ln()
                } else {
                    p[path.index]
                }
            })
            .collect()
    }

    fn initial_state(&mut self) -> Result<Vec<f64>> {
        let grid = self.solver_config.grid;
        let u = self.nominal_input();
        let theta = self.nominal_theta();
        let mut state = SolverState::at_rest(
            &grid,
            self.solver_config.background_velocity,
            self.config.centre,
        );
        let psi0 = self.solver_config.gait.kinematics(&u, 0.0, 0.0).pitch;
        let mut x = vec![0.0; self.dims().nx];
        self.pack(&state, psi0, &mut x);
        self.check_inputs(&x, &u, &theta)?;
        let controls = self.controls(&u, &theta, psi0, 0.0);
        let steps = self.config.warmup_periods * self.config.steps_per_period;
        let plan = RunPlan {
            steps,
            window_start: steps,
        };
        let (solver, scratch, progress) = (&mut self.solver, &mut self.scratch, &self.progress);
        self.pool
            .install(|| run(solver, &mut state, scratch, &controls, plan, progress))
            .map_err(|e| e.context("swimmer warm-up"))?;
        let psi_end = self
            .solver_config
            .gait
            .kinematics(&u, controls.pitch_continuity, state.time)
            .pitch;
        self.pack(&state, psi_end, &mut x);
        Ok(x)
    }

    fn step(
        &mut self,
        x: &[f64],
        u: &[f64],
        theta: &[f64],
        x_next: &mut [f64],
        y: &mut [f64],
    ) -> Result<()> {
        self.forward(x, u, theta, x_next, y, true)
    }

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
    ) -> Result<()> {
        self.check_inputs(x, u, theta)?;
        let d = self.dims();
        check_vector("swimmer: x_next_bar", x_next_bar, d.nx)?;
        check_vector("swimmer: y_bar", y_bar, d.ny)?;
        let grid = self.solver_config.grid;
        let gait = self.solver_config.gait;
        let mut state0 = SolverState::zeros(&grid);
        let psi_end = self.unpack(x, &mut state0);
        let controls = self.controls(u, theta, psi_end, state0.time);
        let mut final_bar = SolverState::zeros(&grid);
        // End-of-step probes read x_{t+1}: their cotangents join x̄_{t+1} before the sweep
        // starts. Window means are the sweep's own business.
        let window_probes = self.probes.sampling() == ProbeSampling::Mean;
        let with_probes;
        let x_next_bar = if self.probes.is_empty() || window_probes {
            x_next_bar
        } else {
            let mut total = x_next_bar.to_vec();
            self.probes.sample_vjp(&y_bar[POWERS..], &mut total);
            with_probes = total;
            &with_probes[..]
        };
        let psi_end_bar = self.unpack(x_next_bar, &mut final_bar);
        // ψ_end' = ψ_u(t_end) + δψ.
        let t_end = self.end_time(state0.time);
        let mut pitch_u = vec![0.0; d.nu];
        let (_, pitch_t) = gait.pitch_partials(u, t_end, &mut pitch_u);
        final_bar.time += psi_end_bar * pitch_t;
        let means_bar = Forces {
            fx: self.solver_config.background_velocity * y_bar[0],
            fy: 0.0,
            p_osc: y_bar[1],
        };
        let plan = self.plan();
        // The forward's checkpoints if it ran at this point, else the buffers of a stale memo
        // slot as spare; the sweep hands them (or its buffers) back into the same vector, which
        // returns to that slot for the next forward to fill. A slot that holds another point's
        // checkpoints is left alone.
        let hit = self.memo.find(&[x, u, theta]);
        let slot = hit.or_else(|| self.memo.stale_entry());
        let mut buffers = slot.map_or_else(Vec::new, |entry| {
            self.memo.invalidate(entry);
            std::mem::take(self.memo.value_mut(entry))
        });
        let (solver, budget, progress) = (&mut self.solver, self.budget, &self.progress);
        let probe_bar =
            (window_probes && !self.probes.is_empty()).then(|| (&*self.probes, &y_bar[POWERS..]));
        let sweep = self.pool.install(|| {
            run_vjp_sampling(
                solver,
                &state0,
                &controls,
                plan,
                means_bar,
                final_bar,
                probe_bar,
                budget,
                match hit {
                    Some(_) => SweepStart::Checkpoints(&mut buffers),
                    None => SweepStart::Cold(&mut buffers),
                },
                progress,
            )
        });
        if let Some(entry) = slot {
            *self.memo.value_mut(entry) = buffers;
            // A sweep that only read the checkpoints leaves them valid for this point: a second
            // gradient here (another cotangent: an estimator's Jacobian rows, the excitation
            // term's VJPs) needs no forward pass either.
            if hit.is_some() && matches!(&sweep, Ok((_, _, stats)) if stats.checkpoints_kept) {
                self.memo.commit(entry, &[x, u, theta]);
            }
        }
        let (mut adjoint0, controls_bar, stats) = sweep?;
        self.last_sweep = stats;
        let offset_bar = controls_bar.pitch_continuity + psi_end_bar;
        for k in 0..d.nu {
            u_bar[k] = controls_bar.gait[k] + psi_end_bar * pitch_u[k];
        }
        // δψ = ψ_end − ψ_u(t_0).
        let (_, pitch_t0) = gait.pitch_partials(u, state0.time, &mut pitch_u);
        for k in 0..d.nu {
            u_bar[k] -= offset_bar * pitch_u[k];
        }
        adjoint0.time -= offset_bar * pitch_t0;
        self.pack(&adjoint0, offset_bar, x_bar);
        let p = self.rheology(theta).parameters();
        for (k, path) in self.config.parameters.iter().enumerate() {
            let b = controls_bar.rheology[path.index];
            theta_bar[k] = if path.log { b * p[path.index] } else { b };
        }
        Ok(())
    }

    fn step_jvp(
        &mut self,
        x: &[f64],
        u: &[f64],
        theta: &[f64],
        x_dot: &[f64],
        u_dot: &[f64],
        theta_dot: &[f64],
        x_next_dot: &mut [f64],
        y_dot: &mut [f64],
    ) -> Result<()> {
        let tangents = (x_dot, u_dot, theta_dot);
        self.forward_mode(x, u, theta, tangents, x_next_dot, y_dot, None)
    }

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
        let d = self.dims();
        check_len("swimmer: x_next", x_next, d.nx)?;
        check_len("swimmer: y", y, d.ny)?;
        let tangents = (x_dot, u_dot, theta_dot);
        self.forward_mode(x, u, theta, tangents, x_next_dot, y_dot, Some((x_next, y)))
    }

    fn step_many(&mut self, jobs: &mut [StepJob]) -> std::result::Result<(), JobError> {
        self.run_batch(jobs, |plant, job, keep| {
            plant.forward(job.x, job.u, job.theta, job.x_next, job.y, keep)
        })
    }

    fn step_jvp_many(&mut self, jobs: &mut [JvpJob]) -> std::result::Result<(), JobError> {
        self.run_batch(jobs, |plant, job, _| run_jvp_job(plant, job))
    }

    fn clone_box(&self) -> Box<dyn Plant> {
        Box::new(self.clone())
    }

    fn set_progress(&mut self, progress: Option<Progress>) {
        self.progress = progress;
    }

    fn output_layout(&self) -> String {
        let mut names = vec!["thrust_power".to_string(), "oscillation_power".to_string()];
        names.extend(self.probes.names().iter().cloned());
        format!(
            "swimmer outputs ({}): {} — the powers are time means over the last measure_periods \
             (W per unit depth), the probes read {} \
             (velocities in m/s, the accumulated pressure P in m²/s)",
            names.len(),
            names.join(", "),
            match self.probes.sampling() {
                ProbeSampling::End => "the state at the end of the control step",
                ProbeSampling::Mean => "the flow averaged over the same window as the powers",
            }
        )
    }

    fn state_layout(&self) -> String {
        let g = &self.solver_config.grid;
        let n = g.cells();
        format!(
            "swimmer state ({} values): u_x [0, {n}), u_y [{n}, {}), accumulated pressure P [{}, {}) \
             (each field {}×{} cells, index i·{} + j, i along x), then t at {}, body centre x_c at {}, \
             y_c at {}, and the pitch at the end of the last control step ψ_end at {} (SI units)",
            3 * n + 4,
            2 * n,
            2 * n,
            3 * n,
            g.nx,
            g.ny,
            g.ny,
            3 * n,
            3 * n + 1,
            3 * n + 2,
            3 * n + 3
        )
    }
}
