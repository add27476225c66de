//! Physics checks of the solver: Taylor–Green decay, the immersed boundary on a fixed foil,
//! and the Carreau–Yasuda law (Newtonian limit, Kolmogorov-forced shear flow).

#![allow(clippy::needless_range_loop)]

use std::sync::Arc;

use diffmpc::fluid::advection::Scheme;
use diffmpc::fluid::body::Ellipse;
use diffmpc::fluid::gait::Gait;
use diffmpc::fluid::grid::{max_abs_divergence, Grid};
use diffmpc::fluid::immersed::{interpolate_markers, ForcingWork, Markers};
use diffmpc::fluid::rheology::Rheology;
use diffmpc::fluid::step::{BodyForce, Solver, SolverConfig, SolverState, StepControls};

const TAU: f64 = 2.0 * std::f64::consts::PI;

fn still_gait() -> Gait {
    Gait {
        modes: 1,
        frequency: 1.0,
        phase_lag: 0.0,
        pitch_offset: 0.0,
    }
}

fn solver(
    grid: Grid,
    dt: f64,
    u: f64,
    scheme: Scheme,
    body: Option<Ellipse>,
    rheology: Rheology<f64>,
    force: Option<BodyForce>,
) -> (Solver<f64>, StepControls<f64>) {
    let config = SolverConfig {
        grid,
        dt,
        background_velocity: u,
        advection: scheme,
        body,
        gait: still_gait(),
        body_force: force,
    };
    (
        Solver::new(Arc::new(config), &rheology),
        StepControls {
            gait: vec![0.0; 4],
            pitch_continuity: 0.0,
            rheology,
        },
    )
}

/// The discrete Taylor–Green mode u = (sin kx cos ky, −cos kx sin ky) on the MAC points (exactly
/// divergence-free on the grid), k = 2π/L.
fn taylor_green(grid: &Grid) -> (Vec<f64>, Vec<f64>) {
    let k = TAU / grid.lx;
    let h = grid.h;
    let mut ux = vec![0.0; grid.cells()];
    let mut uy = vec![0.0; grid.cells()];
    for i in 0..grid.nx {
        for j in 0..grid.ny {
            let (xf, yc) = ((i as f64 + 1.0) * h, (j as f64 + 0.5) * h);
            let (xc, yf) = ((i as f64 + 0.5) * h, (j as f64 + 1.0) * h);
            ux[grid.idx(i, j)] = (k * xf).sin() * (k * yc).cos();
            uy[grid.idx(i, j)] = -(k * xc).cos() * (k * yf).sin();
        }
    }
    (ux, uy)
}

fn amplitude(s: &SolverState<f64>, mode: &(Vec<f64>, Vec<f64>)) -> f64 {
    let dot: f64 =
        s.ux.iter()
            .zip(&mode.0)
            .chain(s.uy.iter().zip(&mode.1))
            .map(|(a, b)| a * b)
            .sum();
    let norm: f64 = mode.0.iter().chain(&mode.1).map(|a| a * a).sum();
    dot / norm
}

/// Runs the Taylor–Green vortex of amplitude `a0` for `steps` steps; returns the final amplitude.
fn run_taylor_green(n: usize, nu: f64, dt: f64, steps: usize, a0: f64, scheme: Scheme) -> f64 {
    let grid = Grid::new(n, n, TAU, TAU);
    let (mut solver, controls) = solver(
        grid,
        dt,
        0.0,
        scheme,
        None,
        Rheology::Newtonian { viscosity: nu },
        None,
    );
    let mode = taylor_green(&grid);
    let mut s = SolverState::zeros(&grid);
    for k in 0..grid.cells() {
        s.ux[k] = a0 * mode.0[k];
        s.uy[k] = a0 * mode.1[k];
    }
    let mut next = s.clone();
    for _ in 0..steps {
        solver.step(&s, &controls, &mut next).unwrap();
        std::mem::swap(&mut s, &mut next);
        assert!(max_abs_divergence(&grid, &s.ux, &s.uy) <= 1e-12 * a0.max(1e-300) / 1e-3);
        let mean: f64 = s.ux.iter().sum::<f64>() / grid.cells() as f64;
        assert!(mean.abs() <= 1e-15);
    }
    amplitude(&s, &mode)
}

