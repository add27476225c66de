//! One solver step (REFERENCE_SCHEME.md §5), composed from the operators, and its adjoint
//! assembled from theirs in reverse order:
//!
//!     u*   = uⁿ − ∇Pⁿ + Δt [A(uⁿ) + ∇·τ(uⁿ) + f_body]         (explicit terms, old pressure)
//!     u**  = u* + Δt f_IB(u*; X(tⁿ), U(tⁿ))                     (one direct-forcing pass)
//!     uⁿ⁺¹ = u** − ∇q,  Pⁿ⁺¹ = Pⁿ + q,  ∇²q = div u**            (projection)
//!     tⁿ⁺¹ = tⁿ + Δt,  y_cⁿ⁺¹ = y_cⁿ + Δt ḣ(tⁿ⁺¹)                  (clock and body)
//!     uⁿ⁺¹_x += U − ⟨uⁿ⁺¹_x⟩                                     (station keeping)

use std::sync::Arc;

use super::advection::{advect, advect_vjp_onto, AdvectionScratch, Scheme};
use super::body::{place_markers, place_markers_vjp, Ellipse, Pose};
use super::gait::{Gait, Kinematics};
use super::grid::{divergence_part, par_rows, par_rows2, row_at, row_sums, Grid};
use super::immersed::{
    immersed_boundary_taped, immersed_boundary_vjp, interpolate_markers, Forces, ForcingBarWork,
    ForcingWork, Markers, MarkersBar,
};
use super::pressure::Projection;
use super::real::Real;
use super::rheology::{viscous, viscous_vjp, Rheology, RheologyBar, ViscousScratch};
use crate::error::{Error, Result};

/// A steady body force f_x = amplitude·sin(2π·wavenumber·y/ly) on u_x (m/s²): Kolmogorov forcing,
/// for generalised-Newtonian shear flows with a 1-D steady solution.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BodyForce {
    pub amplitude: f64,
    pub wavenumber: usize,
}

/// The known parameters (phi) of the solver.
#[derive(Debug, Clone, PartialEq)]
pub struct SolverConfig {
    pub grid: Grid,
    /// Δt (s).
    pub dt: f64,
    /// U (m/s), the held mean of u_x.
    pub background_velocity: f64,
    pub advection: Scheme,
    /// None: no immersed body (Taylor–Green and shear-flow checks).
    pub body: Option<Ellipse>,
    pub gait: Gait,
    pub body_force: Option<BodyForce>,
}

/// The solver's state (ux, uy, P fields; t; body centre).
#[derive(Debug, PartialEq)]
pub struct SolverState<T> {
    pub ux: Vec<T>,
    pub uy: Vec<T>,
    pub p: Vec<T>,
    pub time: T,
    pub centre_x: T,
    pub centre_y: T,
}

/// By hand for `clone_from`: the derived one allocates a fresh state, and the checkpoints a
/// forward run keeps are copied into the buffers of the last gradient's sweep (megabytes each).
impl<T: Clone> Clone for SolverState<T> {
    fn clone(&self) -> Self {
        SolverState {
            ux: self.ux.clone(),
            uy: self.uy.clone(),
            p: self.p.clone(),
            time: self.time.clone(),
            centre_x: self.centre_x.clone(),
            centre_y: self.centre_y.clone(),
        }
    }

    fn clone_from(&mut self, source: &Self) {
        self.ux.clone_from(&source.ux);
        self.uy.clone_from(&source.uy);
        self.p.clone_from(&source.p);
        self.time.clone_from(&source.time);
        self.centre_x.clone_from(&source.centre_x);
        self.centre_y.clone_from(&source.centre_y);
    }
}

impl<T: Real> SolverState<T> {
    pub fn zeros(grid: &Grid) -> Self {
        SolverState {
            ux: vec![T::default(); grid.cells()],
            uy: vec![T::default(); grid.cells()],
            p: vec![T::default(); grid.cells()],
            time: T::default(),
            centre_x: T::default(),
            centre_y: T::default(),
        }
    }

    /// A state holding no buffers (a placeholder while the real one is borrowed out).
    pub fn empty() -> Self {
        SolverState {
            ux: Vec::new(),
            uy: Vec::new(),
            p: Vec::new(),
            time: T::default(),
            centre_x: T::default(),
            centre_y: T::default(),
        }
    }

