//! Immersed-boundary direct forcing (REFERENCE_SCHEME.md §5.3 and §6) and its adjoint.
//!
//! With the Gaussian φ(d) = exp(−½(d/h)²)/(h√(2π)) (σ = h), for each velocity component α on its
//! own staggered points:
//! - interpolation ũ_l = Σ u*[i,j] φ(x_i − X_l) φ(y_j − Y_l) h² (2-D normalised);
//! - marker force F_l = (U_l − ũ_l)/Δt, the force the body puts on the fluid;
//! - spreading with the radial 1-D-normalised kernel, f = Σ_l F_l ΔS_l φ(|x − X_l|)
//!   = h√(2π) Σ_l F_l ΔS_l φ(x − X_l) φ(y − Y_l); then u** = u* + Δt f.
//!
//! The kernel is truncated to the points within 7h of the marker (the tail below is < 3e-11 of
//! the peak) with periodic wrap-around: the stencil is the 16 × 16 block i0 … i0+15 with
//! i0 = ⌊X_w/h − o_x⌋ − 7 around the wrapped marker X_w. All markers are interpolated before any
//! force is spread (one forcing pass, jax_ib's order), so both passes see the same u*.

use super::grid::Grid;
use super::real::Real;

/// Points per direction of the truncated kernel's stencil.
pub const STENCIL: usize = 16;
/// Cut-off radius of the kernel in cells.
pub const CUTOFF_CELLS: f64 = 7.0;

/// The kernel weights of one marker for one component.
#[derive(Debug, Clone, Copy)]
pub struct Stencil<T> {
    pub i: [usize; STENCIL],
    pub j: [usize; STENCIL],
    /// φ(x_i − X) and φ(y_j − Y).
    pub wx: [T; STENCIL],
    pub wy: [T; STENCIL],
    /// Displacements x_i − X, y_j − Y (values; for the cut-off and the adjoint).
    pub dx: [f64; STENCIL],
    pub dy: [f64; STENCIL],
    /// For each a, the points b in lo[a]..hi[a] lie inside the cut-off disc (dy is monotone in b,
    /// so they are contiguous).
    pub lo: [u8; STENCIL],
    pub hi: [u8; STENCIL],
}

impl<T: Real> Default for Stencil<T> {
    fn default() -> Self {
        Stencil {
            i: [0; STENCIL],
            j: [0; STENCIL],
            wx: [T::default(); STENCIL],
            wy: [T::default(); STENCIL],
            dx: [0.0; STENCIL],
            dy: [0.0; STENCIL],
            lo: [0; STENCIL],
            hi: [0; STENCIL],
        }
    }
}

/// Staggering offsets (in cells) of u_x and u_y.
pub const OFFSETS: [(f64, f64); 2] = [(1.0, 0.5), (0.5, 1.0)];

/// e^{-1}, the ratio of successive Gaussian recurrence factors.
const INV_E: f64 = 0.36787944117144233;

/// One axis of the stencil: indices, weights and displacements for a marker coordinate.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn axis<T: Real>(
    coordinate: T,
    length: f64,
    cells: usize,
    h: f64,
    offset: f64,
    index: &mut [usize; STENCIL],
    weight: &mut [T; STENCIL],
    displacement: &mut [f64; STENCIL],
) {
    let wrapped = coordinate - length * (coordinate.value() / length).floor();
    let first = (wrapped.value() / h - offset).floor() as isize - (STENCIL as isize / 2 - 1);
    // φ at equally spaced points by recurrence (two exponentials instead of sixteen):
    // with r_a = d_a/h, φ_{a+1} = φ_a·q_a, q_a = exp(−r_a − ½), q_{a+1} = q_a/e.
    let r0 = (wrapped * -1.0 + (first as f64 + offset) * h) / h;
    let mut w = (r0 * r0 * -0.5).exp() * (1.0 / (h * (2.0 * std::f64::consts::PI).sqrt()));
    let mut q = (r0 * -1.0 - 0.5).exp();
    let mut ii = first.rem_euclid(cells as isize) as usize;
    for a in 0..STENCIL {
        index[a] = ii;
        ii = if ii + 1 == cells { 0 } else { ii + 1 };
        weight[a] = w;
        displacement[a] = (r0.value() + a as f64) * h;
        w *= q;
        q = q * INV_E;
    }
}