#[test]
fn taylor_green_decays_at_the_rate_of_the_discrete_operator() {
    // Forward Euler on the 5-point Laplacian multiplies the mode by 1 + νΔt λ_h per step, with
    // λ_h = −(8/h²) sin²(kh/2). The central scheme conserves energy on the MAC grid and the mode's
    // self-interaction only feeds 0 and 2k modes, so advection changes the amplitude at O(a0²)
    // relative: a0 = 1e-4 puts that below 1e-10.
    let (n, nu, steps) = (32, 0.05, 200);
    let grid = Grid::new(n, n, TAU, TAU);
    let h = grid.h;
    let dt = 0.1 * h * h / nu;
    let k = TAU / grid.lx;
    let lambda = -8.0 / (h * h) * (k * h / 2.0).sin().powi(2);
    let predicted = (1.0 + nu * dt * lambda).powi(steps as i32);
    for scheme in [Scheme::Central, Scheme::VanLeer] {
        let a = run_taylor_green(n, nu, dt, steps, 1e-4, scheme) / 1e-4;
        let rel = (a - predicted).abs() / predicted;
        eprintln!("{scheme:?}: amplitude ratio {a}, predicted {predicted}, rel {rel:e}");
        // Van Leer's limiter adds O(a0) dissipation on this smooth mode; only central is exact.
        let tolerance = if scheme == Scheme::Central {
            1e-10
        } else {
            1e-3
        };
        assert!(rel <= tolerance, "{scheme:?}: {rel:e}");
    }
}

#[test]
fn taylor_green_error_against_the_analytic_decay_falls_at_second_order() {
    // The analytic amplitude is exp(−2νk²t). With Δt ∝ h² (νΔt/h² = 0.05 at every resolution)
    // the time error (O(Δt)) and the space error (O(h²)) both scale as h².
    let (nu, t_end) = (0.05, 0.5);
    let mut errors = vec![];
    for n in [32, 64, 128] {
        let h = TAU / n as f64;
        let steps = (t_end * nu / (0.05 * h * h)).round() as usize;
        let dt = t_end / steps as f64;
        let a = run_taylor_green(n, nu, dt, steps, 1e-3, Scheme::Central) / 1e-3;
        let exact = (-2.0 * nu * t_end).exp();
        errors.push((a - exact).abs() / exact);
    }
    let orders: Vec<f64> = errors.windows(2).map(|e| (e[0] / e[1]).log2()).collect();
    eprintln!("errors {errors:?}, observed orders {orders:?}");
    for o in orders {
        assert!((o - 2.0).abs() < 0.1, "order {o}");
    }
}

/// A foil held fixed (no gait) at 10° in a U = 1 stream.
fn fixed_foil(n: usize) -> (Solver<f64>, StepControls<f64>, SolverState<f64>, Grid) {
    let grid = Grid::new(n, n, 4.0, 4.0);
    let body = Ellipse::new(0.5, 0.06, (n as f64 * 1.3) as usize);
    let (mut solver, mut controls) = solver(
        grid,
        1e-3,
        1.0,
        Scheme::VanLeer,
        Some(body),
        Rheology::Newtonian { viscosity: 0.05 },
        None,
    );
    controls.pitch_continuity = 10f64.to_radians();
    let state = SolverState::at_rest(&grid, 1.0, [1.5, 2.0]);
    let _ = &mut solver;
    (solver, controls, state, grid)
}

