//! Timing of the particle-beam plant on the IPF line (issue 15): one `step` (sample, track,
//! statistics) and one `step_vjp` (with the reverse sweep over particles and the Cholesky rule)
//! for N particles. Each call tracks afresh (nothing is cached between calls).
//!
//!     cargo run --release --example particle_plant_timing [-- N ...]   (default 2000 100000)

use std::time::Instant;

use diffmpc::beam::{plant_from_config, IPF_CONFIG};
use diffmpc::core::config::parse_json;
use diffmpc::{Plant, Result};
use serde_json::json;

fn time(label: &str, reps: usize, mut f: impl FnMut() -> Result<()>) -> Result<()> {
    f()?;
    let start = Instant::now();
    for _ in 0..reps {
        f()?;
    }
    let ms = start.elapsed().as_secs_f64() * 1e3 / reps as f64;
    println!("{label:<40} {ms:>10.3} ms");
    Ok(())
}

fn measure(mut plant: Box<dyn Plant>, label: &str, reps: usize) -> Result<()> {
    let dims = plant.dims();
    let (u, theta) = (plant.nominal_input(), plant.nominal_theta());
    let mut y = vec![0.0; dims.ny];
    let y_bar = vec![1.0; dims.ny];
    let (mut u_bar, mut theta_bar) = (vec![0.0; dims.nu], vec![0.0; dims.ntheta]);
    time(&format!("{label}: step"), reps, || {
        plant.step(&[], &u, &theta, &mut [], &mut y)
    })?;
    time(&format!("{label}: step_vjp"), reps, || {
        plant.step_vjp(
            &[],
            &u,
            &theta,
            &[],
            &y_bar,
            &mut [],
            &mut u_bar,
            &mut theta_bar,
        )
    })
}

fn main() -> Result<()> {
    let counts: Vec<usize> = std::env::args()
        .skip(1)
        .map(|a| a.parse().expect("a particle count"))
        .collect();
    let counts = if counts.is_empty() {
        vec![2000, 100_000]
    } else {
        counts
    };
    let config = parse_json(IPF_CONFIG)?;
    for n in counts {
        let mut c = config.clone();
        c["beam"]["kind"] = json!("particles");
        c["beam"]["count"] = json!(n);
        let reps = (200_000 / n).clamp(3, 100);
        measure(plant_from_config(&c)?, &format!("particles N = {n}"), reps)?;
    }
    Ok(())
}
