//! Each operator's hand-derived adjoint against its forward-mode linearisation (the dot-product
//! identity ⟨w, J v⟩ = ⟨Jᵀ w, v⟩ at random points, ≤ 1e-12 relative: both sides are exact up to
//! round-off), and against central differences where the operator is smooth.
//! The grid is 20 × 16 (square cells, nx ≠ ny) so an i/j mix-up cannot cancel.

#![allow(clippy::needless_range_loop)]

use std::sync::Arc;

use diffmpc::fluid::advection::{advect, advect_vjp, advect_vjp_onto, AdvectionScratch, Scheme};
use diffmpc::fluid::body::{place_markers, place_markers_vjp, Ellipse, Pose};
use diffmpc::fluid::gait::{Gait, Kinematics};
use diffmpc::fluid::grid::Grid;
use diffmpc::fluid::immersed::{
    immersed_boundary, immersed_boundary_vjp, interpolate_markers, Forces, ForcingBarWork,
    ForcingWork, Markers, MarkersBar, Stencil, CUTOFF_CELLS, STENCIL,
};
use diffmpc::fluid::pressure::Projection;
use diffmpc::fluid::real::{Dual, Real};
use diffmpc::fluid::rheology::{viscous, viscous_vjp, Rheology, ViscousScratch};
use diffmpc::fluid::step::{
    ControlsBar, Solver, SolverConfig, SolverState, StepControls, StepTape,
};

fn grid() -> Grid {
    Grid::new(20, 16, 2.0, 1.6)
}

fn random(n: usize, seed: u64) -> Vec<f64> {
    let mut s = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
        })
        .collect()
}

fn dual(v: &[f64], d: &[f64]) -> Vec<Dual> {
    v.iter().zip(d).map(|(&a, &b)| Dual::new(a, b)).collect()
}

