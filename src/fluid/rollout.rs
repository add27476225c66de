//! A run of many solver steps with the controls held, the window means of the forces it
//! measures, and the run's exact adjoint by a checkpointed reverse sweep
//! ([`crate::core::checkpoint::reverse_sweep`]): O(√steps) stored states, one extra forward pass
//! (none when the forward run that evaluated the loss kept its checkpoints). Window-mean probe
//! readings ([`super::probes::ProbeSampling::Mean`]) are measured over the same window as the
//! forces, on the state after each of its sub-steps.

use crate::core::checkpoint::{
    first_pass_checkpoints, reverse_sweep_pooled, reverse_sweep_reusing, MemoryBudget,
    ReverseSweep, SweepStats,
};
use crate::core::plant::Progress;
use crate::error::{Error, Result};

use super::immersed::Forces;
use super::probes::Probes;
use super::real::Real;
use super::step::{ControlsBar, Solver, SolverState, StepControls, StepTape};

/// Which steps a run takes and which it measures: steps `window_start..steps` are averaged.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RunPlan {
    pub steps: usize,
    pub window_start: usize,
}

impl RunPlan {
    pub fn window_len(&self) -> usize {
        self.steps - self.window_start
    }
}

/// How often (in solver steps) the progress callback is asked.
const PROGRESS_EVERY: usize = 64;

fn report(progress: &Option<Progress>, done: usize, total: usize) -> Result<()> {
    if let Some(p) = progress {
        if done % PROGRESS_EVERY == 0 && !p(done as f64 / total as f64) {
            return Err(Error::Cancelled(format!(
                "swimmer: stopped by the progress callback after {done} of {total} solver steps"
            )));
        }
    }
    Ok(())
}

/// Runs `plan.steps` steps from `state` (left holding the final state; `scratch` is a second
/// buffer) and returns the window means of the forces.
pub fn run<T: Real>(
    solver: &mut Solver<T>,
    state: &mut SolverState<T>,
    scratch: &mut SolverState<T>,
    controls: &StepControls<T>,
    plan: RunPlan,
    progress: &Option<Progress>,
) -> Result<Forces<T>> {
    run_visiting(
        solver,
        state,
        scratch,
        controls,
        plan,
        progress,
        None,
        |_, _| {},
    )
}

/// [`run`], also writing the window means of the probe readings into `probe_means`
/// (`probes.len()` values).
#[allow(clippy::too_many_arguments)]
pub fn run_sampling<T: Real>(
    solver: &mut Solver<T>,
    state: &mut SolverState<T>,
    scratch: &mut SolverState<T>,
    controls: &StepControls<T>,
    plan: RunPlan,
    progress: &Option<Progress>,
    probes: &Probes,
    probe_means: &mut [T],
) -> Result<Forces<T>> {
    run_visiting(
        solver,
        state,
        scratch,
        controls,
        plan,
        progress,
        Some((probes, probe_means)),
        |_, _| {},
    )
}

/// [`run`], also copying the states s_i at `indices` (ascending) into `kept` (whose buffers are
/// reused): the checkpoints a later [`run_vjp`] at the same point can start from. With
/// `probe_means`, the window means of those probes' readings are written into its slice.
#[allow(clippy::too_many_arguments)]
pub fn run_keeping(
    solver: &mut Solver<f64>,
    state: &mut SolverState<f64>,
    scratch: &mut SolverState<f64>,
    controls: &StepControls<f64>,
    plan: RunPlan,
    progress: &Option<Progress>,
    indices: &[usize],
    kept: &mut Vec<SolverState<f64>>,
    probe_means: Option<(&Probes, &mut [f64])>,
) -> Result<Forces<f64>> {
    kept.truncate(indices.len());
    let mut next = 0;
    run_visiting(
        solver,
        state,
        scratch,
        controls,
        plan,
        progress,
        probe_means,
        |i, s| {
            if indices.get(next) == Some(&i) {
                match kept.get_mut(next) {
                    Some(buffer) => buffer.clone_from(s),
                    None => kept.push(s.clone()),
                }
                next += 1;
            }
        },
    )
}

