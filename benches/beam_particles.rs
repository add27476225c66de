//! Particle tracking on the IPF line (31 elements, linear maps) with 10⁵ Gaussian particles:
//!
//! - `ipf_1e5_forward`: track and read the lattice's 8 sizes;
//! - `ipf_1e5_gradient`: the same and the reverse sweep (∂(Σ ȳ·y)/∂ of the 7 quadrupole k1 and of
//!   every particle), with the default checkpoints (⌈√31⌉ = 6);
//! - `space_charge_kick_1e5_32cubed`: one `SpaceChargeKick` (Cheetah's default 32³ grid, FFTs
//!   on 64³) on the same 10⁵ particles carrying 1 nC.
//!
//! Few samples (the cases take tens of ms): the benchmark is a sanity figure, not a regression
//! gate.

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use diffmpc::beam::moments::beam_moments;
use diffmpc::beam::particles::space_charge::SpaceChargeKick;
use diffmpc::beam::particles::tracker::ParticleMeasurement;
use diffmpc::beam::particles::{ParticleBeam, ParticleTracker};
use diffmpc::beam::Lattice;
use diffmpc::core::config::parse_json;

fn setup() -> (
    Lattice,
    ParticleTracker,
    ParticleBeam,
    Vec<ParticleMeasurement>,
) {
    let lattice = Lattice::from_config(&parse_json(diffmpc::beam::IPF_CONFIG).unwrap()).unwrap();
    let (mu, cov) = beam_moments(&lattice.beam);
    let beam = ParticleBeam::gaussian(&mu, &cov, 100_000, 1, &lattice.species).unwrap();
    let tracker = ParticleTracker::new(&lattice);
    let measurements = ParticleMeasurement::from_lattice(&lattice);
    (lattice, tracker, beam, measurements)
}

fn particles(c: &mut Criterion) {
    let (lattice, tracker, beam, measurements) = setup();
    let mut group = c.benchmark_group("beam_particles");
    group.sample_size(10);
    group.bench_function("ipf_1e5_forward", |b| {
        b.iter(|| black_box(tracker.measure(&lattice, &beam, &measurements).unwrap()))
    });
    let y_bar = vec![1.0; measurements.len()];
    group.bench_function("ipf_1e5_gradient", |b| {
        b.iter(|| {
            black_box(
                tracker
                    .measure_vjp(&lattice, &beam, &measurements, &y_bar, &lattice.inputs)
                    .unwrap(),
            )
        })
    });
    let kick = SpaceChargeKick {
        effect_length_m: 0.5,
        grid_shape: [32, 32, 32],
        grid_extent_sigmas: [3.0, 3.0, 3.0],
    };
    let mut charged = beam.clone();
    charged.charges_c = vec![1e-9 / beam.len() as f64; beam.len()];
    group.bench_function("space_charge_kick_1e5_32cubed", |b| {
        b.iter(|| {
            let mut kicked = charged.clone();
            kick.apply(&mut kicked, &lattice.rel, &lattice.species)
                .unwrap();
            black_box(kicked)
        })
    });
    group.finish();
}

criterion_group!(benches, particles);
criterion_main!(benches);
