//! The forward solver against jax_ib's own float64 output for the same scheme
//! (`tests/data/swimmer/reference_128.json`, docs/REFERENCE_SCHEME.md): 128², 600 steps, upwind.

#![allow(clippy::needless_range_loop)]

use std::sync::Arc;

use diffmpc::fluid::advection::Scheme;
use diffmpc::fluid::body::Ellipse;
use diffmpc::fluid::gait::Gait;
use diffmpc::fluid::grid::{max_abs_divergence, Grid};
use diffmpc::fluid::rheology::Rheology;
use diffmpc::fluid::step::{Solver, SolverConfig, SolverState, StepControls};
use serde_json::Value;

const DATA: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/swimmer");

fn reference() -> Value {
    let text =
        std::fs::read_to_string(format!("{DATA}/reference_128.json")).expect("reference data");
    serde_json::from_str(&text).unwrap()
}

fn series(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

/// Parses a little-endian f64 .npy file (header, then raw data).
fn read_npy(path: &str) -> Vec<f64> {
    let bytes = std::fs::read(path).unwrap();
    assert_eq!(&bytes[..6], b"\x93NUMPY");
    let header_len = if bytes[6] == 1 {
        u16::from_le_bytes([bytes[8], bytes[9]]) as usize + 10
    } else {
        u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize + 12
    };
    let header = std::str::from_utf8(&bytes[10..header_len]).unwrap();
    assert!(header.contains("'<f8'") && header.contains("'fortran_order': False"));
    bytes[header_len..]
        .chunks_exact(8)
        .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
        .collect()
}

fn kahan_sum(values: &[f64]) -> f64 {
    let (mut sum, mut carry) = (0.0f64, 0.0f64);
    for &v in values {
        let y = v - carry;
        let t = sum + y;
        carry = (t - sum) - y;
        sum = t;
    }
    sum
}

fn reference_solver() -> (Solver<f64>, StepControls<f64>, SolverState<f64>) {
    let grid = Grid::new(128, 128, 10.0, 10.0);
    let config = SolverConfig {
        grid,
        dt: 1e-3,
        background_velocity: 1.0,
        advection: Scheme::Upwind,
        body: Some(Ellipse::new(0.5, 0.06, 298)),
        gait: Gait {
            modes: 6,
            frequency: 0.5,
            phase_lag: std::f64::consts::FRAC_PI_2,
            pitch_offset: 0.0,
        },
        body_force: None,
    };
    let rheology = Rheology::Newtonian { viscosity: 1e-3 };
    let mut u = vec![0.0; 24];
    u[6] = 0.2; // b_1
    u[18] = 0.25; // beta_1
    let controls = StepControls {
        gait: u,
        pitch_continuity: 0.0,
        rheology,
    };
    let solver = Solver::new(Arc::new(config), &rheology);
    let state = SolverState::at_rest(&grid, 1.0, [3.0, 5.0]);
    (solver, controls, state)
}

#[test]
fn markers_match_the_reference_layout() {
    let r = reference();
    let body = Ellipse::new(0.5, 0.06, 298);
    let x0 = series(&r["step1"]["X0_body_frame"]);
    let y0 = series(&r["step1"]["Y0_body_frame"]);
    let ds = series(&r["step1"]["dS"]);
    for l in 0..298 {
        // jnp.linspace's exact rounding is not reproduced: a few ulp of a.
        assert!((body.x0[l] - x0[l]).abs() <= 3e-16, "X0[{l}]");
        assert!((body.y0[l] - y0[l]).abs() <= 1e-16, "Y0[{l}]");
        // The reference takes ΔS from rotated positions: equal to the body-frame length up to
        // the rotation's round-off.
        assert!(
            (body.ds[l] - ds[l]).abs() <= 1e-15,
            "dS[{l}]: {} vs {}",
            body.ds[l],
            ds[l]
        );
    }
}

#[test]
fn forces_and_fields_match_jax_ib_over_600_steps() {
    let r = reference();
    let records = &r["records"];
    let truncated = &r["truncated_kernel_run"]["series"];
    let names = ["Fx", "Fy", "P_osc"];
    let dense: Vec<Vec<f64>> = names.iter().map(|n| series(&records[*n])).collect();
    let trunc: Vec<Vec<f64>> = names.iter().map(|n| series(&truncated[*n])).collect();
    let yc = series(&records["yc"]);
    let psi = series(&records["psi"]);
    let mean_before = series(&records["mean_ux_before_sk"]);
    let (mut solver, controls, mut state) = reference_solver();
    let grid = *solver.grid();
    let mut next = state.clone();
    let mut worst_trunc = [0.0f64; 3];
    let mut worst_dense = [0.0f64; 3];
    let scale: Vec<f64> = dense
        .iter()
        .map(|s| s.iter().fold(0.0f64, |m, v| m.max(v.abs())))
        .collect();
    let mut window = [0.0; 2];
    for s in 0..600 {
        let record = solver.step(&state, &controls, &mut next).unwrap();
        std::mem::swap(&mut state, &mut next);
        let ours = [record.forces.fx, record.forces.fy, record.forces.p_osc];
        for k in 0..3 {
            worst_trunc[k] = worst_trunc[k].max((ours[k] - trunc[k][s]).abs() / scale[k]);
            worst_dense[k] = worst_dense[k].max((ours[k] - dense[k][s]).abs() / scale[k]);
        }
        if s >= 300 {
            window[0] += record.forces.fx / 300.0;
            window[1] += record.forces.p_osc / 300.0;
        }
        assert!(
            (record.pose.centre_y - yc[s]).abs() <= 1e-13,
            "step {}: yc",
            s + 1
        );
        assert!(
            (record.pose.pitch - psi[s]).abs() <= 1e-14,
            "step {}: psi",
            s + 1
        );
        assert!(
            (record.mean_ux_before_station_keeping - mean_before[s]).abs() <= 1e-10,
            "step {}: mean before station keeping {} vs {}",
            s + 1,
            record.mean_ux_before_station_keeping,
            mean_before[s]
        );
        // Divergence-free and mean held, after every step.
        let div = max_abs_divergence(&grid, &state.ux, &state.uy);
        assert!(div <= 1e-12, "step {}: max |div| = {div:e}", s + 1);
        // Measured with compensated summation, so the check sees the field, not the sum.
        let mean = kahan_sum(&state.ux) / grid.cells() as f64;
        assert!(
            (mean - 1.0).abs() <= 1e-15,
            "step {}: mean u_x = {mean}",
            s + 1
        );
        if [200, 400, 600].contains(&(s + 1)) {
            let field = read_npy(&format!("{DATA}/reference_128_fields_step{}.npy", s + 1));
            let n = grid.cells();
            let du = (0..n).fold(0.0f64, |m, k| m.max((state.ux[k] - field[k]).abs()));
            let dv = (0..n).fold(0.0f64, |m, k| m.max((state.uy[k] - field[n + k]).abs()));
            eprintln!("step {}: max |Δu_x| = {du:e}, max |Δu_y| = {dv:e}", s + 1);
            // The reference fields are dense-kernel; truncation moves them by ≤ 5e-11.
            assert!(du <= 2e-10 && dv <= 2e-10, "step {}: {du:e} {dv:e}", s + 1);
        }
    }
    eprintln!("max rel diff vs truncated-kernel series (Fx, Fy, P_osc): {worst_trunc:?}");
    eprintln!("max rel diff vs dense-kernel records (Fx, Fy, P_osc): {worst_dense:?}");
    eprintln!("window means: {window:?}");
    // Same truncated kernel as the reference's truncated run: only summation order differs.
    for k in 0..3 {
        assert!(
            worst_trunc[k] <= 1e-12,
            "{}: {:e}",
            names[k],
            worst_trunc[k]
        );
        // Dense vs truncated is 2.3e-11 in the reference itself.
        assert!(
            worst_dense[k] <= 1e-10,
            "{}: {:e}",
            names[k],
            worst_dense[k]
        );
    }
    let j = series(&r["gradient"]["J"]);
    assert!(
        (window[0] - j[0]).abs() <= 1e-9 * j[0].abs(),
        "mean Fx {}",
        window[0]
    );
    assert!(
        (window[1] - j[1]).abs() <= 1e-9 * j[1].abs(),
        "mean P_osc {}",
        window[1]
    );
}

#[test]
fn gradients_match_jax_ib_reverse_mode_through_600_steps() {
    use diffmpc::core::checkpoint::MemoryBudget;
    use diffmpc::fluid::immersed::Forces;
    use diffmpc::fluid::rollout::{run_vjp, RunPlan, SweepStart};
    let r = reference();
    let g = &r["gradient"];
    let order: Vec<String> = r["run"]["u_order"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap().to_string())
        .collect();
    let (mut solver, controls, state) = reference_solver();
    let grid = *solver.grid();
    let plan = RunPlan {
        steps: 600,
        window_start: 300,
    };
    for (name, bar) in [
        (
            "Fx",
            Forces {
                fx: 1.0,
                fy: 0.0,
                p_osc: 0.0,
            },
        ),
        (
            "P_osc",
            Forces {
                fx: 0.0,
                fy: 0.0,
                p_osc: 1.0,
            },
        ),
    ] {
        let (_, controls_bar, stats) = run_vjp(
            &mut solver,
            &state,
            &controls,
            plan,
            bar,
            SolverState::zeros(&grid),
            MemoryBudget::Auto,
            SweepStart::Cold(&mut Vec::new()),
            &None,
        )
        .unwrap();
        assert!(stats.peak_states <= 52, "peak {}", stats.peak_states);
        let mut worst = 0.0f64;
        let scale = order
            .iter()
            .map(|n| g["d_du"][name][n].as_f64().unwrap().abs())
            .fold(0.0f64, f64::max);
        for (k, n) in order.iter().enumerate() {
            let expected = g["d_du"][name][n].as_f64().unwrap();
            let rel = (controls_bar.gait[k] - expected).abs() / scale;
            worst = worst.max(rel);
            assert!(
                rel <= 1e-9,
                "d {name}/d {n}: {} vs {expected} (rel {rel:e})",
                controls_bar.gait[k]
            );
        }
        let d_log_nu = controls_bar.rheology[0] * 1e-3;
        let expected = g["d_dlog_viscosity"][name].as_f64().unwrap();
        let rel_nu = (d_log_nu - expected).abs() / expected.abs();
        eprintln!("{name}: max rel diff of d/du {worst:e}, d/dlog nu {rel_nu:e}");
        // The reference's own truncated-vs-dense gradient gap is 1.8e-11.
        assert!(
            rel_nu <= 1e-9,
            "d {name}/d log nu: {d_log_nu} vs {expected}"
        );
    }
}
