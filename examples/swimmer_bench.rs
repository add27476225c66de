//! Timing of the swimmer at the paper's 256² resolution: one solver step (forward, adjoint),
//! a whole 4000-step control step forward, its gradient with the checkpointed sweep, and its
//! forward-mode derivative along θ, with the process's peak memory.
//! `cargo run --release --example swimmer_bench [pairs] [checkpoint states]`: `pairs` forward +
//! gradient pairs after the first (0: the single solver steps only; more than one also prints
//! the median ratio), and the config's `checkpoint_memory_mib` (default 0: automatic, ≈ 2√n
//! states). `[records]` (default 0: none) then times one Levenberg–Marquardt estimator update
//! (one iteration, as the closed loop runs it) over that many records of the plant's own
//! outputs, from η̂ = 2η; a fifth argument `side_by_side` runs those records side by side on
//! the plant's pool (the config's `side_by_side_records`) instead of one after another, `gd`
//! times one plain gradient step instead (the paper's estimator; its gradient from one JVP per
//! record, θ having one entry) and `gd_vjp` the same step with the gradient from a forward run
//! and a VJP per record (`Estimator::set_gradient_by_jvp(false)`).

use std::sync::Arc;
use std::time::Instant;

use diffmpc::fluid::config::SwimmerConfig;
use diffmpc::fluid::grid::Grid;
use diffmpc::fluid::immersed::Forces;
use diffmpc::fluid::real::Dual;
use diffmpc::fluid::step::{ControlsBar, Solver, SolverState, StepControls, StepTape};
use diffmpc::fluid::SwimmerPlant;
use diffmpc::plants::default_config;
use diffmpc::Plant;

fn peak_rss_mib() -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status
        .lines()
        .find(|l| l.starts_with("VmHWM:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse::<f64>().ok())
        .map_or(f64::NAN, |kib| kib / 1024.0)
}

/// CPU seconds of the whole process (all threads): on a shared machine wall clock includes time
/// the scheduler gave to other processes, CPU time does not.
fn cpu_seconds() -> f64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec into the valid pointer we pass.
    unsafe {
        libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut ts);
    }
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

/// `repeats` calls of `work`: the median wall and CPU time of one call, in milliseconds.
fn median_ms(repeats: usize, mut work: impl FnMut()) -> (f64, f64) {
    let (mut wall, mut cpu) = (vec![], vec![]);
    for _ in 0..repeats {
        let (t, c) = (Instant::now(), cpu_seconds());
        work();
        wall.push(t.elapsed().as_secs_f64());
        cpu.push(cpu_seconds() - c);
    }
    (1e3 * median(wall), 1e3 * median(cpu))
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let control_steps: usize = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(1);
    let mut config: serde_json::Value =
        serde_json::from_str(default_config("swimmer").unwrap()).unwrap();
    config["warmup_periods"] = serde_json::json!(0);
    if let Some(mib) = args.get(2).and_then(|s| s.parse::<usize>().ok()) {
        config["checkpoint_memory_mib"] = serde_json::json!(mib);
    }
    let mode = args.get(4).map(String::as_str).unwrap_or("");
    let side_by_side = mode == "side_by_side";
    config["side_by_side_records"] = serde_json::json!(side_by_side);
    let mut plant = SwimmerPlant::from_config(&config).unwrap();
    let c = plant.config().clone();
    let grid = c.solver.grid;
    println!(
        "grid {}x{}, {} markers, {} solver steps per control step, threads {}",
        grid.nx,
        grid.ny,
        c.solver.body.as_ref().unwrap().len(),
        plant.solver_steps(),
        rayon::current_num_threads()
    );

    // One solver step, forward and adjoint, from a developed state (200 steps in), run inside a
    // worker pool as the plant runs it (a call from outside a pool pays a thread hand-off for
    // every parallel region).
    let u = plant.nominal_input();
    let pool = rayon::ThreadPoolBuilder::new().build().unwrap();
    pool.install(|| single_steps(&c, &grid, &u));
    if control_steps > 0 {
        control_step(&mut plant, &u, control_steps);
    }
    if let Some(records) = args.get(3).and_then(|s| s.parse::<usize>().ok()) {
        if records > 0 {
            estimator_update(&mut plant, &u, records, mode);
        }
    }
}