/// For every row a, the run lo..hi of points b with dy[b]² ≤ r² − dx[a]² ((0, 0) when there is
/// none). dy grows with b, so the points inside are one run around dy = 0 and the points before
/// it are exactly the outside ones with dy < 0: counting both gives the run a scan for its two
/// ends would find, without data-dependent branches (a 16 × 16 comparison that vectorises; the
/// scan's mispredicted exits were most of the stencil's cost, and this runs for every marker in
/// every step).
#[inline(always)]
fn inside_runs(
    dx: &[f64; STENCIL],
    dy: &[f64; STENCIL],
    radius2: f64,
    lo: &mut [u8; STENCIL],
    hi: &mut [u8; STENCIL],
) {
    let dy2: [f64; STENCIL] = std::array::from_fn(|b| dy[b] * dy[b]);
    for a in 0..STENCIL {
        let room = radius2 - dx[a] * dx[a];
        let (mut count, mut below) = (0u8, 0u8);
        for b in 0..STENCIL {
            let inside = dy2[b] <= room;
            count += inside as u8;
            below += (!inside && dy[b] < 0.0) as u8;
        }
        let any = count > 0;
        lo[a] = if any { below } else { 0 };
        hi[a] = if any { below + count } else { 0 };
    }
}

impl<T: Real> Stencil<T> {
    pub fn new(grid: &Grid, component: usize, x: T, y: T) -> Self {
        let (ox, oy) = OFFSETS[component];
        let mut s = Stencil::default();
        axis(
            x, grid.lx, grid.nx, grid.h, ox, &mut s.i, &mut s.wx, &mut s.dx,
        );
        axis(
            y, grid.ly, grid.ny, grid.h, oy, &mut s.j, &mut s.wy, &mut s.dy,
        );
        let radius2 = (CUTOFF_CELLS * grid.h) * (CUTOFF_CELLS * grid.h);
        inside_runs(&s.dx, &s.dy, radius2, &mut s.lo, &mut s.hi);
        s
    }

    /// The points b of row a inside the cut-off.
    #[inline(always)]
    pub fn range(&self, a: usize) -> std::ops::Range<usize> {
        self.lo[a] as usize..self.hi[a] as usize
    }

    /// Whether the stencil's columns run without wrapping (j[b] = j[0] + b).
    #[inline(always)]
    pub fn contiguous(&self, ny: usize) -> bool {
        self.j[0] + STENCIL <= ny
    }

    /// Whether point (a, b) is inside the cut-off radius.
    #[inline(always)]
    pub fn inside(&self, a: usize, b: usize, radius2: f64) -> bool {
        self.dx[a] * self.dx[a] + self.dy[b] * self.dy[b] <= radius2
    }
}

/// The marker set the forcing acts on, in world coordinates (m, m/s).
#[derive(Debug, Clone, Default)]
pub struct Markers<T> {
    pub x: Vec<T>,
    pub y: Vec<T>,
    pub velocity_x: Vec<T>,
    pub velocity_y: Vec<T>,
    /// ΔS_l = |X_{l+1} − X_l|, the arc length owned by marker l.
    pub ds: Vec<f64>,
}

impl<T: Real> Markers<T> {
    pub fn new(count: usize) -> Self {
        Markers {
            x: vec![T::default(); count],
            y: vec![T::default(); count],
            velocity_x: vec![T::default(); count],
            velocity_y: vec![T::default(); count],
            ds: vec![0.0; count],
        }
    }

    pub fn len(&self) -> usize {
        self.x.len()
    }

    pub fn is_empty(&self) -> bool {
        self.x.is_empty()
    }

    pub fn velocity(&self, component: usize) -> &[T] {
        if component == 0 {
            &self.velocity_x
        } else {
            &self.velocity_y
        }
    }
}

/// The integrated forces of one forcing pass: F = Σ_l F_l ΔS_l and P_osc = Σ_l F_l·U_l ΔS_l.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Forces<T> {
    pub fx: T,
    pub fy: T,
    pub p_osc: T,
}

/// Per-component scratch of the forcing (kept between the forward and its adjoint).
#[derive(Debug, Clone, Default)]
pub struct ComponentWork<T> {
    pub stencils: Vec<Stencil<T>>,
    /// ũ_l (interpolated u*).
    pub interpolated: Vec<T>,
    /// F_l = (U_l − ũ_l)/Δt.
    pub force: Vec<T>,
    /// h²·∂ũ_l/∂(X_l, Y_l) ([`position_sums`]): all the adjoint needs of u*. Filled by
    /// [`interpolate_markers`] and [`immersed_boundary_taped`], not by the plain forward.
    pub position_sums: Vec<[f64; 2]>,
}

