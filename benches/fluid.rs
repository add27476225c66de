//! Criterion benchmarks of the swimmer's hot paths at the paper's 256² resolution: one solver
//! step (van Leer, 298 markers), its adjoint (with its own recomputation, and taped as the
//! checkpointed sweep runs it), its forward mode on dual numbers (as the JVP runs it), the
//! operators that make it up (advection also on dual numbers), and a whole
//! swimmer-small control step with its gradient. The three whole-step entries are repeated
//! under `swimmer_256/in_pool/` run inside a worker pool, as the plant runs them. The 4000-step 256² control-step gradient and
//! its peak memory are measured by `examples/swimmer_bench.rs` (one run takes a minute).

use std::sync::Arc;
use std::time::Instant;

use criterion::{criterion_group, criterion_main, Criterion};
use diffmpc::fluid::advection::{advect, advect_vjp, AdvectionScratch, Scheme};
use diffmpc::fluid::body::place_markers;
use diffmpc::fluid::immersed::{immersed_boundary, Forces, ForcingWork, Markers};
use diffmpc::fluid::pressure::Projection;
use diffmpc::fluid::real::Dual;
use diffmpc::fluid::step::{ControlsBar, Solver, SolverState, StepControls, StepTape};
use diffmpc::fluid::SwimmerPlant;
use diffmpc::plants::{default_config, default_plant};
use diffmpc::Plant;

fn paper_solver() -> (Solver<f64>, StepControls<f64>, SolverState<f64>) {
    let mut config: serde_json::Value =
        serde_json::from_str(default_config("swimmer").unwrap()).unwrap();
    config["warmup_periods"] = serde_json::json!(0);
    let plant = SwimmerPlant::from_config(&config).unwrap();
    let c = plant.config().clone();
    let mut solver = Solver::<f64>::new(Arc::new(c.solver.clone()), &c.rheology);
    let controls = StepControls {
        gait: plant.nominal_input(),
        pitch_continuity: 0.0,
        rheology: c.rheology,
    };
    let grid = c.solver.grid;
    let mut s = SolverState::at_rest(&grid, 1.0, c.centre);
    let mut next = s.clone();
    // A developed wake, not the impulsive start.
    for _ in 0..200 {
        solver.step(&s, &controls, &mut next).unwrap();
        std::mem::swap(&mut s, &mut next);
    }
    (solver, controls, s)
}