#[test]
fn forcing_reduces_the_marker_slip_and_holds_it_at_a_few_percent_of_the_stream() {
    // One direct-forcing pass corrects the interpolated slip by K·slip with
    // K_lm = h√(2π)ΔS_m h² Σ_ij φφ(x_ij − X_l)φφ(x_ij − X_m). For a slip that is uniform along a
    // straight wall Σ_m K_lm = 1/√2 (the line integral of the 1-D-normalised kernel is 1, the
    // interpolation's overlap with it 1/√2), so a pass leaves 1 − 1/√2 ≈ 0.29 of it; the two faces
    // of the thin foil add up (Σ_m K ≈ 1.4, an overshoot to ≈ −0.4). Slip that varies on scales
    // below h lies near K's null space and is not corrected at all: that is the σ = h kernel's
    // resolution limit. Checked: at the impulsive start (uniform slip) one pass leaves ≤ 0.5 of
    // it; in the developed flow the slip is ≤ 2 % of U before the pass and smaller after it.
    for n in [64, 128] {
        let (mut solver, controls, mut s, grid) = fixed_foil(n);
        let body = solver.config.body.clone().unwrap();
        let dt = solver.config.dt;
        let mut next = s.clone();
        for step in 0..=300 {
            if step == 0 || step == 300 {
                let (pose, _) = solver.pose(&s, &controls);
                let mut markers = Markers::new(body.len());
                diffmpc::fluid::body::place_markers(&body, &pose, &mut markers);
                let (mut ux, mut uy) = predictor_field(&mut solver, &s, &controls);
                let mut work = ForcingWork::new(body.len());
                interpolate_markers(&grid, &markers, dt, &ux, &uy, &mut work);
                let before = rms_slip(&work, &markers);
                diffmpc::fluid::immersed::immersed_boundary(
                    &grid, &markers, dt, &mut ux, &mut uy, &mut work,
                );
                let mut after_work = ForcingWork::new(body.len());
                interpolate_markers(&grid, &markers, dt, &ux, &uy, &mut after_work);
                let after = rms_slip(&after_work, &markers);
                eprintln!("{n}², step {step}: rms slip before forcing {before:e}, after {after:e}, ratio {}", after / before);
                if step == 0 {
                    assert!(after <= 0.5 * before, "{after} vs {before}");
                } else {
                    assert!(before <= 0.02, "slip before forcing {before}");
                    assert!(after < before, "{after} vs {before}");
                }
            }
            solver.step(&s, &controls, &mut next).unwrap();
            std::mem::swap(&mut s, &mut next);
        }
    }
}

fn predictor_field(
    solver: &mut Solver<f64>,
    s: &SolverState<f64>,
    controls: &StepControls<f64>,
) -> (Vec<f64>, Vec<f64>) {
    // u* = u − ∇P + Δt(A + νL)u is the step up to the forcing; run a step with the body removed
    // would change the projection, so compute it from the public operators directly.
    let g = *solver.grid();
    let dt = solver.config.dt;
    let n = g.ny;
    let mut ux = vec![0.0; g.cells()];
    let mut uy = vec![0.0; g.cells()];
    for i in 0..g.nx {
        for j in 0..n {
            let c = s.p[i * n + j];
            ux[i * n + j] = s.ux[i * n + j] - (s.p[g.ip(i) * n + j] - c) / g.h;
            uy[i * n + j] = s.uy[i * n + j] - (s.p[i * n + g.jp(j)] - c) / g.h;
        }
    }
    diffmpc::fluid::advection::advect(
        &g,
        solver.config.advection,
        dt,
        &s.ux,
        &s.uy,
        dt,
        &mut ux,
        &mut uy,
        &mut diffmpc::fluid::advection::AdvectionScratch::new(&g),
    );
    let mut scratch = diffmpc::fluid::rheology::ViscousScratch::new(&g, &controls.rheology);
    diffmpc::fluid::rheology::viscous(
        &g,
        &controls.rheology,
        &s.ux,
        &s.uy,
        dt,
        &mut ux,
        &mut uy,
        &mut scratch,
    );
    (ux, uy)
}

fn rms_slip(work: &ForcingWork<f64>, markers: &Markers<f64>) -> f64 {
    let n = markers.len();
    let mut sum = 0.0;
    for l in 0..n {
        let sx = markers.velocity_x[l] - work.components[0].interpolated[l];
        let sy = markers.velocity_y[l] - work.components[1].interpolated[l];
        sum += sx * sx + sy * sy;
    }
    (sum / n as f64).sqrt()
}

