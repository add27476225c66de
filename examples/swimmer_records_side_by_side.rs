//! Whether to turn on the swimmer's `side_by_side_records` on this host: a paired A/B of the
//! same records' forward runs and JVPs handed to the plant in one call (`Plant::step_many`,
//! `Plant::step_jvp_many`), side by side on the pool and one after another, alternating which
//! goes first in every round so that a drift of the machine's speed hits both alike.
//!
//! `cargo run --release --example swimmer_records_side_by_side [rounds] [records] [periods]`
//! (defaults 7, 5, 1): the paper's 256² swimmer with `periods` flapping periods per control step
//! (2 000 solver steps each; the paper's control step is 2), `records` states one control step
//! apart. Prints each round's times and ratios, then the median ratios (below 1: side by side is
//! faster). The results are the same bits either way (`tests/suite/swimmer_batch.rs`).

use std::time::Instant;

use diffmpc::core::plant::{step_each, step_jvp_each, JvpJob, StepJob};
use diffmpc::fluid::SwimmerPlant;
use diffmpc::plants::default_config;
use diffmpc::Plant;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

fn main() {
    let arg = |k: usize, default: usize| {
        std::env::args()
            .nth(k)
            .and_then(|s| s.parse().ok())
            .unwrap_or(default)
    };
    let (rounds, records, periods) = (arg(1, 7).max(1), arg(2, 5).max(2), arg(3, 1).max(1));
    let mut config: serde_json::Value =
        serde_json::from_str(default_config("swimmer").unwrap()).unwrap();
    config["warmup_periods"] = serde_json::json!(0);
    config["periods_per_step"] = serde_json::json!(periods);
    config["measure_periods"] = serde_json::json!(1);
    config["side_by_side_records"] = serde_json::json!(true);
    let mut plant = SwimmerPlant::from_config(&config).unwrap();
    let d = plant.dims();
    let (theta, u) = (plant.nominal_theta(), plant.nominal_input());
    println!(
        "256² swimmer, {} solver steps per control step, {records} records, {} threads",
        plant.solver_steps(),
        match plant.config().threads {
            0 => rayon::current_num_threads(),
            t => t,
        }
    );
    let mut x = plant.initial_state().unwrap();
    let mut starts = vec![];
    for _ in 0..records {
        let (mut x_next, mut y) = (vec![0.0; d.nx], vec![0.0; d.ny]);
        plant.step(&x, &u, &theta, &mut x_next, &mut y).unwrap();
        starts.push(x);
        x = x_next;
    }
    let (zeros_x, zeros_u, theta_dot) = (vec![0.0; d.nx], vec![0.0; d.nu], vec![1.0; d.ntheta]);
    let mut outs: Vec<(Vec<f64>, Vec<f64>)> = starts
        .iter()
        .map(|_| (vec![0.0; d.nx], vec![0.0; d.ny]))
        .collect();
    let (mut jvp_ratios, mut forward_ratios) = (vec![], vec![]);
    for round in 0..rounds {
        // [JVPs, forwards] × [side by side, one after another], in seconds.
        let mut t = [[0.0f64; 2]; 2];
        for pass in 0..2 {
            let side = (pass + round) % 2 == 0;
            let mut jobs: Vec<JvpJob> = starts
                .iter()
                .zip(outs.iter_mut())
                .map(|(x, (x_next_dot, y_dot))| JvpJob {
                    x,
                    u: &u,
                    theta: &theta,
                    x_dot: &zeros_x,
                    u_dot: &zeros_u,
                    theta_dot: &theta_dot,
                    x_next_dot,
                    y_dot,
                    value: None,
                })
                .collect();
            let start = Instant::now();
            if side {
                plant.step_jvp_many(&mut jobs).unwrap();
            } else {
                step_jvp_each(&mut plant, &mut jobs).unwrap();
            }
            t[0][usize::from(!side)] = start.elapsed().as_secs_f64();
            drop(jobs);
            let mut jobs: Vec<StepJob> = starts
                .iter()
                .zip(outs.iter_mut())
                .map(|(x, (x_next, y))| StepJob {
                    x,
                    u: &u,
                    theta: &theta,
                    x_next,
                    y,
                })
                .collect();
            let start = Instant::now();
            if side {
                plant.step_many(&mut jobs).unwrap();
            } else {
                step_each(&mut plant, &mut jobs).unwrap();
            }
            t[1][usize::from(!side)] = start.elapsed().as_secs_f64();
        }
        println!(
            "round {round}: {records} JVPs {:.2} s side by side, {:.2} s one after another (ratio {:.3}); \
             {records} forwards {:.2} s vs {:.2} s (ratio {:.3})",
            t[0][0],
            t[0][1],
            t[0][0] / t[0][1],
            t[1][0],
            t[1][1],
            t[1][0] / t[1][1]
        );
        jvp_ratios.push(t[0][0] / t[0][1]);
        forward_ratios.push(t[1][0] / t[1][1]);
    }
    println!(
        "median ratio, side by side / one after another: JVPs {:.3}, forwards {:.3} (below 1: side by side is faster)",
        median(jvp_ratios),
        median(forward_ratios)
    );
}