/// Scratch of the forcing for both components.
#[derive(Debug, Clone, Default)]
pub struct ForcingWork<T> {
    pub components: [ComponentWork<T>; 2],
}

impl<T: Real> ForcingWork<T> {
    pub fn new(markers: usize) -> Self {
        let c = || ComponentWork {
            stencils: vec![Stencil::default(); markers],
            interpolated: vec![T::default(); markers],
            force: vec![T::default(); markers],
            position_sums: vec![[0.0; 2]; markers],
        };
        ForcingWork {
            components: [c(), c()],
        }
    }
}

/// ũ at one marker from a stencil.
#[inline(always)]
fn interpolate_one<T: Real>(field: &[T], s: &Stencil<T>, ny: usize, h2: f64) -> T {
    let mut acc = T::cst(0.0);
    let first = s.j[0];
    for a in 0..STENCIL {
        let row = &field[s.i[a] * ny..(s.i[a] + 1) * ny];
        let mut line = T::cst(0.0);
        let range = s.range(a);
        if s.contiguous(ny) {
            // The same sum over a plain slice: no index loads, no bounds check per point.
            let values = &row[first + range.start..first + range.end];
            for (&v, &w) in values.iter().zip(&s.wy[range]) {
                line += v * w;
            }
        } else {
            for b in range {
                line += row[s.j[b]] * s.wy[b];
            }
        }
        acc += line * s.wx[a];
    }
    acc * h2
}

/// Σ_a φ_a (x_a − X) Σ_b u_ab φ_b and Σ_a φ_a Σ_b u_ab φ_b (y_b − Y) over the stencil, i.e.
/// h²·∂ũ/∂(X, Y) of the interpolation (∂φ(x − X)/∂X = φ·(x − X)/h²): what the interpolation's
/// adjoint needs of the field. One function for the tape and the recomputing adjoint, so both
/// give the same bits.
#[inline(always)]
fn position_sums<T: Real>(field: &[T], s: &Stencil<T>, ny: usize) -> [f64; 2] {
    let (mut sum_dx, mut sum_dy) = (0.0, 0.0);
    for a in 0..STENCIL {
        let row = &field[s.i[a] * ny..(s.i[a] + 1) * ny];
        let (mut line, mut line_dy) = (0.0, 0.0);
        for b in s.range(a) {
            let v = row[s.j[b]].value() * s.wy[b].value();
            line += v;
            line_dy += v * s.dy[b];
        }
        let wx = s.wx[a].value();
        sum_dx += line * wx * s.dx[a];
        sum_dy += line_dy * wx;
    }
    [sum_dx, sum_dy]
}

/// field += coefficient · φ(x − X)φ(y − Y) over the stencil.
#[inline(always)]
fn spread_one<T: Real>(field: &mut [T], s: &Stencil<T>, ny: usize, coefficient: T) {
    let first = s.j[0];
    let contiguous = s.contiguous(ny);
    for a in 0..STENCIL {
        let wa = s.wx[a] * coefficient;
        let row = &mut field[s.i[a] * ny..(s.i[a] + 1) * ny];
        let range = s.range(a);
        if contiguous {
            // Independent updates of a plain slice: LLVM vectorises this loop.
            let targets = &mut row[first + range.start..first + range.end];
            for (v, &w) in targets.iter_mut().zip(&s.wy[range]) {
                *v += wa * w;
            }
        } else {
            for b in range {
                row[s.j[b]] += wa * s.wy[b];
            }
        }
    }
}

/// Interpolation of u* at every marker and the marker forces F_l = (U_l − ũ_l)/Δt.
fn interpolate_component<T: Real>(
    grid: &Grid,
    component: usize,
    markers: &Markers<T>,
    dt: f64,
    field: &[T],
    work: &mut ComponentWork<T>,
    with_position_sums: bool,
) {
    let h = grid.h;
    let velocity = markers.velocity(component);
    for l in 0..markers.len() {
        let s = Stencil::new(grid, component, markers.x[l], markers.y[l]);
        let u = interpolate_one(field, &s, grid.ny, h * h);
        if with_position_sums {
            work.position_sums[l] = position_sums(field, &s, grid.ny);
        }
        work.stencils[l] = s;
        work.interpolated[l] = u;
        work.force[l] = (velocity[l] - u) / dt;
    }
}