    /// The reference's start: u = (U, 0), P = 0, t = 0, centre given.
    pub fn at_rest(grid: &Grid, background_velocity: f64, centre: [f64; 2]) -> Self {
        let mut s = Self::zeros(grid);
        s.ux.fill(T::cst(background_velocity));
        s.centre_x = T::cst(centre[0]);
        s.centre_y = T::cst(centre[1]);
        s
    }

    pub fn fill_zero(&mut self) {
        self.ux.fill(T::default());
        self.uy.fill(T::default());
        self.p.fill(T::default());
        self.time = T::default();
        self.centre_x = T::default();
        self.centre_y = T::default();
    }
}

/// What is held over a control step: the gait coefficients, the pitch continuity offset δψ and
/// the rheology (theta).
#[derive(Debug, Clone, PartialEq)]
pub struct StepControls<T> {
    pub gait: Vec<T>,
    pub pitch_continuity: T,
    pub rheology: Rheology<T>,
}

/// Cotangents of [`StepControls`], accumulated over steps.
#[derive(Debug, Clone, PartialEq)]
pub struct ControlsBar {
    pub gait: Vec<f64>,
    pub pitch_continuity: f64,
    pub rheology: RheologyBar,
}

impl ControlsBar {
    pub fn new(inputs: usize) -> Self {
        ControlsBar {
            gait: vec![0.0; inputs],
            pitch_continuity: 0.0,
            rheology: [0.0; 5],
        }
    }
}

/// Per-step outputs: the forcing's integrated forces and diagnostics.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StepRecord<T> {
    pub forces: Forces<T>,
    /// ⟨u_x⟩ after the projection, before station keeping.
    pub mean_ux_before_station_keeping: f64,
    /// The advective Courant number (max|u_x| + max|u_y|)Δt/h of the new field.
    pub courant: f64,
    /// The body pose the forcing used.
    pub pose: Pose<T>,
}

/// What a step's adjoint can reuse from the forward run of that step instead of recomputing it:
/// the forcing's marker stencils, interpolated velocities, forces and the interpolation's
/// position sums (all the forcing's adjoint reads of u*, so u* itself, two fields, is not kept).
/// Recomputed steps are bitwise identical, so a tape from the checkpointed sweep's recomputation
/// is exact.
#[derive(Debug, Clone)]
pub struct StepTape<T> {
    pub forcing: ForcingWork<T>,
}

impl<T: Real> StepTape<T> {
    pub fn new(markers: usize) -> Self {
        StepTape {
            forcing: ForcingWork::new(markers),
        }
    }
}

/// The solver: configuration, FFT plans and every scratch buffer (allocated once).
#[derive(Clone)]
pub struct Solver<T: Real> {
    pub config: Arc<SolverConfig>,
    projection: Projection,
    viscous: ViscousScratch<T>,
    advection: AdvectionScratch<T>,
    forcing: ForcingWork<T>,
    markers: Markers<T>,
    rows: Vec<[f64; 5]>,
    /// Δt·f_x(y) of the body force per column (zeros without one).
    body_force: Vec<f64>,
    /// Adjoint-only scratch (empty for a forward-mode solver until first used).
    adjoint: Option<AdjointScratch>,
}

#[derive(Clone)]
struct AdjointScratch {
    ustar_x: Vec<f64>,
    ustar_y: Vec<f64>,
    bar_x: Vec<f64>,
    bar_y: Vec<f64>,
    divergence: Vec<f64>,
    advection: AdvectionScratch<f64>,
    forcing_bar: ForcingBarWork,
    markers_bar: MarkersBar,
    viscous: ViscousScratch<f64>,
}

impl<T: Real> Solver<T> {
    pub fn new(config: Arc<SolverConfig>, rheology: &Rheology<f64>) -> Self {
        let grid = config.grid;
        let count = config.body.as_ref().map_or(0, |b| b.len());
        Solver {
            projection: Projection::new(&grid),
            viscous: ViscousScratch::new(&grid, rheology),
            advection: AdvectionScratch::new(&grid),
            forcing: ForcingWork::new(count),
            markers: Markers::new(count),
            rows: vec![[0.0; 5]; grid.nx],
            body_force: (0..grid.ny)
                .map(|j| match config.body_force {
                    Some(f) => {
                        let y = (j as f64 + 0.5) * grid.h;
                        config.dt
                            * f.amplitude
                            * (2.0 * std::f64::consts::PI * f.wavenumber as f64 * y / grid.ly).sin()
                    }
                    None => 0.0,
                })
                .collect(),
            adjoint: None,
            config,
        }
    }