#[test]
fn drag_on_a_fixed_foil_is_positive_and_converges_under_refinement() {
    let mut drags = vec![];
    for n in [32, 64, 128] {
        let (mut solver, controls, mut s, _) = fixed_foil(n);
        let mut next = s.clone();
        let mut drag = 0.0;
        let (steps, window) = (1000, 500);
        for k in 0..steps {
            let r = solver.step(&s, &controls, &mut next).unwrap();
            std::mem::swap(&mut s, &mut next);
            if k >= steps - window {
                // F is the force on the fluid; the drag on the body is −F_x. The Lagrangian sum
                // Σ F_l ΔS_l (the measurement y uses it, as jax_ib) is the momentum the forcing
                // injects divided by √(2π)h, so the physical force is √(2π)h·F.
                let h = solver.grid().h;
                drag -= (2.0 * std::f64::consts::PI).sqrt() * h * r.forces.fx / window as f64;
            }
        }
        drags.push(drag);
    }
    let d = (drags[1] - drags[0]).abs();
    let d2 = (drags[2] - drags[1]).abs();
    eprintln!("drag at 32², 64², 128²: {drags:?}; successive differences {d:e}, {d2:e}");
    assert!(drags.iter().all(|&x| x > 0.0));
    assert!(d2 < 0.6 * d, "differences {d} then {d2}: not converging");
}

#[test]
fn carreau_yasuda_with_equal_viscosities_reproduces_the_newtonian_run() {
    let grid = Grid::new(64, 64, 6.4, 6.4);
    let body = Ellipse::new(0.5, 0.06, 60);
    let gait = Gait {
        modes: 1,
        frequency: 0.5,
        phase_lag: std::f64::consts::FRAC_PI_2,
        pitch_offset: 0.0,
    };
    let run = |rheology: Rheology<f64>| {
        let config = SolverConfig {
            grid,
            dt: 2e-3,
            background_velocity: 1.0,
            advection: Scheme::VanLeer,
            body: Some(body.clone()),
            gait,
            body_force: None,
        };
        let mut solver = Solver::new(Arc::new(config), &rheology);
        let controls = StepControls {
            gait: vec![0.0, 0.2, 0.0, 0.25],
            pitch_continuity: 0.0,
            rheology,
        };
        let mut s = SolverState::at_rest(&grid, 1.0, [2.0, 3.2]);
        let mut next = s.clone();
        let mut fx = vec![];
        for _ in 0..200 {
            fx.push(solver.step(&s, &controls, &mut next).unwrap().forces.fx);
            std::mem::swap(&mut s, &mut next);
        }
        (s, fx)
    };
    let (newton, f_newton) = run(Rheology::Newtonian { viscosity: 1e-3 });
    let (cy, f_cy) = run(Rheology::CarreauYasuda {
        eta_0: 1e-3,
        eta_inf: 1e-3,
        lambda: 1.0,
        n: 0.5,
        a: 2.0,
    });
    let du = newton
        .ux
        .iter()
        .zip(&cy.ux)
        .chain(newton.uy.iter().zip(&cy.uy))
        .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
    let df = f_newton
        .iter()
        .zip(&f_cy)
        .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
    let fmax = f_newton.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    eprintln!(
        "Newtonian limit after 200 steps: max |Δu| {du:e}, max |ΔF_x|/max|F_x| {:e}",
        df / fmax
    );
    // With η ≡ ν the stress divergence is ν(∇²u + ∇ div u); div u is ~1e-14, so the runs differ by
    // round-off only.
    assert!(du <= 1e-12, "{du:e}");
    assert!(df <= 1e-12 * fmax, "{df:e}");
}