/// One estimator update as the 256² closed loop runs it: one iteration (LM, or with `mode` `gd`
/// / `gd_vjp` one gradient step of the paper-adam variant's rate 2), a window of `records`
/// control steps of the plant's own (noise-free) outputs at the nominal gait.
fn estimator_update(plant: &mut SwimmerPlant, u: &[f64], records: usize, mode: &str) {
    use diffmpc::control::estimation::{Estimator, EstimatorOptions, EstimatorSolver};
    let d = plant.dims();
    let theta = plant.nominal_theta();
    let gradient_step = mode == "gd" || mode == "gd_vjp";
    let mut estimator = Estimator::new(
        plant.clone_box(),
        EstimatorOptions {
            window: records,
            capacity: records,
            solver: if gradient_step {
                EstimatorSolver::GradientDescent
            } else {
                EstimatorSolver::LevenbergMarquardt
            },
            max_iterations: 1,
            learning_rate: 2.0,
            tolerance: 0.0,
            output_scale: 1.0,
            ..EstimatorOptions::default()
        },
    )
    .unwrap();
    estimator.set_gradient_by_jvp(mode != "gd_vjp");
    let mut x = plant.initial_state().unwrap();
    let (mut x_next, mut y) = (vec![0.0; d.nx], vec![0.0; d.ny]);
    for _ in 0..records {
        plant.step(&x, u, &theta, &mut x_next, &mut y).unwrap();
        estimator.push(&x, u, &y).unwrap();
        std::mem::swap(&mut x, &mut x_next);
    }
    let mut theta_hat: Vec<f64> = theta.iter().map(|t| t + 2f64.ln()).collect();
    let (t, c) = (Instant::now(), cpu_seconds());
    let info = estimator.estimate(&mut theta_hat).unwrap();
    let (wall, cpu) = (t.elapsed().as_secs_f64(), cpu_seconds() - c);
    println!(
        "estimator update ({}, 1 iteration, {records} records, {}): {wall:.2} s wall, CPU {cpu:.2} s; \
         {} loss and {} gradient evaluations; eta_hat / eta = {:.15}",
        match mode {
            "gd" => "gradient step, gradient from JVPs",
            "gd_vjp" => "gradient step, gradient from VJPs",
            _ => "LM",
        },
        if plant.config().side_by_side_records {
            "side by side"
        } else {
            "one after another"
        },
        info.loss_evaluations,
        info.gradient_evaluations,
        (theta_hat[0] - theta[0]).exp()
    );
}

fn single_steps(c: &SwimmerConfig, grid: &Grid, u: &[f64]) {
    let grid = *grid;
    let mut solver = Solver::<f64>::new(Arc::new(c.solver.clone()), &c.rheology);
    let controls = StepControls {
        gait: u.to_vec(),
        pitch_continuity: 0.0,
        rheology: c.rheology,
    };
    let mut s = SolverState::at_rest(&grid, 1.0, c.centre);
    let mut next = s.clone();
    for _ in 0..200 {
        solver.step(&s, &controls, &mut next).unwrap();
        std::mem::swap(&mut s, &mut next);
    }
    let forward = median_ms(300, || {
        solver.step(&s, &controls, &mut next).unwrap();
    });
    let mut adjoint = SolverState::zeros(&grid);
    let mut cb = ControlsBar::new(u.len());
    let forces = Forces {
        fx: 1.0,
        fy: 0.0,
        p_osc: 1.0,
    };
    let recomputing = median_ms(100, || {
        solver
            .step_vjp(&s, &controls, forces, &mut adjoint, &mut cb)
            .unwrap();
    });
    // The adjoint as the checkpointed sweep runs it: u* and the forcing taped by its recomputation.
    let mut tape = StepTape::new(c.solver.body.as_ref().map_or(0, |b| b.len()));
    solver
        .step_taped(&s, &controls, &mut next, Some(&mut tape))
        .unwrap();
    let taped = median_ms(100, || {
        solver
            .step_vjp_taped(&s, &controls, Some(&tape), forces, &mut adjoint, &mut cb)
            .unwrap();
    });
    // The forward-mode step the plant's JVP runs: every value a dual number, tangents seeded
    // from a smooth field so that no branch sees a zero tangent.
    let lift = |v: &[f64], scale: f64| -> Vec<Dual> {
        v.iter()
            .enumerate()
            .map(|(k, &a)| Dual::new(a, scale * (0.37 * k as f64).sin()))
            .collect()
    };
    let mut dual_solver = Solver::<Dual>::new(Arc::new(c.solver.clone()), &c.rheology);
    let dual_controls = StepControls {
        gait: lift(u, 1e-2),
        pitch_continuity: Dual::new(0.0, 0.0),
        rheology: c.rheology.map(|v| Dual::new(v, 0.1 * v)),
    };
    let mut ds = SolverState::<Dual>::zeros(&grid);
    ds.ux = lift(&s.ux, 1e-3);
    ds.uy = lift(&s.uy, 1e-3);
    ds.p = lift(&s.p, 1e-3);
    ds.time = Dual::new(s.time, 0.0);
    ds.centre_x = Dual::new(s.centre_x, 0.0);
    ds.centre_y = Dual::new(s.centre_y, 0.0);
    let mut dnext = ds.clone();
    let dual = median_ms(100, || {
        dual_solver.step(&ds, &dual_controls, &mut dnext).unwrap();
    });
    println!(
        "solver step forward mode (dual numbers, as the JVP runs it): median wall {:.3} ms, CPU {:.3} ms",
        dual.0, dual.1
    );
    println!(
        "solver step forward: median wall {:.3} ms, CPU (all threads) {:.3} ms; adjoint step (incl. its \
         recomputation): median wall {:.3} ms, CPU {:.3} ms; adjoint step taped (as in the \
         sweep): median wall {:.3} ms, CPU {:.3} ms",
        forward.0, forward.1, recomputing.0, recomputing.1, taped.0, taped.1
    );
}