    pub fn grid(&self) -> &Grid {
        &self.config.grid
    }

    /// The body pose at the start of a step (what its forcing uses).
    pub fn pose(
        &self,
        state: &SolverState<T>,
        controls: &StepControls<T>,
    ) -> (Pose<T>, Kinematics<T>) {
        let k = self
            .config
            .gait
            .kinematics(&controls.gait, controls.pitch_continuity, state.time);
        (
            Pose {
                pitch: k.pitch,
                pitch_rate: k.pitch_rate,
                heave_rate: k.heave_rate,
                centre_x: state.centre_x,
                centre_y: state.centre_y,
            },
            k,
        )
    }

    /// u* = u − ∇P + Δt [A(u) + ∇·τ(u) + f_body] into (out_x, out_y).
    fn predictor(
        &mut self,
        state: &SolverState<T>,
        rheology: &Rheology<T>,
        out_x: &mut [T],
        out_y: &mut [T],
    ) {
        let config = &*self.config;
        let g = config.grid;
        let n = g.ny;
        let dt = config.dt;
        let inv_h = 1.0 / g.h;
        let (ux, uy, p) = (&state.ux, &state.uy, &state.p);
        let force = &self.body_force;
        par_rows2(&g, out_x, out_y, |i, ox, oy| {
            let (pc, pa) = (row_at(p, &g, i, 0), row_at(p, &g, i, 1));
            let (vx, vy) = (row_at(ux, &g, i, 0), row_at(uy, &g, i, 0));
            // Zipped row slices (the wrapped column last) so that LLVM vectorises the loops.
            for ((((o, &u), &a), &c), &f) in ox.iter_mut().zip(vx).zip(pa).zip(pc).zip(force) {
                *o = u - (a - c) * inv_h + f;
            }
            let interior = oy[..n - 1]
                .iter_mut()
                .zip(&vy[..n - 1])
                .zip(pc[1..].iter().zip(&pc[..n - 1]));
            for ((o, &u), (&next, &c)) in interior {
                *o = u - (next - c) * inv_h;
            }
            oy[n - 1] = vy[n - 1] - (pc[0] - pc[n - 1]) * inv_h;
        });
        advect(
            &g,
            config.advection,
            dt,
            ux,
            uy,
            dt,
            out_x,
            out_y,
            &mut self.advection,
        );
        viscous(&g, rheology, ux, uy, dt, out_x, out_y, &mut self.viscous);
    }

    /// One step from `state` into `next`.
    pub fn step(
        &mut self,
        state: &SolverState<T>,
        controls: &StepControls<T>,
        next: &mut SolverState<T>,
    ) -> Result<StepRecord<T>> {
        self.step_taped(state, controls, next, None)
    }

    /// [`Solver::step`], also recording into `tape` what the adjoint of this step would
    /// otherwise recompute ([`StepTape`]). The forcing's work is exchanged with the tape's, not
    /// copied: the solver's own is rewritten by every step anyway.
    pub fn step_taped(
        &mut self,
        state: &SolverState<T>,
        controls: &StepControls<T>,
        next: &mut SolverState<T>,
        tape: Option<&mut StepTape<T>>,
    ) -> Result<StepRecord<T>> {
        let config = Arc::clone(&self.config);
        let g = config.grid;
        let dt = config.dt;
        let SolverState { ux, uy, p, .. } = next;
        self.predictor(state, &controls.rheology, ux, uy);
        let (pose, _) = self.pose(state, controls);
        let forces = match &config.body {
            Some(body) => {
                place_markers(body, &pose, &mut self.markers);
                let forces = immersed_boundary_taped(
                    &g,
                    &self.markers,
                    dt,
                    ux,
                    uy,
                    &mut self.forcing,
                    tape.is_some(),
                );
                if let Some(tape) = tape {
                    std::mem::swap(&mut self.forcing, &mut tape.forcing);
                }
                forces
            }
            None => Forces::default(),
        };
        par_rows(&g, p, |i, row| {
            row.copy_from_slice(row_at(&state.p, &g, i, 0))
        });
        self.projection.project(&g, ux, uy, p);
        next.time = state.time + dt;
        next.centre_x = state.centre_x;
        let k_new = config
            .gait
            .kinematics(&controls.gait, controls.pitch_continuity, next.time);
        next.centre_y = state.centre_y + k_new.heave_rate * dt;
        let (mean, courant) = self.station_keeping(&mut next.ux, &next.uy);
        if courant.is_nan() || courant > 1.0 {
            return Err(Error::Numerical(format!(
                "swimmer solver: the flow blew up at t = {:.6} s (advective Courant number {courant:.3e} \
                 after the step, limit 1)",
                state.time.value()
            )));
        }
        Ok(StepRecord {
            forces,
            mean_ux_before_station_keeping: mean,
            courant,
            pose,
        })
    }