#[allow(clippy::too_many_arguments)]
fn run_visiting<T: Real>(
    solver: &mut Solver<T>,
    state: &mut SolverState<T>,
    scratch: &mut SolverState<T>,
    controls: &StepControls<T>,
    plan: RunPlan,
    progress: &Option<Progress>,
    mut probe_means: Option<(&Probes, &mut [T])>,
    mut visit: impl FnMut(usize, &SolverState<T>),
) -> Result<Forces<T>> {
    if let Some((_, means)) = probe_means.as_mut() {
        means.fill(T::cst(0.0));
    }
    let mut means = Forces {
        fx: T::cst(0.0),
        fy: T::cst(0.0),
        p_osc: T::cst(0.0),
    };
    let weight = 1.0 / plan.window_len().max(1) as f64;
    for i in 0..plan.steps {
        report(progress, i, plan.steps)?;
        visit(i, state);
        let record = solver.step(state, controls, scratch)?;
        std::mem::swap(state, scratch);
        if i >= plan.window_start {
            means.fx += record.forces.fx * weight;
            means.fy += record.forces.fy * weight;
            means.p_osc += record.forces.p_osc * weight;
            // The window mean reads s_{i+1}, the state this step produced.
            if let Some((probes, probe_means)) = probe_means.as_mut() {
                probes.accumulate(state, weight, probe_means);
            }
        }
    }
    Ok(means)
}

/// The tapes ([`StepTape`]) of recently run steps, keyed by step index, so a step's adjoint need
/// not recompute its explicit terms and marker interpolation. It keeps the highest indices (the
/// reverse sweep consumes from the top) and drops an entry once used; recomputed steps are
/// bitwise identical, so any entry is exact.
struct TapeCache {
    entries: Vec<(usize, StepTape<f64>)>,
    spare: Vec<StepTape<f64>>,
    capacity: usize,
}

impl TapeCache {
    fn new(capacity: usize) -> Self {
        TapeCache {
            entries: Vec::with_capacity(capacity),
            spare: Vec::new(),
            capacity,
        }
    }

    /// A tape for step `index`, or None if every held entry is more urgent.
    fn slot(&mut self, index: usize, solver: &Solver<f64>) -> Option<StepTape<f64>> {
        if let Some(k) = self.entries.iter().position(|e| e.0 == index) {
            return Some(self.entries.swap_remove(k).1);
        }
        if self.entries.len() >= self.capacity {
            let (k, lowest) = self
                .entries
                .iter()
                .enumerate()
                .min_by_key(|(_, e)| e.0)
                .map(|(k, e)| (k, e.0))?;
            if lowest > index {
                return None;
            }
            return Some(self.entries.swap_remove(k).1);
        }
        Some(self.spare.pop().unwrap_or_else(|| {
            let config = &solver.config;
            StepTape::new(config.body.as_ref().map_or(0, |b| b.len()))
        }))
    }

    fn store(&mut self, index: usize, tape: StepTape<f64>) {
        self.entries.push((index, tape));
    }

    fn take(&mut self, index: usize) -> Option<StepTape<f64>> {
        let k = self.entries.iter().position(|e| e.0 == index)?;
        Some(self.entries.swap_remove(k).1)
    }

    fn release(&mut self, tape: StepTape<f64>) {
        self.spare.push(tape);
    }
}

/// The reverse sweep's chain: forward is one solver step, backward one step's adjoint.
struct Chain<'a> {
    cache: TapeCache,
    solver: &'a mut Solver<f64>,
    controls: &'a StepControls<f64>,
    plan: RunPlan,
    step_bar: Forces<f64>,
    adjoint: SolverState<f64>,
    controls_bar: ControlsBar,
    /// The window-mean probes and their readings' cotangents, when y has any.
    probe_bar: Option<(&'a Probes, &'a [f64])>,
    weight: f64,
    progress: &'a Option<Progress>,
    calls: usize,
    total_calls: usize,
}

impl Chain<'_> {
    fn tick(&mut self) -> Result<()> {
        self.calls += 1;
        report(self.progress, self.calls, self.total_calls)
    }
}

impl ReverseSweep<SolverState<f64>> for Chain<'_> {
    fn forward(
        &mut self,
        index: usize,
        state: &SolverState<f64>,
        next: &mut SolverState<f64>,
    ) -> Result<()> {
        self.tick()?;
        match self.cache.slot(index, self.solver) {
            Some(mut tape) => {
                let r = self
                    .solver
                    .step_taped(state, self.controls, next, Some(&mut tape));
                self.cache.store(index, tape);
                r.map(|_| ())
            }
            None => self.solver.step(state, self.controls, next).map(|_| ()),
        }
    }

    fn backward(&mut self, index: usize, state: &SolverState<f64>) -> Result<()> {
        self.tick()?;
        let forces_bar = if index >= self.plan.window_start {
            // s_{i+1}'s share of the probes' window means joins its cotangent before the step's
            // adjoint carries it back to s_i.
            if let Some((probes, y_bar)) = self.probe_bar {
                probes.accumulate_vjp(y_bar, self.weight, &mut self.adjoint);
            }
            self.step_bar
        } else {
            Forces::default()
        };
        match self.cache.take(index) {
            Some(tape) => {
                let r = self.solver.step_vjp_taped(
                    state,
                    self.controls,
                    Some(&tape),
                    forces_bar,
                    &mut self.adjoint,
                    &mut self.controls_bar,
                );
                self.cache.release(tape);
                r
            }
            None => self.solver.step_vjp(
                state,
                self.controls,
                forces_bar,
                &mut self.adjoint,
                &mut self.controls_bar,
            ),
        }
    }
}