fn solver_step(c: &mut Criterion) {
    let (mut solver, controls, s) = paper_solver();
    let grid = *solver.grid();
    let mut next = s.clone();
    let mut group = c.benchmark_group("swimmer_256");
    group.sample_size(50);
    group.bench_function("solver_step", |b| {
        b.iter(|| solver.step(&s, &controls, &mut next).unwrap())
    });
    let mut adjoint = SolverState::zeros(&grid);
    let mut bar = ControlsBar::new(controls.gait.len());
    let forces_bar = Forces {
        fx: 1.0,
        fy: 0.0,
        p_osc: 1.0,
    };
    group.bench_function("solver_step_adjoint_with_recomputation", |b| {
        b.iter(|| {
            solver
                .step_vjp(&s, &controls, forces_bar, &mut adjoint, &mut bar)
                .unwrap()
        })
    });
    // The adjoint as the checkpointed sweep runs it: u* and the forcing taped by the step's
    // recomputation.
    let mut tape = StepTape::new(solver.config.body.as_ref().map_or(0, |b| b.len()));
    solver
        .step_taped(&s, &controls, &mut next, Some(&mut tape))
        .unwrap();
    group.bench_function("solver_step_adjoint_taped", |b| {
        b.iter(|| {
            solver
                .step_vjp_taped(
                    &s,
                    &controls,
                    Some(&tape),
                    forces_bar,
                    &mut adjoint,
                    &mut bar,
                )
                .unwrap()
        })
    });
    let (mut ox, mut oy) = (vec![0.0; grid.cells()], vec![0.0; grid.cells()]);
    let mut scratch = AdvectionScratch::new(&grid);
    for scheme in [Scheme::Upwind, Scheme::VanLeer] {
        group.bench_function(format!("advect_{scheme:?}"), |b| {
            b.iter(|| {
                advect(
                    &grid,
                    scheme,
                    1e-3,
                    &s.ux,
                    &s.uy,
                    1e-3,
                    &mut ox,
                    &mut oy,
                    &mut scratch,
                )
            })
        });
        let (wx, wy) = (s.ux.clone(), s.uy.clone());
        group.bench_function(format!("advect_vjp_{scheme:?}"), |b| {
            b.iter(|| {
                advect_vjp(
                    &grid,
                    scheme,
                    1e-3,
                    &s.ux,
                    &s.uy,
                    1e-3,
                    &wx,
                    &wy,
                    &mut ox,
                    &mut oy,
                    &mut scratch,
                )
            })
        });
    }
    // Forward mode: every value a dual number, tangents from a smooth field so that no branch
    // sees a zero tangent.
    let lift = |v: &[f64], scale: f64| -> Vec<Dual> {
        v.iter()
            .enumerate()
            .map(|(k, &a)| Dual::new(a, scale * (0.37 * k as f64).sin()))
            .collect()
    };
    let (dux, duy) = (lift(&s.ux, 1e-3), lift(&s.uy, 1e-3));
    let (mut dox, mut doy) = (vec![Dual::default(); grid.cells()], dux.clone());
    let mut dual_scratch = AdvectionScratch::<Dual>::new(&grid);
    group.bench_function("advect_dual_VanLeer", |b| {
        b.iter(|| {
            advect(
                &grid,
                Scheme::VanLeer,
                1e-3,
                &dux,
                &duy,
                1e-3,
                &mut dox,
                &mut doy,
                &mut dual_scratch,
            )
        })
    });
    let mut dual_solver = Solver::<Dual>::new(Arc::clone(&solver.config), &controls.rheology);
    let dual_controls = StepControls {
        gait: lift(&controls.gait, 1e-2),
        pitch_continuity: Dual::default(),
        rheology: controls.rheology.map(|v| Dual::new(v, 0.1 * v)),
    };
    let mut ds = SolverState::<Dual>::zeros(&grid);
    (ds.ux, ds.uy, ds.p) = (dux.clone(), duy.clone(), lift(&s.p, 1e-3));
    (ds.time, ds.centre_x, ds.centre_y) = (
        Dual::new(s.time, 0.0),
        Dual::new(s.centre_x, 0.0),
        Dual::new(s.centre_y, 0.0),
    );
    let mut dnext = ds.clone();
    group.bench_function("solver_step_dual", |b| {
        b.iter(|| dual_solver.step(&ds, &dual_controls, &mut dnext).unwrap())
    });
    let body = solver.config.body.clone().unwrap();
    let (pose, _) = solver.pose(&s, &controls);
    let mut markers = Markers::new(body.len());
    place_markers(&body, &pose, &mut markers);
    let mut forcing = ForcingWork::new(body.len());
    let (mut fx, mut fy) = (s.ux.clone(), s.uy.clone());
    group.bench_function("immersed_boundary", |b| {
        b.iter(|| {
            fx.copy_from_slice(&s.ux);
            fy.copy_from_slice(&s.uy);
            immersed_boundary(&grid, &markers, 1e-3, &mut fx, &mut fy, &mut forcing)
        })
    });
    let mut projection = Projection::new(&grid);
    let (mut ux, mut uy, mut p) = (s.ux.clone(), s.uy.clone(), s.p.clone());
    group.bench_function("projection", |b| {
        b.iter(|| projection.project(&grid, &mut ux, &mut uy, &mut p))
    });
    // The whole steps again, run inside a worker pool as the plant runs them. The entries above
    // call from outside any pool, so each of a step's parallel loops also hands its work to the
    // pool's threads and back (a few percent or less when measured side by side).
    let pool = rayon::ThreadPoolBuilder::new().build().unwrap();
    let mut in_pool = |name: &str, step: &mut (dyn FnMut() + Send)| {
        group.bench_function(format!("in_pool/{name}"), |b| {
            b.iter_custom(|iterations| {
                pool.install(|| {
                    let start = Instant::now();
                    for _ in 0..iterations {
                        step();
                    }
                    start.elapsed()
                })
            })
        });
    };
    in_pool("solver_step", &mut || {
        solver.step(&s, &controls, &mut next).unwrap();
    });
    in_pool("solver_step_dual", &mut || {
        dual_solver.step(&ds, &dual_controls, &mut dnext).unwrap();
    });
    in_pool("solver_step_adjoint_taped", &mut || {
        solver
            .step_vjp_taped(
                &s,
                &controls,
                Some(&tape),
                forces_bar,
                &mut adjoint,
                &mut bar,
            )
            .unwrap();
    });
    group.finish();
}

fn small_control_step(c: &mut Criterion) {
    let mut plant = default_plant("swimmer-small").unwrap();
    let x = plant.initial_state().unwrap();
    let d = plant.dims();
    let (u, theta) = (plant.nominal_input(), plant.nominal_theta());
    let mut x_next = vec![0.0; d.nx];
    let mut y = [0.0; 2];
    let mut group = c.benchmark_group("swimmer_small");
    group.sample_size(10);
    group.bench_function("control_step", |b| {
        b.iter(|| plant.step(&x, &u, &theta, &mut x_next, &mut y).unwrap())
    });
    let (mut xb, mut ub, mut tb) = (vec![0.0; d.nx], vec![0.0; d.nu], vec![0.0; d.ntheta]);
    let zero = vec![0.0; d.nx];
    group.bench_function("control_step_gradient", |b| {
        b.iter(|| {
            plant
                .step_vjp(
                    &x,
                    &u,
                    &theta,
                    &zero,
                    &[1.0, 0.0],
                    &mut xb,
                    &mut ub,
                    &mut tb,
                )
                .unwrap()
        })
    });
    group.finish();
}

criterion_group!(benches, solver_step, small_control_step);
criterion_main!(benches);