    /// u_x += U − ⟨u_x⟩ (each part), returning the value mean before and the Courant number.
    fn station_keeping(&mut self, ux: &mut [T], uy: &[T]) -> (f64, f64) {
        let g = self.config.grid;
        // Compensated sums: the mean must be held at U to round-off of the field, not of a
        // 65536-term naive sum (which drifts by ~1e-14).
        row_sums(&mut self.rows, |i| {
            let (x, y) = (row_at(ux, &g, i, 0), row_at(uy, &g, i, 0));
            let value = row_stats(x, y);
            let (tangent, carry) = if T::PARTS > 1 {
                lane_sum::<T, 1>(x)
            } else {
                (0.0, 0.0)
            };
            [value[0], tangent + carry, value[1], value[2], value[3]]
        });
        let mut sums = [0.0; 5];
        let (mut c0, mut c1) = (0.0, 0.0);
        for r in &self.rows {
            neumaier(&mut sums[0], &mut c0, r[0]);
            neumaier(&mut sums[1], &mut c1, r[1]);
            sums[4] += r[4];
        }
        sums[0] += c0;
        sums[1] += c1;
        let cells = g.cells() as f64;
        let maxima = self
            .rows
            .iter()
            .fold([0.0f64; 2], |m, r| [m[0].max(r[2]), m[1].max(r[3])]);
        let mut shift = T::cst(self.config.background_velocity - sums[0] / cells);
        if T::PARTS > 1 {
            shift.set_part(1, -sums[1] / cells);
        }
        super::grid::par_rows(&g, ux, |_, row| {
            for v in row.iter_mut() {
                *v += shift;
            }
        });
        let u_max = (maxima[0] + shift.value().abs()) + maxima[1];
        let courant = if sums[4] > 0.0 {
            f64::NAN
        } else {
            u_max * self.config.dt / g.h
        };
        (sums[0] / cells, courant)
    }
}

/// One step of Neumaier's compensated summation.
#[inline(always)]
fn neumaier(sum: &mut f64, carry: &mut f64, v: f64) {
    let t = *sum + v;
    if sum.abs() >= v.abs() {
        *carry += (*sum - t) + v;
    } else {
        *carry += (v - t) + *sum;
    }
    *sum = t;
}

/// One step of Knuth's TwoSum: as exact as Neumaier's step, without its data-dependent branch.
#[inline(always)]
fn two_sum(sum: &mut f64, carry: &mut f64, v: f64) {
    let t = *sum + v;
    let back = t - *sum;
    *carry += (*sum - (t - back)) + (v - back);
    *sum = t;
}

/// The compensated sum of part K of a row, in four independent lanes (so LLVM vectorises it):
/// (sum, carry).
#[inline(always)]
fn lane_sum<T: Real, const K: usize>(row: &[T]) -> (f64, f64) {
    let (mut s, mut c) = ([0.0; 4], [0.0; 4]);
    let chunks = row.chunks_exact(4);
    for (l, v) in chunks.remainder().iter().enumerate() {
        two_sum(&mut s[l], &mut c[l], v.part(K));
    }
    for chunk in chunks {
        for l in 0..4 {
            two_sum(&mut s[l], &mut c[l], chunk[l].part(K));
        }
    }
    let (mut total, mut carry) = (0.0, 0.0);
    for l in 0..4 {
        two_sum(&mut total, &mut carry, s[l]);
        carry += c[l];
    }
    (total, carry)
}