fn control_step(plant: &mut SwimmerPlant, u: &[f64], repeats: usize) {
    let x = plant.initial_state().unwrap();
    let d = plant.dims();
    let theta = plant.nominal_theta();
    let mut x_next = vec![0.0; d.nx];
    let mut y = [0.0; 2];
    let mut xb = vec![0.0; d.nx];
    let mut ub = vec![0.0; d.nu];
    let mut tb = vec![0.0; d.ntheta];
    let mut gradient = |plant: &mut SwimmerPlant, label: &str, forward: (f64, f64)| {
        let (t, c) = (Instant::now(), cpu_seconds());
        plant
            .step_vjp(
                &x,
                u,
                &theta,
                &vec![0.0; d.nx],
                &[1.0, 0.0],
                &mut xb,
                &mut ub,
                &mut tb,
            )
            .unwrap();
        let (wall, cpu) = (t.elapsed().as_secs_f64(), cpu_seconds() - c);
        let stats = plant.last_sweep();
        let reported = (wall, cpu);
        println!(
            "control step gradient, {label}: {wall:.2} s wall = {:.2}x forward, CPU {cpu:.2} s = {:.2}x; \
             {} states held at peak, {} forward steps inside; peak RSS {:.0} MiB; u_bar[..3] = {:?}, theta_bar = {:?}",
            wall / forward.0,
            cpu / forward.1,
            stats.peak_states,
            stats.forward_steps,
            peak_rss_mib(),
            &ub[..3],
            tb
        );
        reported
    };
    // The first forward allocates its checkpoints; from the second on they go into the buffers
    // the last gradient handed back, as in an optimiser's loop (forward, gradient, forward, ...).
    // Each gradient runs right after its forward step, as every optimiser asks for it: the
    // forward's checkpoints are reused.
    let mut forward = (0.0, 0.0);
    let mut ratios = vec![];
    for pair in 0..=repeats {
        let label = if pair == 0 {
            "first, allocating"
        } else {
            "again, reusing the buffers"
        };
        let (t, c) = (Instant::now(), cpu_seconds());
        plant.step(&x, u, &theta, &mut x_next, &mut y).unwrap();
        forward = (t.elapsed().as_secs_f64(), cpu_seconds() - c);
        println!(
            "control step forward ({} solver steps), {label}: {:.2} s wall, {:.2} s CPU, y = {y:?}; peak RSS {:.0} MiB",
            plant.solver_steps(),
            forward.0,
            forward.1,
            peak_rss_mib()
        );
        let (wall, cpu) = gradient(plant, "right after that forward step", forward);
        if pair > 0 {
            ratios.push((wall / forward.0, cpu / forward.1));
        }
    }
    if repeats > 1 {
        println!(
            "median over {repeats} forward + gradient pairs reusing the buffers: gradient = {:.3}x forward (wall), {:.3}x (CPU)",
            median(ratios.iter().map(|r| r.0).collect()),
            median(ratios.iter().map(|r| r.1).collect())
        );
    }
    // At the same point without the forward's checkpoints.
    gradient(plant, "cold (own first pass)", forward);
    // The forward-mode derivative along θ, as the estimator's Jacobian asks for it (one JVP per
    // parameter and record when θ has fewer entries than y), interleaved with forwards: the VM's
    // speed drifts within minutes, so each JVP is set against the forward just before it, and
    // the medians of both are reported as well.
    let (mut x_next_dot, mut y_dot) = (vec![0.0; d.nx], [0.0; 2]);
    let (mut forwards, mut jvps, mut ratios) = (vec![], vec![], vec![]);
    for _ in 0..repeats.max(1) {
        let c = cpu_seconds();
        plant.step(&x, u, &theta, &mut x_next, &mut y).unwrap();
        let forward_cpu = cpu_seconds() - c;
        let (t, c) = (Instant::now(), cpu_seconds());
        plant
            .step_jvp(
                &x,
                u,
                &theta,
                &vec![0.0; d.nx],
                &vec![0.0; d.nu],
                &vec![1.0; d.ntheta],
                &mut x_next_dot,
                &mut y_dot,
            )
            .unwrap();
        let (wall, cpu) = (t.elapsed().as_secs_f64(), cpu_seconds() - c);
        println!(
            "control step JVP along theta: {wall:.2} s wall, CPU {cpu:.2} s = {:.2}x the forward just before it \
             ({forward_cpu:.2} s CPU); y_dot = {y_dot:?}",
            cpu / forward_cpu
        );
        forwards.push(forward_cpu);
        jvps.push(cpu);
        ratios.push(cpu / forward_cpu);
    }
    let (f, j) = (median(forwards), median(jvps));
    println!(
        "JVP / forward over {} interleaved pairs (CPU): median of the pair ratios {:.3}x; median JVP {j:.2} s / median forward {f:.2} s = {:.3}x",
        ratios.len(),
        median(ratios),
        j / f
    );
}