/// field ← field + Δt·f with f the spread marker forces of `work`.
fn spread_component<T: Real>(
    grid: &Grid,
    markers: &Markers<T>,
    dt: f64,
    field: &mut [T],
    work: &ComponentWork<T>,
) {
    let h = grid.h;
    // The radial 1-D-normalised kernel is h√(2π) times the separable 2-D one.
    let spread_scale = dt * h * (2.0 * std::f64::consts::PI).sqrt();
    for l in 0..markers.len() {
        let coefficient = work.force[l] * (markers.ds[l] * spread_scale);
        spread_one(field, &work.stencils[l], grid.ny, coefficient);
    }
}

/// The interpolation half of [`immersed_boundary`] (what its adjoint recomputes), with the
/// position sums its adjoint reads.
pub fn interpolate_markers<T: Real>(
    grid: &Grid,
    markers: &Markers<T>,
    dt: f64,
    ux: &[T],
    uy: &[T],
    work: &mut ForcingWork<T>,
) {
    let [wx, wy] = &mut work.components;
    rayon::join(
        || interpolate_component(grid, 0, markers, dt, ux, wx, true),
        || interpolate_component(grid, 1, markers, dt, uy, wy, true),
    );
}

/// One direct-forcing pass on u* (in place, u* → u**), returning the integrated forces.
pub fn immersed_boundary<T: Real>(
    grid: &Grid,
    markers: &Markers<T>,
    dt: f64,
    ux: &mut [T],
    uy: &mut [T],
    work: &mut ForcingWork<T>,
) -> Forces<T> {
    immersed_boundary_taped(grid, markers, dt, ux, uy, work, false)
}

/// [`immersed_boundary`], also filling `work`'s position sums when `for_adjoint` (before u* is
/// overwritten): `work` then holds all its adjoint needs, and u* need not be kept.
pub fn immersed_boundary_taped<T: Real>(
    grid: &Grid,
    markers: &Markers<T>,
    dt: f64,
    ux: &mut [T],
    uy: &mut [T],
    work: &mut ForcingWork<T>,
    for_adjoint: bool,
) -> Forces<T> {
    let [wx, wy] = &mut work.components;
    rayon::join(
        || {
            interpolate_component(grid, 0, markers, dt, ux, wx, for_adjoint);
            spread_component(grid, markers, dt, ux, wx);
        },
        || {
            interpolate_component(grid, 1, markers, dt, uy, wy, for_adjoint);
            spread_component(grid, markers, dt, uy, wy);
        },
    );
    let mut forces = Forces {
        fx: T::cst(0.0),
        fy: T::cst(0.0),
        p_osc: T::cst(0.0),
    };
    for l in 0..markers.len() {
        let gx = wx.force[l] * markers.ds[l];
        let gy = wy.force[l] * markers.ds[l];
        forces.fx += gx;
        forces.fy += gy;
        forces.p_osc += gx * markers.velocity_x[l] + gy * markers.velocity_y[l];
    }
    forces
}

/// Cotangents of the markers' positions and velocities.
#[derive(Debug, Clone, Default)]
pub struct MarkersBar {
    pub x: Vec<f64>,
    pub y: Vec<f64>,
    pub velocity_x: Vec<f64>,
    pub velocity_y: Vec<f64>,
}

impl MarkersBar {
    pub fn new(count: usize) -> Self {
        MarkersBar {
            x: vec![0.0; count],
            y: vec![0.0; count],
            velocity_x: vec![0.0; count],
            velocity_y: vec![0.0; count],
        }
    }
}

/// Per-component marker cotangents (position x, position y, velocity), summed after the join.
#[derive(Debug, Clone, Default)]
pub struct ComponentBar {
    x: Vec<f64>,
    y: Vec<f64>,
    velocity: Vec<f64>,
}

/// Scratch of the forcing's adjoint.
#[derive(Debug, Clone, Default)]
pub struct ForcingBarWork {
    components: [ComponentBar; 2],
}

impl ForcingBarWork {
    pub fn new(markers: usize) -> Self {
        let c = || ComponentBar {
            x: vec![0.0; markers],
            y: vec![0.0; markers],
            velocity: vec![0.0; markers],
        };
        ForcingBarWork {
            components: [c(), c()],
        }
    }
}