/// Over a row of (u_x, u_y): [Σ u_x (compensated), max |u_x|, max |u_y|, 1 if any value is not
/// finite else 0].
#[inline(always)]
fn row_stats<T: Real>(x: &[T], y: &[T]) -> [f64; 4] {
    let (sum, carry) = lane_sum::<T, 0>(x);
    let (mut max_x, mut max_y, mut poison) = ([0.0f64; 4], [0.0f64; 4], [0.0f64; 4]);
    let (cx, cy) = (x.chunks_exact(4), y.chunks_exact(4));
    let tail = cx.remainder().iter().zip(cy.remainder());
    for (a, b) in cx.zip(cy) {
        for l in 0..4 {
            let (u, v) = (a[l].value(), b[l].value());
            max_x[l] = if u.abs() > max_x[l] {
                u.abs()
            } else {
                max_x[l]
            };
            max_y[l] = if v.abs() > max_y[l] {
                v.abs()
            } else {
                max_y[l]
            };
            // 0·u is 0 for a finite u and NaN for ±∞ or NaN (which the maxima would skip).
            poison[l] += u * 0.0 + v * 0.0;
        }
    }
    for (l, (a, b)) in tail.enumerate() {
        let (u, v) = (a.value(), b.value());
        max_x[l] = if u.abs() > max_x[l] {
            u.abs()
        } else {
            max_x[l]
        };
        max_y[l] = if v.abs() > max_y[l] {
            v.abs()
        } else {
            max_y[l]
        };
        poison[l] += u * 0.0 + v * 0.0;
    }
    let fold = |m: [f64; 4]| m.iter().fold(0.0f64, |a, &b| a.max(b));
    let bad = poison.iter().any(|p| p.is_nan());
    [
        sum + carry,
        fold(max_x),
        fold(max_y),
        if bad { 1.0 } else { 0.0 },
    ]
}

impl Solver<f64> {
    /// The adjoint of [`Solver::step`] at (state, controls): `adjoint` enters as the cotangent of
    /// the next state and leaves as that of `state`; `forces_bar` is the cotangent of the step's
    /// forces; the controls' cotangents are accumulated into `controls_bar`.
    pub fn step_vjp(
        &mut self,
        state: &SolverState<f64>,
        controls: &StepControls<f64>,
        forces_bar: Forces<f64>,
        adjoint: &mut SolverState<f64>,
        controls_bar: &mut ControlsBar,
    ) -> Result<()> {
        self.step_vjp_taped(state, controls, None, forces_bar, adjoint, controls_bar)
    }