/// The 1-D steady Kolmogorov profile of a generalised-Newtonian fluid, integrated independently
/// of the solver: τ_xy = η(|u'|)u' = (F/k) cos(ky) (the mean stress vanishes by symmetry), solved
/// for u' by bisection at each y, then u = ∫u' with zero mean (Simpson on a fine grid).
fn kolmogorov_profile(f: f64, k: f64, eta: impl Fn(f64) -> f64, ys: &[f64]) -> Vec<f64> {
    let shear = |y: f64| {
        let tau = f / k * (k * y).cos();
        let (mut lo, mut hi) = (0.0f64, 1.0f64);
        while eta(hi) * hi < tau.abs() {
            hi *= 2.0;
        }
        for _ in 0..200 {
            let mid = 0.5 * (lo + hi);
            if eta(mid) * mid < tau.abs() {
                lo = mid
            } else {
                hi = mid
            }
        }
        0.5 * (lo + hi) * tau.signum()
    };
    let l = TAU / k;
    let fine = 20000;
    let dy = l / fine as f64;
    // u(y) on the fine grid by the cumulative trapezoid of u' (error ~dy² ≈ 1e-7).
    let mut u = vec![0.0; fine + 1];
    for m in 0..fine {
        u[m + 1] = u[m] + 0.5 * dy * (shear(m as f64 * dy) + shear((m + 1) as f64 * dy));
    }
    let mean = u[..fine].iter().sum::<f64>() / fine as f64;
    ys.iter()
        .map(|&y| {
            let p = (y / dy).floor() as usize;
            let w = y / dy - p as f64;
            (1.0 - w) * u[p] + w * u[p + 1] - mean
        })
        .collect()
}

#[test]
fn carreau_yasuda_kolmogorov_flow_matches_the_independent_1d_profile() {
    let (eta_0, eta_inf, lambda, n_cy, a_cy) = (0.2, 0.02, 1.0, 0.5, 2.0);
    let eta = |g: f64| {
        eta_inf + (eta_0 - eta_inf) * (1.0 + (lambda * g).powf(a_cy)).powf((n_cy - 1.0) / a_cy)
    };
    let force = 0.5;
    let mut errors = vec![];
    for ny in [32, 64] {
        let grid = Grid::new(8, ny, TAU * 8.0 / ny as f64, TAU);
        let h = grid.h;
        // Explicit diffusion is stable below η dt/h² = 1/4 in 2-D and η ≤ η0; the steady profile
        // of the forward-Euler step (its fixed point) does not depend on dt.
        let dt = 0.2 * h * h / eta_0;
        let rheology = Rheology::CarreauYasuda {
            eta_0,
            eta_inf,
            lambda,
            n: n_cy,
            a: a_cy,
        };
        let (mut solver, controls) = solver(
            grid,
            dt,
            0.0,
            Scheme::Central,
            None,
            rheology,
            Some(BodyForce {
                amplitude: force,
                wavenumber: 1,
            }),
        );
        let mut s = SolverState::zeros(&grid);
        let mut next = s.clone();
        // Steady after ≫ 1/(η_min k²) = 50 s.
        let steps = (400.0 / dt) as usize;
        for _ in 0..steps {
            solver.step(&s, &controls, &mut next).unwrap();
            std::mem::swap(&mut s, &mut next);
        }
        let ys: Vec<f64> = (0..ny).map(|j| (j as f64 + 0.5) * h).collect();
        let profile = kolmogorov_profile(force, 1.0, eta, &ys);
        let umax = profile.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let mut err = 0.0f64;
        for (j, p) in profile.iter().enumerate() {
            for i in 0..grid.nx {
                err = err.max((s.ux[grid.idx(i, j)] - p).abs());
            }
        }
        let vmax = s.uy.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        assert!(vmax <= 1e-12, "a shear flow has no u_y: {vmax:e}");
        errors.push(err / umax);
    }
    let order = (errors[0] / errors[1]).log2();
    eprintln!("Kolmogorov CY profile: max rel errors {errors:?}, order {order}");
    // Second-order discretisation of a smooth profile: ≤ 2e-3 at 64 cells, and halving h
    // divides the error by ~4.
    assert!(errors[1] <= 2e-3, "{:e}", errors[1]);
    assert!(order > 1.8, "order {order}");
}