/// Where a reverse sweep starts, and the state buffers it works in. Either way the vector holds
/// every state buffer the sweep used on return (contents stale), for the next [`run_keeping`]
/// to keep its checkpoints in: at a large budget these are hundreds of megabytes, and touching
/// fresh ones costs every run their page faults.
pub enum SweepStart<'a> {
    /// From state0, with the sweep's own first forward pass; the buffers (contents ignored) are
    /// used before any is allocated.
    Cold(&'a mut Vec<SolverState<f64>>),
    /// From the states at [`first_pass_checkpoints`]`(plan.steps, budget)` of a forward run at
    /// this very point ([`run_keeping`]): the sweep skips its own first forward pass.
    Checkpoints(&'a mut Vec<SolverState<f64>>),
}

/// The adjoint of [`run`] at (state0, controls): from the cotangents of the window means and of
/// the final state, the cotangents of state0 and of the controls.
#[allow(clippy::too_many_arguments)]
pub fn run_vjp(
    solver: &mut Solver<f64>,
    state0: &SolverState<f64>,
    controls: &StepControls<f64>,
    plan: RunPlan,
    means_bar: Forces<f64>,
    final_bar: SolverState<f64>,
    budget: MemoryBudget,
    start: SweepStart<'_>,
    progress: &Option<Progress>,
) -> Result<(SolverState<f64>, ControlsBar, SweepStats)> {
    run_vjp_sampling(
        solver, state0, controls, plan, means_bar, final_bar, None, budget, start, progress,
    )
}

/// [`run_vjp`] with the cotangents of window-mean probe readings (the adjoint of
/// [`run_sampling`]).
#[allow(clippy::too_many_arguments)]
pub fn run_vjp_sampling(
    solver: &mut Solver<f64>,
    state0: &SolverState<f64>,
    controls: &StepControls<f64>,
    plan: RunPlan,
    means_bar: Forces<f64>,
    final_bar: SolverState<f64>,
    probe_bar: Option<(&Probes, &[f64])>,
    budget: MemoryBudget,
    start: SweepStart<'_>,
    progress: &Option<Progress>,
) -> Result<(SolverState<f64>, ControlsBar, SweepStats)> {
    let weight = 1.0 / plan.window_len().max(1) as f64;
    // The tapes of one checkpoint segment (≈ √steps), so no reverse step recomputes its own
    // explicit terms or marker interpolation.
    let starts = first_pass_checkpoints(plan.steps, budget)?;
    let segment = match starts.get(1) {
        Some(&length) => length,
        None => plan.steps,
    };
    let capacity = segment.min((plan.steps as f64).sqrt().ceil() as usize * 2) + 2;
    let passes = match start {
        SweepStart::Checkpoints(_) => 2,
        SweepStart::Cold(_) => 3,
    };
    let mut chain = Chain {
        cache: TapeCache::new(capacity),
        solver,
        controls,
        plan,
        step_bar: Forces {
            fx: means_bar.fx * weight,
            fy: means_bar.fy * weight,
            p_osc: means_bar.p_osc * weight,
        },
        adjoint: final_bar,
        controls_bar: ControlsBar::new(controls.gait.len()),
        probe_bar,
        weight,
        progress,
        calls: 0,
        // The forward passes (the first one unless checkpoints are given, and the
        // recomputation) and the backward pass.
        total_calls: passes * plan.steps,
    };
    let stats = match start {
        SweepStart::Checkpoints(states) => {
            reverse_sweep_reusing(&mut chain, plan.steps, states, budget)?
        }
        SweepStart::Cold(spare) => {
            reverse_sweep_pooled(&mut chain, plan.steps, state0, budget, spare)?
        }
    };
    Ok((chain.adjoint, chain.controls_bar, stats))
}