    /// [`Solver::step_vjp`] with what the forward run of this step recorded
    /// ([`Solver::step_taped`]) instead of recomputing it.
    pub fn step_vjp_taped(
        &mut self,
        state: &SolverState<f64>,
        controls: &StepControls<f64>,
        tape: Option<&StepTape<f64>>,
        forces_bar: Forces<f64>,
        adjoint: &mut SolverState<f64>,
        controls_bar: &mut ControlsBar,
    ) -> Result<()> {
        let config = Arc::clone(&self.config);
        let g = config.grid;
        let n = g.ny;
        let dt = config.dt;
        let mut scratch = self.adjoint.take().unwrap_or_else(|| AdjointScratch {
            ustar_x: vec![0.0; g.cells()],
            ustar_y: vec![0.0; g.cells()],
            bar_x: vec![0.0; g.cells()],
            bar_y: vec![0.0; g.cells()],
            divergence: vec![0.0; g.cells()],
            advection: AdvectionScratch::new(&g),
            forcing_bar: ForcingBarWork::new(self.markers.len()),
            markers_bar: MarkersBar::new(self.markers.len()),
            viscous: ViscousScratch::new(&g, &controls.rheology),
        });
        // Forward recomputation up to the forcing's interpolation, unless taped.
        let (pose, _) = self.pose(state, controls);
        if let Some(body) = &config.body {
            place_markers(body, &pose, &mut self.markers);
        }
        let forcing: &ForcingWork<f64> = match tape {
            Some(t) => &t.forcing,
            None => {
                // u* is only the forcing's input: without a body nothing reads it.
                if config.body.is_some() {
                    self.predictor(
                        state,
                        &controls.rheology,
                        &mut scratch.ustar_x,
                        &mut scratch.ustar_y,
                    );
                    interpolate_markers(
                        &g,
                        &self.markers,
                        dt,
                        &scratch.ustar_x,
                        &scratch.ustar_y,
                        &mut self.forcing,
                    );
                }
                &self.forcing
            }
        };

        // Station keeping: ū_x ← ū_x − ⟨ū_x⟩.
        let [sum, ..] = row_sums(&mut self.rows, |i| {
            [
                adjoint.ux[i * n..(i + 1) * n].iter().sum(),
                0.0,
                0.0,
                0.0,
                0.0,
            ]
        });
        let mean = sum / g.cells() as f64;
        // The element-wise passes run over rows in parallel too: on two threads a serial pass
        // over a 256² field costs as much as a parallel operator's share.
        par_rows(&g, &mut adjoint.ux, |_, row| {
            for v in row {
                *v -= mean;
            }
        });
        // Clock and body: y_cⁿ⁺¹ = y_cⁿ + Δt ḣ(tⁿ + Δt).
        let mut time_bar = adjoint.time;
        let new_time = state.time + dt;
        let (_, t_bar) = config.gait.kinematics_vjp(
            &controls.gait,
            new_time,
            &Kinematics {
                pitch: 0.0,
                pitch_rate: 0.0,
                heave_rate: adjoint.centre_y * dt,
            },
            &mut controls_bar.gait,
        );
        time_bar += t_bar;
        // Projection.
        self.projection
            .project_vjp(&g, &mut adjoint.ux, &mut adjoint.uy, &adjoint.p);
        // Forcing: ū** → ū*.
        if let Some(body) = &config.body {
            immersed_boundary_vjp(
                &g,
                &self.markers,
                dt,
                forcing,
                forces_bar,
                &mut adjoint.ux,
                &mut adjoint.uy,
                &mut scratch.forcing_bar,
                &mut scratch.markers_bar,
            );
            let pose_bar = place_markers_vjp(body, &pose, &scratch.markers_bar);
            adjoint.centre_x += pose_bar.centre_x;
            adjoint.centre_y += pose_bar.centre_y;
            let (offset_bar, t_bar) = config.gait.kinematics_vjp(
                &controls.gait,
                state.time,
                &Kinematics {
                    pitch: pose_bar.pitch,
                    pitch_rate: pose_bar.pitch_rate,
                    heave_rate: pose_bar.heave_rate,
                },
                &mut controls_bar.gait,
            );
            controls_bar.pitch_continuity += offset_bar;
            time_bar += t_bar;
        }
        // Predictor: ūⁿ = ū* + Δt (∂A + ∂∇·τ)ᵀ ū*, P̄ⁿ = P̄ⁿ⁺¹ + div ū*.
        // ū* moves into the scratch (a swap, not a copy) and the advection adjoint writes
        // ū* + Δt (∂A)ᵀū* back over the old buffer.
        std::mem::swap(&mut scratch.bar_x, &mut adjoint.ux);
        std::mem::swap(&mut scratch.bar_y, &mut adjoint.uy);
        advect_vjp_onto(
            &g,
            config.advection,
            dt,
            &state.ux,
            &state.uy,
            dt,
            &scratch.bar_x,
            &scratch.bar_y,
            &mut adjoint.ux,
            &mut adjoint.uy,
            &mut scratch.advection,
        );
        viscous_vjp(
            &g,
            &controls.rheology,
            &state.ux,
            &state.uy,
            dt,
            &scratch.bar_x,
            &scratch.bar_y,
            &mut adjoint.ux,
            &mut adjoint.uy,
            &mut controls_bar.rheology,
            &mut scratch.viscous,
        );
        divergence_part(
            &g,
            &scratch.bar_x,
            &scratch.bar_y,
            0,
            &mut scratch.divergence,
        );
        par_rows(&g, &mut adjoint.p, |i, row| {
            for (p, d) in row.iter_mut().zip(row_at(&scratch.divergence, &g, i, 0)) {
                *p += *d;
            }
        });
        adjoint.time = time_bar;
        self.adjoint = Some(scratch);
        Ok(())
    }
}