/// Adjoint of interpolation + spreading of one component: `field_bar` enters as ū** and leaves
/// as ū*; `work` holds the forward pass's stencils, forces and position sums (u* itself is not
/// needed).
#[allow(clippy::too_many_arguments)]
fn force_component_vjp(
    grid: &Grid,
    component: usize,
    markers: &Markers<f64>,
    dt: f64,
    work: &ComponentWork<f64>,
    forces_bar: (f64, f64),
    field_bar: &mut [f64],
    bar: &mut ComponentBar,
) {
    let h = grid.h;
    let ny = grid.ny;
    let inv_h2 = 1.0 / (h * h);
    let spread_scale = dt * h * (2.0 * std::f64::consts::PI).sqrt();
    let velocity = markers.velocity(component);
    let (f_bar, p_osc_bar) = forces_bar;
    // Spreading: coefficient_l = F_l ΔS_l·Δt h√(2π); read ū** before the interpolation adjoint
    // changes it.
    let mut f_marker_bar = std::mem::take(&mut bar.velocity);
    for l in 0..markers.len() {
        let s = &work.stencils[l];
        let (mut sum, mut sum_dx, mut sum_dy) = (0.0, 0.0, 0.0);
        for a in 0..STENCIL {
            let row = &field_bar[s.i[a] * ny..(s.i[a] + 1) * ny];
            let (mut line, mut line_dy) = (0.0, 0.0);
            for b in s.range(a) {
                let v = row[s.j[b]] * s.wy[b];
                line += v;
                line_dy += v * s.dy[b];
            }
            sum += line * s.wx[a];
            sum_dx += line * s.wx[a] * s.dx[a];
            sum_dy += line_dy * s.wx[a];
        }
        let coefficient = work.force[l] * markers.ds[l] * spread_scale;
        // ∂φ(x_i − X)/∂X = φ·(x_i − X)/h².
        bar.x[l] = coefficient * sum_dx * inv_h2;
        bar.y[l] = coefficient * sum_dy * inv_h2;
        // Ḡ_l (G = F ΔS) from the spreading and the two force outputs, then F̄ = Ḡ ΔS.
        let g_bar = sum * spread_scale + f_bar + p_osc_bar * velocity[l];
        f_marker_bar[l] = g_bar * markers.ds[l];
    }
    // F = (U − ũ)/Δt and the interpolation.
    for l in 0..markers.len() {
        let s = &work.stencils[l];
        let force_bar = f_marker_bar[l];
        let interp_bar = -force_bar / dt;
        let w = interp_bar * h * h;
        for a in 0..STENCIL {
            let wa = w * s.wx[a];
            let row_bar = &mut field_bar[s.i[a] * ny..(s.i[a] + 1) * ny];
            for b in s.range(a) {
                row_bar[s.j[b]] += wa * s.wy[b];
            }
        }
        let [sum_dx, sum_dy] = work.position_sums[l];
        bar.x[l] += w * sum_dx * inv_h2;
        bar.y[l] += w * sum_dy * inv_h2;
        // U_l enters F directly and P_osc through G·U.
        f_marker_bar[l] = force_bar / dt + p_osc_bar * work.force[l] * markers.ds[l];
    }
    bar.velocity = f_marker_bar;
}

/// The adjoint of [`immersed_boundary`]: ū** → ū* in place, marker cotangents written into
/// `markers_bar` (overwritten). `work` is the forward pass's scratch with its position sums
/// ([`interpolate_markers`] or [`immersed_boundary_taped`] for the adjoint).
#[allow(clippy::too_many_arguments)]
pub fn immersed_boundary_vjp(
    grid: &Grid,
    markers: &Markers<f64>,
    dt: f64,
    work: &ForcingWork<f64>,
    forces_bar: Forces<f64>,
    ux_bar: &mut [f64],
    uy_bar: &mut [f64],
    bar_work: &mut ForcingBarWork,
    markers_bar: &mut MarkersBar,
) {
    let [bx, by] = &mut bar_work.components;
    let [wx, wy] = &work.components;
    rayon::join(
        || {
            force_component_vjp(
                grid,
                0,
                markers,
                dt,
                wx,
                (forces_bar.fx, forces_bar.p_osc),
                ux_bar,
                bx,
            )
        },
        || {
            force_component_vjp(
                grid,
                1,
                markers,
                dt,
                wy,
                (forces_bar.fy, forces_bar.p_osc),
                uy_bar,
                by,
            )
        },
    );
    for l in 0..markers.len() {
        markers_bar.x[l] = bx.x[l] + by.x[l];
        markers_bar.y[l] = bx.y[l] + by.y[l];
        markers_bar.velocity_x[l] = bx.velocity[l];
        markers_bar.velocity_y[l] = by.velocity[l];
    }
}
