//! Wall and CPU time per call of Cheetah's `SpaceChargeKick` (forward, JVP, VJP) on 10⁵ Gaussian
//! particles carrying 1 nC (the IPF beam), Cheetah's default 32³ grid, in a rayon pool of
//! `--threads` threads (default: all cores). CPU time is quoted beside wall time because a shared
//! machine's wall clock includes time spent descheduled; the ratio is the threads kept busy.
//!
//!     cargo run --release --example space_charge_timing [-- --threads 2 --repeat 5 --particles 100000 --grid 32]

use diffmpc::beam::moments::beam_moments;
use diffmpc::beam::particles::space_charge::SpaceChargeKick;
use diffmpc::beam::particles::ParticleBeam;
use diffmpc::beam::Lattice;
use diffmpc::core::config::parse_json;
use std::time::Instant;

fn cpu_seconds() -> f64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec through a valid pointer.
    unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut ts) };
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

/// Medians over `repeat` calls of (wall, CPU) time in ms.
fn time(repeat: usize, mut op: impl FnMut()) -> (f64, f64) {
    let mut wall = Vec::new();
    let mut cpu = Vec::new();
    for _ in 0..repeat {
        let (w, c) = (Instant::now(), cpu_seconds());
        op();
        cpu.push((cpu_seconds() - c) * 1e3);
        wall.push(w.elapsed().as_secs_f64() * 1e3);
    }
    wall.sort_by(f64::total_cmp);
    cpu.sort_by(f64::total_cmp);
    (wall[repeat / 2], cpu[repeat / 2])
}

fn arg(args: &[String], name: &str, default: usize) -> usize {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .and_then(|s| s.parse().ok())
        .unwrap_or(default)
}

fn main() -> diffmpc::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let threads = arg(&args, "--threads", 0);
    let repeat = arg(&args, "--repeat", 5).max(1);
    let count = arg(&args, "--particles", 100_000);
    let cells = arg(&args, "--grid", 32);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("a rayon pool");
    let lattice = Lattice::from_config(&parse_json(diffmpc::beam::IPF_CONFIG)?)?;
    let (mu, cov) = beam_moments(&lattice.beam);
    let mut beam = ParticleBeam::gaussian(&mu, &cov, count, 1, &lattice.species)?;
    beam.charges_c = vec![1e-9 / count as f64; count];
    let kick = SpaceChargeKick {
        effect_length_m: 0.5,
        grid_shape: [cells; 3],
        grid_extent_sigmas: [3.0, 3.0, 3.0],
    };
    let tangents = beam.particles.clone();
    println!(
        "# space-charge kick, {count} particles, {cells}³ grid, {} threads, median of {repeat}",
        pool.current_num_threads()
    );
    println!("{:<8} {:>10} {:>10}", "call", "wall ms", "CPU ms");
    pool.install(|| {
        let (w, c) = time(repeat, || {
            let mut kicked = beam.clone();
            kick.apply(&mut kicked, &lattice.rel, &lattice.species)
                .expect("kick");
        });
        println!("{:<8} {w:>10.2} {c:>10.2}", "forward");
        let (w, c) = time(repeat, || {
            let mut dot = tangents.clone();
            kick.apply_jvp(&beam, &lattice.rel, &lattice.species, &mut dot)
                .expect("jvp");
        });
        println!("{:<8} {w:>10.2} {c:>10.2}", "jvp");
        let (w, c) = time(repeat, || {
            let mut bar = tangents.clone();
            kick.apply_vjp(&beam, &lattice.rel, &lattice.species, &mut bar)
                .expect("vjp");
        });
        println!("{:<8} {w:>10.2} {c:>10.2}", "vjp");
    });
    Ok(())
}