fn tangent(v: &[Dual]) -> Vec<f64> {
    v.iter().map(|x| x.d).collect()
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

fn assert_identity(what: &str, lhs: f64, rhs: f64) {
    let rel = (lhs - rhs).abs() / lhs.abs().max(rhs.abs());
    eprintln!("{what}: {lhs} vs {rhs} (rel {rel:e})");
    assert!(rel <= 1e-12, "{what}: {lhs} vs {rhs} ({rel:e})");
}

/// A velocity field with a mean stream and O(0.3) random structure.
fn velocity(g: &Grid, seed: u64) -> (Vec<f64>, Vec<f64>) {
    let ux = random(g.cells(), seed)
        .iter()
        .map(|v| 0.8 + 0.3 * v)
        .collect();
    let uy = random(g.cells(), seed + 1)
        .iter()
        .map(|v| 0.3 * v)
        .collect();
    (ux, uy)
}

#[test]
fn advection_adjoint_satisfies_the_dot_product_identity_for_every_scheme() {
    let g = grid();
    let (dt, scale) = (0.01, 0.7);
    let (ux, uy) = velocity(&g, 1);
    let (vx, vy) = (random(g.cells(), 3), random(g.cells(), 4));
    let (wx, wy) = (random(g.cells(), 5), random(g.cells(), 6));
    for scheme in [Scheme::Upwind, Scheme::VanLeer, Scheme::Central] {
        let (dx, dy) = (dual(&ux, &vx), dual(&uy, &vy));
        let mut ox = vec![Dual::default(); g.cells()];
        let mut oy = vec![Dual::default(); g.cells()];
        advect(
            &g,
            scheme,
            dt,
            &dx,
            &dy,
            scale,
            &mut ox,
            &mut oy,
            &mut AdvectionScratch::new(&g),
        );
        let lhs = dot(&wx, &tangent(&ox)) + dot(&wy, &tangent(&oy));
        let mut bx = vec![0.0; g.cells()];
        let mut by = vec![0.0; g.cells()];
        advect_vjp(
            &g,
            scheme,
            dt,
            &ux,
            &uy,
            scale,
            &wx,
            &wy,
            &mut bx,
            &mut by,
            &mut AdvectionScratch::new(&g),
        );
        assert_identity(
            &format!("advection {scheme:?}"),
            lhs,
            dot(&bx, &vx) + dot(&by, &vy),
        );
    }
}

#[test]
fn central_advection_adjoint_matches_central_differences() {
    let g = grid();
    let (ux, uy) = velocity(&g, 11);
    let (wx, wy) = (random(g.cells(), 12), random(g.cells(), 13));
    let objective = |ux: &[f64], uy: &[f64]| {
        let mut ox = vec![0.0; g.cells()];
        let mut oy = vec![0.0; g.cells()];
        advect(
            &g,
            Scheme::Central,
            0.01,
            ux,
            uy,
            1.0,
            &mut ox,
            &mut oy,
            &mut AdvectionScratch::new(&g),
        );
        dot(&wx, &ox) + dot(&wy, &oy)
    };
    let mut bx = vec![0.0; g.cells()];
    let mut by = vec![0.0; g.cells()];
    advect_vjp(
        &g,
        Scheme::Central,
        0.01,
        &ux,
        &uy,
        1.0,
        &wx,
        &wy,
        &mut bx,
        &mut by,
        &mut AdvectionScratch::new(&g),
    );
    // Central advection is quadratic, so central differences are exact up to round-off.
    let eps = 1e-4;
    for k in [0, 17, 45, 160, 319] {
        for comp in 0..2 {
            let (mut p, mut m) = ((ux.clone(), uy.clone()), (ux.clone(), uy.clone()));
            if comp == 0 {
                p.0[k] += eps;
                m.0[k] -= eps;
            } else {
                p.1[k] += eps;
                m.1[k] -= eps;
            }
            let fd = (objective(&p.0, &p.1) - objective(&m.0, &m.1)) / (2.0 * eps);
            let ad = if comp == 0 { bx[k] } else { by[k] };
            assert!(
                (fd - ad).abs() <= 1e-8 * ad.abs().max(1.0),
                "cell {k} comp {comp}: fd {fd} vs {ad}"
            );
        }
    }
}

fn rheologies() -> Vec<Rheology<f64>> {
    vec![
        Rheology::Newtonian { viscosity: 0.013 },
        Rheology::CarreauYasuda {
            eta_0: 0.05,
            eta_inf: 0.004,
            lambda: 0.7,
            n: 0.45,
            a: 1.7,
        },
    ]
}

#[test]
fn viscous_stress_adjoint_satisfies_the_dot_product_identity_in_velocity_and_parameters() {
    let g = grid();
    let (ux, uy) = velocity(&g, 21);
    let (vx, vy) = (random(g.cells(), 22), random(g.cells(), 23));
    let (wx, wy) = (random(g.cells(), 24), random(g.cells(), 25));
    let vp = random(5, 26);
    for rheology in rheologies() {
        let mut rd: Rheology<Dual> = rheology.map(Dual::cst);
        let count = rheology.parameter_names().len();
        for k in 0..count {
            let p = rheology.parameters()[k];
            rd.set_parameter(k, Dual::new(p, vp[k] * p));
        }
        let (dx, dy) = (dual(&ux, &vx), dual(&uy, &vy));
        let mut ox = vec![Dual::default(); g.cells()];
        let mut oy = vec![Dual::default(); g.cells()];
        let mut scratch = ViscousScratch::<Dual>::new(&g, &rheology);
        viscous(&g, &rd, &dx, &dy, 0.3, &mut ox, &mut oy, &mut scratch);
        let lhs = dot(&wx, &tangent(&ox)) + dot(&wy, &tangent(&oy));
        let mut bx = vec![0.0; g.cells()];
        let mut by = vec![0.0; g.cells()];
        let mut pb = [0.0; 5];
        let mut s64 = ViscousScratch::<f64>::new(&g, &rheology);
        viscous_vjp(
            &g, &rheology, &ux, &uy, 0.3, &wx, &wy, &mut bx, &mut by, &mut pb, &mut s64,
        );
        let mut rhs = dot(&bx, &vx) + dot(&by, &vy);
        for k in 0..count {
            rhs += pb[k] * vp[k] * rheology.parameters()[k];
        }
        assert_identity(
            &format!("viscous {:?}", rheology.parameter_names()),
            lhs,
            rhs,
        );
    }
}

#[test]
fn carreau_yasuda_parameter_gradients_match_central_differences() {
    let g = grid();
    let (ux, uy) = velocity(&g, 31);
    let (wx, wy) = (random(g.cells(), 32), random(g.cells(), 33));
    let base = rheologies()[1];
    let objective = |r: &Rheology<f64>| {
        let mut ox = vec![0.0; g.cells()];
        let mut oy = vec![0.0; g.cells()];
        let mut scratch = ViscousScratch::<f64>::new(&g, r);
        viscous(&g, r, &ux, &uy, 1.0, &mut ox, &mut oy, &mut scratch);
        dot(&wx, &ox) + dot(&wy, &oy)
    };
    let mut bx = vec![0.0; g.cells()];
    let mut by = vec![0.0; g.cells()];
    let mut pb = [0.0; 5];
    let mut s64 = ViscousScratch::<f64>::new(&g, &base);
    viscous_vjp(
        &g, &base, &ux, &uy, 1.0, &wx, &wy, &mut bx, &mut by, &mut pb, &mut s64,
    );
    for k in 0..5 {
        let p = base.parameters()[k];
        let eps = 1e-5 * p;
        let (mut up, mut down) = (base, base);
        up.set_parameter(k, p + eps);
        down.set_parameter(k, p - eps);
        let fd = (objective(&up) - objective(&down)) / (2.0 * eps);
        // ε = 1e-5 relative: truncation ~1e-10, round-off ~1e-16/1e-5.
        let rel = (fd - pb[k]).abs() / pb[k].abs();
        eprintln!(
            "CY {}: fd {fd} vs adjoint {} (rel {rel:e})",
            base.parameter_names()[k],
            pb[k]
        );
        assert!(rel <= 1e-7, "{}: {rel:e}", base.parameter_names()[k]);
    }
}

#[test]
fn projection_adjoint_satisfies_the_dot_product_identity() {
    let g = grid();
    let (ux, uy) = velocity(&g, 41);
    let p = random(g.cells(), 42);
    let v: Vec<Vec<f64>> = (0..3).map(|k| random(g.cells(), 43 + k)).collect();
    let w: Vec<Vec<f64>> = (0..3).map(|k| random(g.cells(), 53 + k)).collect();
    let mut proj = Projection::new(&g);
    let (mut dx, mut dy, mut dp) = (dual(&ux, &v[0]), dual(&uy, &v[1]), dual(&p, &v[2]));
    proj.project(&g, &mut dx, &mut dy, &mut dp);
    let lhs = dot(&w[0], &tangent(&dx)) + dot(&w[1], &tangent(&dy)) + dot(&w[2], &tangent(&dp));
    let (mut bx, mut by) = (w[0].clone(), w[1].clone());
    proj.project_vjp(&g, &mut bx, &mut by, &w[2]);
    // P̄ passes through unchanged.
    let rhs = dot(&bx, &v[0]) + dot(&by, &v[1]) + dot(&w[2], &v[2]);
    assert_identity("projection", lhs, rhs);
}

/// The kernel's cut-off runs (lo..hi per stencil row) are what a scan of all 16 points with the
/// exact test finds, on the paper's 256² grid and a coarse one, at random positions (including
/// ones that wrap around the box) and at positions exactly on grid lines and cell centres.
#[test]
fn kernel_cut_off_runs_equal_a_full_scan_of_the_stencil() {
    for g in [Grid::new(256, 256, 8.0, 8.0), grid()] {
        let radius2 = (CUTOFF_CELLS * g.h) * (CUTOFF_CELLS * g.h);
        let xs = random(4000, 91);
        let ys = random(4000, 92);
        let mut points: Vec<(f64, f64)> = xs
            .iter()
            .zip(&ys)
            .map(|(&x, &y)| (1.5 * x * g.lx, 1.5 * y * g.ly))
            .collect();
        for k in 0..40 {
            let on_line = k as f64 * g.h;
            points.push((on_line, on_line + 0.5 * g.h));
            points.push((on_line + 0.5 * g.h, on_line));
        }
        for &(x, y) in &points {
            for component in 0..2 {
                let s = Stencil::<f64>::new(&g, component, x, y);
                for a in 0..STENCIL {
                    // The test as the stencil states it: dy² ≤ r² − dx².
                    let room = radius2 - s.dx[a] * s.dx[a];
                    let scan: Vec<usize> = (0..STENCIL)
                        .filter(|&b| s.dy[b] * s.dy[b] <= room)
                        .collect();
                    let expected = match (scan.first(), scan.last()) {
                        (Some(&lo), Some(&hi)) => (lo, hi + 1),
                        _ => (0, 0),
                    };
                    assert_eq!(
                        (s.lo[a] as usize, s.hi[a] as usize),
                        expected,
                        "marker ({x}, {y}), component {component}, row {a}"
                    );
                    assert_eq!(scan.len(), expected.1 - expected.0, "the run is contiguous");
                }
            }
        }
    }
}

fn marker_case(g: &Grid) -> Markers<f64> {
    let body = Ellipse::new(0.4, 0.05, 24);
    let pose = Pose {
        pitch: 0.3,
        pitch_rate: -0.8,
        heave_rate: 0.4,
        centre_x: 0.97,
        // Close to the top edge: the kernel wraps around the periodic box.
        centre_y: 1.45,
    };
    let mut markers = Markers::new(body.len());
    place_markers(&body, &pose, &mut markers);
    let _ = g;
    markers
}

#[test]
fn immersed_boundary_adjoint_satisfies_the_dot_product_identity_in_field_and_markers() {
    let g = grid();
    let dt = 0.01;
    let (ux, uy) = velocity(&g, 61);
    let markers = marker_case(&g);
    let m = markers.len();
    let (vx, vy) = (random(g.cells(), 62), random(g.cells(), 63));
    let vm: Vec<Vec<f64>> = (0..4).map(|k| random(m, 64 + k)).collect();
    let (wx, wy) = (random(g.cells(), 70), random(g.cells(), 71));
    let wf = Forces {
        fx: 0.3,
        fy: -0.7,
        p_osc: 1.1,
    };
    let dm = Markers {
        x: dual(&markers.x, &vm[0]),
        y: dual(&markers.y, &vm[1]),
        velocity_x: dual(&markers.velocity_x, &vm[2]),
        velocity_y: dual(&markers.velocity_y, &vm[3]),
        ds: markers.ds.clone(),
    };
    let (mut dx, mut dy) = (dual(&ux, &vx), dual(&uy, &vy));
    let mut work = ForcingWork::<Dual>::new(m);
    let f = immersed_boundary(&g, &dm, dt, &mut dx, &mut dy, &mut work);
    let lhs = dot(&wx, &tangent(&dx))
        + dot(&wy, &tangent(&dy))
        + wf.fx * f.fx.d
        + wf.fy * f.fy.d
        + wf.p_osc * f.p_osc.d;
    let mut work64 = ForcingWork::<f64>::new(m);
    interpolate_markers(&g, &markers, dt, &ux, &uy, &mut work64);
    let (mut bx, mut by) = (wx.clone(), wy.clone());
    let mut bar = MarkersBar::new(m);
    let mut bar_work = ForcingBarWork::new(m);
    immersed_boundary_vjp(
        &g,
        &markers,
        dt,
        &work64,
        wf,
        &mut bx,
        &mut by,
        &mut bar_work,
        &mut bar,
    );
    let rhs = dot(&bx, &vx)
        + dot(&by, &vy)
        + dot(&bar.x, &vm[0])
        + dot(&bar.y, &vm[1])
        + dot(&bar.velocity_x, &vm[2])
        + dot(&bar.velocity_y, &vm[3]);
    assert_identity("immersed boundary", lhs, rhs);
}

#[test]
fn marker_placement_and_gait_adjoints_satisfy_the_dot_product_identity() {
    let body = Ellipse::new(0.5, 0.06, 30);
    let pose = Pose {
        pitch: 0.21,
        pitch_rate: 0.6,
        heave_rate: -0.3,
        centre_x: 3.0,
        centre_y: 5.1,
    };
    let v = random(5, 81);
    let dpose = Pose {
        pitch: Dual::new(pose.pitch, v[0]),
        pitch_rate: Dual::new(pose.pitch_rate, v[1]),
        heave_rate: Dual::new(pose.heave_rate, v[2]),
        centre_x: Dual::new(pose.centre_x, v[3]),
        centre_y: Dual::new(pose.centre_y, v[4]),
    };
    let mut m = Markers::<Dual>::new(body.len());
    place_markers(&body, &dpose, &mut m);
    let n = body.len();
    let w: Vec<Vec<f64>> = (0..4).map(|k| random(n, 90 + k)).collect();
    let lhs = dot(&w[0], &tangent(&m.x))
        + dot(&w[1], &tangent(&m.y))
        + dot(&w[2], &tangent(&m.velocity_x))
        + dot(&w[3], &tangent(&m.velocity_y));
    let bar = MarkersBar {
        x: w[0].clone(),
        y: w[1].clone(),
        velocity_x: w[2].clone(),
        velocity_y: w[3].clone(),
    };
    let pb = place_markers_vjp(&body, &pose, &bar);
    let rhs = pb.pitch * v[0]
        + pb.pitch_rate * v[1]
        + pb.heave_rate * v[2]
        + pb.centre_x * v[3]
        + pb.centre_y * v[4];
    assert_identity("marker placement", lhs, rhs);

    let gait = Gait {
        modes: 3,
        frequency: 0.7,
        phase_lag: 1.1,
        pitch_offset: 0.05,
    };
    let u = random(12, 101);
    let du = random(12, 102);
    let (t, dt_dir, offset, doff) = (1.37, 0.4, 0.02, -0.9);
    let k = gait.kinematics(
        &dual(&u, &du),
        Dual::new(offset, doff),
        Dual::new(t, dt_dir),
    );
    let wk = Kinematics {
        pitch: 0.3,
        pitch_rate: -1.2,
        heave_rate: 0.8,
    };
    let lhs =
        wk.pitch * k.pitch.d + wk.pitch_rate * k.pitch_rate.d + wk.heave_rate * k.heave_rate.d;
    let mut ub = vec![0.0; 12];
    let (offset_bar, t_bar) = gait.kinematics_vjp(&u, t, &wk, &mut ub);
    assert_identity(
        "gait",
        lhs,
        dot(&ub, &du) + offset_bar * doff + t_bar * dt_dir,
    );
}

#[test]
fn solver_step_adjoint_satisfies_the_dot_product_identity_for_every_scheme_and_rheology() {
    let g = Grid::new(24, 20, 2.4, 2.0);
    for scheme in [Scheme::Upwind, Scheme::VanLeer, Scheme::Central] {
        for rheology in rheologies() {
            let config = Arc::new(SolverConfig {
                grid: g,
                dt: 2e-3,
                background_velocity: 0.9,
                advection: scheme,
                body: Some(Ellipse::new(0.4, 0.05, 28)),
                gait: Gait {
                    modes: 2,
                    frequency: 1.3,
                    phase_lag: 0.4,
                    pitch_offset: 0.1,
                },
                body_force: None,
            });
            let (ux, uy) = velocity(&g, 111);
            let state = SolverState {
                ux,
                uy,
                p: random(g.cells(), 113).iter().map(|v| 1e-3 * v).collect(),
                time: 0.731,
                centre_x: 1.1,
                centre_y: 0.95,
            };
            let controls = StepControls {
                gait: random(8, 114).iter().map(|v| 0.1 * v).collect(),
                pitch_continuity: 0.03,
                rheology,
            };
            // Tangent direction in every input.
            let v_fields: Vec<Vec<f64>> = (0..3).map(|k| random(g.cells(), 120 + k)).collect();
            let v_scalars = random(3, 130);
            let v_gait = random(8, 131);
            let v_offset = 0.7;
            let v_params = random(5, 132);
            let count = rheology.parameter_names().len();
            let mut rd: Rheology<Dual> = rheology.map(Dual::cst);
            for k in 0..count {
                let p = rheology.parameters()[k];
                rd.set_parameter(k, Dual::new(p, v_params[k] * p));
            }
            let ds = SolverState {
                ux: dual(&state.ux, &v_fields[0]),
                uy: dual(&state.uy, &v_fields[1]),
                p: dual(&state.p, &v_fields[2]),
                time: Dual::new(state.time, v_scalars[0]),
                centre_x: Dual::new(state.centre_x, v_scalars[1]),
                centre_y: Dual::new(state.centre_y, v_scalars[2]),
            };
            let dc = StepControls {
                gait: dual(&controls.gait, &v_gait),
                pitch_continuity: Dual::new(controls.pitch_continuity, v_offset),
                rheology: rd,
            };
            let mut dsolver = Solver::<Dual>::new(Arc::clone(&config), &rheology);
            let mut dnext = SolverState::<Dual>::zeros(&g);
            let rec = dsolver.step(&ds, &dc, &mut dnext).unwrap();
            // Cotangents of every output.
            let w_fields: Vec<Vec<f64>> = (0..3).map(|k| random(g.cells(), 140 + k)).collect();
            let w_scalars = random(3, 150);
            let wf = Forces {
                fx: 0.2,
                fy: -0.4,
                p_osc: 0.9,
            };
            let lhs = dot(&w_fields[0], &tangent(&dnext.ux))
                + dot(&w_fields[1], &tangent(&dnext.uy))
                + dot(&w_fields[2], &tangent(&dnext.p))
                + w_scalars[0] * dnext.time.d
                + w_scalars[1] * dnext.centre_x.d
                + w_scalars[2] * dnext.centre_y.d
                + wf.fx * rec.forces.fx.d
                + wf.fy * rec.forces.fy.d
                + wf.p_osc * rec.forces.p_osc.d;
            let mut solver = Solver::<f64>::new(Arc::clone(&config), &rheology);
            let mut adjoint = SolverState {
                ux: w_fields[0].clone(),
                uy: w_fields[1].clone(),
                p: w_fields[2].clone(),
                time: w_scalars[0],
                centre_x: w_scalars[1],
                centre_y: w_scalars[2],
            };
            let mut cb = ControlsBar::new(8);
            let adjoint_in = adjoint.clone();
            solver
                .step_vjp(&state, &controls, wf, &mut adjoint, &mut cb)
                .unwrap();
            // The taped pair (the forward recording u* and the forcing, the adjoint reading them
            // instead of recomputing) gives the same step and the same adjoint, bit for bit,
            // also after another step has rewritten the solver's own scratch.
            let mut taped = Solver::<f64>::new(Arc::clone(&config), &rheology);
            let mut tape = StepTape::new(28);
            let (mut next_taped, mut next_plain) = (SolverState::zeros(&g), SolverState::zeros(&g));
            let record_taped = taped
                .step_taped(&state, &controls, &mut next_taped, Some(&mut tape))
                .unwrap();
            let record_plain = solver.step(&state, &controls, &mut next_plain).unwrap();
            assert_eq!(next_taped, next_plain);
            assert_eq!(record_taped.forces, record_plain.forces);
            taped.step(&next_plain, &controls, &mut next_taped).unwrap();
            let mut adjoint_taped = adjoint_in;
            let mut cb_taped = ControlsBar::new(8);
            taped
                .step_vjp_taped(
                    &state,
                    &controls,
                    Some(&tape),
                    wf,
                    &mut adjoint_taped,
                    &mut cb_taped,
                )
                .unwrap();
            assert_eq!(adjoint_taped, adjoint, "{scheme:?}: taped adjoint");
            assert_eq!(cb_taped, cb, "{scheme:?}: taped control cotangents");
            let mut rhs = dot(&adjoint.ux, &v_fields[0])
                + dot(&adjoint.uy, &v_fields[1])
                + dot(&adjoint.p, &v_fields[2])
                + adjoint.time * v_scalars[0]
                + adjoint.centre_x * v_scalars[1]
                + adjoint.centre_y * v_scalars[2]
                + dot(&cb.gait, &v_gait)
                + cb.pitch_continuity * v_offset;
            for k in 0..count {
                rhs += cb.rheology[k] * v_params[k] * rheology.parameters()[k];
            }
            assert_identity(
                &format!("step {scheme:?} {:?}", rheology.parameter_names()),
                lhs,
                rhs,
            );
        }
    }
}

/// The advection operators written cell by cell straight from their definition (every face
/// evaluated where it is used, plain wrapped indices), in the floating-point order the fast
/// kernels promise: they must agree bit for bit, not just to round-off.
mod advection_reference {
    use diffmpc::fluid::advection::{face_flux, face_flux_partials, Scheme};
    use diffmpc::fluid::grid::Grid;
    use diffmpc::fluid::real::Real;

    fn at<X: Copy>(f: &[X], g: &Grid, i: isize, j: isize) -> X {
        let i = i.rem_euclid(g.nx as isize) as usize;
        let j = j.rem_euclid(g.ny as isize) as usize;
        f[i * g.ny + j]
    }

    #[allow(clippy::too_many_arguments)]
    pub fn advect<T: Real>(
        g: &Grid,
        scheme: Scheme,
        dt: f64,
        ux: &[T],
        uy: &[T],
        scale: f64,
        out_x: &mut [T],
        out_y: &mut [T],
    ) {
        let courant = dt / g.h;
        let c = scale / g.h;
        let x = |i: isize, j: isize| at(ux, g, i, j);
        let y = |i: isize, j: isize| at(uy, g, i, j);
        let flux = |s: [T; 4], a: T| face_flux(scheme, courant, s[0], s[1], s[2], s[3], a);
        let fxx = |i, j| {
            flux(
                [-1, 0, 1, 2].map(|k| x(i + k, j)),
                (x(i, j) + x(i + 1, j)) * 0.5,
            )
        };
        let fyx = |i, j| {
            flux(
                [-1, 0, 1, 2].map(|k| y(i + k, j)),
                (x(i, j) + x(i, j + 1)) * 0.5,
            )
        };
        let fxy = |i, j| {
            flux(
                [-1, 0, 1, 2].map(|k| x(i, j + k)),
                (y(i, j) + y(i + 1, j)) * 0.5,
            )
        };
        let fyy = |i, j| {
            flux(
                [-1, 0, 1, 2].map(|k| y(i, j + k)),
                (y(i, j) + y(i, j + 1)) * 0.5,
            )
        };
        for i in 0..g.nx as isize {
            for j in 0..g.ny as isize {
                let k = i as usize * g.ny + j as usize;
                out_x[k] -= (fxx(i, j) - fxx(i - 1, j) + fxy(i, j) - fxy(i, j - 1)) * c;
                out_y[k] -= (fyx(i, j) - fyx(i - 1, j) + fyy(i, j) - fyy(i, j - 1)) * c;
            }
        }
    }

    #[allow(clippy::too_many_arguments)]
    pub fn advect_vjp(
        g: &Grid,
        scheme: Scheme,
        dt: f64,
        ux: &[f64],
        uy: &[f64],
        scale: f64,
        out_bar_x: &[f64],
        out_bar_y: &[f64],
        ux_bar: &mut [f64],
        uy_bar: &mut [f64],
    ) {
        let courant = dt / g.h;
        let c = scale / g.h;
        let x = |i: isize, j: isize| at(ux, g, i, j);
        let y = |i: isize, j: isize| at(uy, g, i, j);
        let ox = |i: isize, j: isize| at(out_bar_x, g, i, j);
        let oy = |i: isize, j: isize| at(out_bar_y, g, i, j);
        // Φ̄·∂Φ/∂(c₋₁, c₀, c₁, c₂, a) at one face.
        let weighted = |s: [f64; 4], a: f64, phi_bar: f64| {
            let (d, da) = face_flux_partials(scheme, courant, s[0], s[1], s[2], s[3], a);
            [d[0], d[1], d[2], d[3], da].map(|v| phi_bar * v)
        };
        let pxx = |i, j| {
            let s = [-1, 0, 1, 2].map(|k| x(i + k, j));
            weighted(
                s,
                0.5 * (x(i, j) + x(i + 1, j)),
                c * (ox(i + 1, j) - ox(i, j)),
            )
        };
        let pyx = |i, j| {
            let s = [-1, 0, 1, 2].map(|k| y(i + k, j));
            weighted(
                s,
                0.5 * (x(i, j) + x(i, j + 1)),
                c * (oy(i + 1, j) - oy(i, j)),
            )
        };
        let pxy = |i, j| {
            let s = [-1, 0, 1, 2].map(|k| x(i, j + k));
            weighted(
                s,
                0.5 * (y(i, j) + y(i + 1, j)),
                c * (ox(i, j + 1) - ox(i, j)),
            )
        };
        let pyy = |i, j| {
            let s = [-1, 0, 1, 2].map(|k| y(i, j + k));
            weighted(
                s,
                0.5 * (y(i, j) + y(i, j + 1)),
                c * (oy(i, j + 1) - oy(i, j)),
            )
        };
        for i in 0..g.nx as isize {
            for j in 0..g.ny as isize {
                let k = i as usize * g.ny + j as usize;
                ux_bar[k] += pxx(i + 1, j)[0]
                    + pxx(i, j)[1]
                    + pxx(i - 1, j)[2]
                    + pxx(i - 2, j)[3]
                    + pxy(i, j + 1)[0]
                    + pxy(i, j)[1]
                    + pxy(i, j - 1)[2]
                    + pxy(i, j - 2)[3]
                    + 0.5 * (pxx(i, j)[4] + pxx(i - 1, j)[4])
                    + 0.5 * (pyx(i, j)[4] + pyx(i, j - 1)[4]);
                uy_bar[k] += pyx(i + 1, j)[0]
                    + pyx(i, j)[1]
                    + pyx(i - 1, j)[2]
                    + pyx(i - 2, j)[3]
                    + pyy(i, j + 1)[0]
                    + pyy(i, j)[1]
                    + pyy(i, j - 1)[2]
                    + pyy(i, j - 2)[3]
                    + 0.5 * (pxy(i, j)[4] + pxy(i - 1, j)[4])
                    + 0.5 * (pyy(i, j)[4] + pyy(i, j - 1)[4]);
            }
        }
    }
}

/// Values on a coarse lattice as well as generic ones, so that exact ties (a = 0, pq = 0,
/// p + q = 0) hit every select of the schemes.
fn advection_field(g: &Grid, seed: u64, coarse: bool) -> Vec<f64> {
    random(g.cells(), seed)
        .into_iter()
        .map(|v| if coarse { (v * 2.0).round() * 0.5 } else { v })
        .collect()
}

fn assert_bitwise(what: &str, fast: &[f64], reference: &[f64]) {
    for (k, (a, b)) in fast.iter().zip(reference).enumerate() {
        assert!(
            a.to_bits() == b.to_bits(),
            "{what}: entry {k}: {a:e} vs reference {b:e}"
        );
    }
}

#[test]
fn advection_kernels_match_the_cell_by_cell_reference_bit_for_bit() {
    // Small grids wrap in every column and row; 3 tasks split the rows unevenly.
    let sizes = [(4, 4), (8, 6), (5, 7), (64, 48), (256, 256)];
    for threads in [1, 2, 3] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            for (n, &(nx, ny)) in sizes.iter().enumerate() {
                if threads != 2 && nx * ny > 64 * 48 {
                    continue;
                }
                let g = Grid::new(nx, ny, 0.1 * nx as f64, 0.1 * ny as f64);
                for coarse in [false, true] {
                    let seed = 100 * n as u64 + 10 * coarse as u64;
                    let (ux, uy) = (
                        advection_field(&g, seed, coarse),
                        advection_field(&g, seed + 1, coarse),
                    );
                    let (vx, vy) = (random(g.cells(), seed + 2), random(g.cells(), seed + 3));
                    let (wx, wy) = (
                        advection_field(&g, seed + 4, coarse),
                        advection_field(&g, seed + 5, coarse),
                    );
                    let (bx0, by0) = (random(g.cells(), seed + 6), random(g.cells(), seed + 7));
                    // Δt/h = 0.3: the van Leer prefactor 1 − |a|Δt/h changes sign inside the range.
                    let (dt, scale) = (0.03, 0.7);
                    for scheme in [Scheme::Upwind, Scheme::VanLeer, Scheme::Central] {
                        let what =
                            format!("{nx}x{ny} {threads} threads {scheme:?} coarse {coarse}");
                        let mut scratch = AdvectionScratch::<f64>::new(&g);
                        let (mut fx, mut fy) = (bx0.clone(), by0.clone());
                        let (mut rx, mut ry) = (bx0.clone(), by0.clone());
                        advect(
                            &g,
                            scheme,
                            dt,
                            &ux,
                            &uy,
                            scale,
                            &mut fx,
                            &mut fy,
                            &mut scratch,
                        );
                        advection_reference::advect(
                            &g, scheme, dt, &ux, &uy, scale, &mut rx, &mut ry,
                        );
                        assert_bitwise(&format!("advect x {what}"), &fx, &rx);
                        assert_bitwise(&format!("advect y {what}"), &fy, &ry);

                        let (dx, dy) = (dual(&ux, &vx), dual(&uy, &vy));
                        let start = dual(&bx0, &by0);
                        let mut scratch_d = AdvectionScratch::<Dual>::new(&g);
                        let (mut fx, mut fy) = (start.clone(), start.clone());
                        let (mut rx, mut ry) = (start.clone(), start.clone());
                        advect(
                            &g,
                            scheme,
                            dt,
                            &dx,
                            &dy,
                            scale,
                            &mut fx,
                            &mut fy,
                            &mut scratch_d,
                        );
                        advection_reference::advect(
                            &g, scheme, dt, &dx, &dy, scale, &mut rx, &mut ry,
                        );
                        for (f, r, c) in [(&fx, &rx, "x"), (&fy, &ry, "y")] {
                            let parts = |v: &[Dual]| {
                                (v.iter().map(|d| d.v).collect::<Vec<_>>(), tangent(v))
                            };
                            let ((fv, fd), (rv, rd)) = (parts(f), parts(r));
                            assert_bitwise(&format!("dual advect {c} value {what}"), &fv, &rv);
                            assert_bitwise(&format!("dual advect {c} tangent {what}"), &fd, &rd);
                        }

                        let (mut fx, mut fy) = (bx0.clone(), by0.clone());
                        let (mut rx, mut ry) = (bx0.clone(), by0.clone());
                        advect_vjp(
                            &g,
                            scheme,
                            dt,
                            &ux,
                            &uy,
                            scale,
                            &wx,
                            &wy,
                            &mut fx,
                            &mut fy,
                            &mut scratch,
                        );
                        advection_reference::advect_vjp(
                            &g, scheme, dt, &ux, &uy, scale, &wx, &wy, &mut rx, &mut ry,
                        );
                        assert_bitwise(&format!("advect_vjp x {what}"), &fx, &rx);
                        assert_bitwise(&format!("advect_vjp y {what}"), &fy, &ry);

                        // Onto its own cotangent (the step's form): ō copied into ū, then
                        // accumulated onto, bit for bit; the output starts as garbage.
                        let (mut rx, mut ry) = (wx.clone(), wy.clone());
                        advection_reference::advect_vjp(
                            &g, scheme, dt, &ux, &uy, scale, &wx, &wy, &mut rx, &mut ry,
                        );
                        let (mut fx, mut fy) =
                            (vec![f64::NAN; g.cells()], vec![f64::NAN; g.cells()]);
                        advect_vjp_onto(
                            &g,
                            scheme,
                            dt,
                            &ux,
                            &uy,
                            scale,
                            &wx,
                            &wy,
                            &mut fx,
                            &mut fy,
                            &mut scratch,
                        );
                        assert_bitwise(&format!("advect_vjp_onto x {what}"), &fx, &rx);
                        assert_bitwise(&format!("advect_vjp_onto y {what}"), &fy, &ry);
                    }
                }
            }
        });
    }
}
