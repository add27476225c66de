//! Snapshot sizes and the CPU time of save and restore (issue 17), for the IPF controller and an
//! estimator holding `records` beamline records (default 1000), and an MHE on the linear plant:
//!
//!     cargo run --release --example snapshot_timing [records]
//!
//! Times are process CPU time per call, averaged over repeated calls.

use std::time::Duration;

use diffmpc::control::estimation::{Estimator, EstimatorOptions};
use diffmpc::control::mhe::{Mhe, MheOptions};
use diffmpc::control::mpc::{Mpc, MpcOptions};
use diffmpc::control::objective::Objective;
use diffmpc::plants::{default_plant, plant_from_json};

fn cpu_time() -> Duration {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec through a valid pointer.
    unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut ts) };
    Duration::new(ts.tv_sec as u64, ts.tv_nsec as u32)
}

/// Mean CPU microseconds of `f` over enough calls to fill 0.2 s.
fn per_call_us(mut f: impl FnMut()) -> f64 {
    let start = cpu_time();
    let mut n = 0u32;
    while cpu_time() - start < Duration::from_millis(200) {
        f();
        n += 1;
    }
    (cpu_time() - start).as_secs_f64() * 1e6 / f64::from(n)
}

fn report(what: &str, blob: &[u8], save_us: f64, restore_us: f64) {
    println!(
        "{what:<38} {:>9} bytes   save {save_us:>9.2} µs   restore {restore_us:>9.2} µs",
        blob.len()
    );
}

fn main() {
    let records: usize = std::env::args()
        .nth(1)
        .map_or(1000, |s| s.parse().expect("records: a number"));
    let plant = default_plant("ipf").unwrap();
    let dims = plant.dims();
    let objective = Objective::from_json(
        r#"{"output_scale": 1000, "terms": [{"type": "track", "outputs": "all",
            "reference": 0.01}, {"type": "smooth", "weight": 1e-4}]}"#,
        dims.ny,
        dims.nu,
    )
    .unwrap();
    let mut mpc = Mpc::new(plant.clone_box(), MpcOptions::default(), objective).unwrap();
    let (u0, theta0) = (plant.nominal_input(), plant.nominal_theta());
    mpc.solve(&[], &theta0, &u0).unwrap();
    let blob = mpc.save();
    let save = per_call_us(|| drop(std::hint::black_box(mpc.save())));
    let restore = per_call_us(|| mpc.restore(&blob).unwrap());
    report("IPF MPC (horizon 5)", &blob, save, restore);

    let mut estimator = Estimator::new(
        plant.clone_box(),
        EstimatorOptions {
            capacity: records.max(1),
            ..EstimatorOptions::default()
        },
    )
    .unwrap();
    let y = vec![0.01; dims.ny];
    for k in 0..records {
        let u: Vec<f64> = u0.iter().map(|v| v + 1e-3 * k as f64).collect();
        estimator.push(&[], &u, &y).unwrap();
    }
    let blob = estimator.save();
    let save = per_call_us(|| drop(std::hint::black_box(estimator.save())));
    let restore = per_call_us(|| estimator.restore(&blob).unwrap());
    report(
        &format!("IPF estimator ({records} records)"),
        &blob,
        save,
        restore,
    );

    let linear = plant_from_json(
        r#"{"kind": "linear", "A": [[0.9, 0.2], [-0.1, 0.8]], "B": [[0.0], [0.5]],
            "C": [[1.0, 0.0]], "x0": [0.3, -0.2], "parameters": ["B.1.0"]}"#,
    )
    .unwrap();
    let mut mhe = Mhe::new(linear, MheOptions::default()).unwrap();
    for t in 0..10 {
        mhe.push(&[(t as f64).sin()], &[0.1 * t as f64], None)
            .unwrap();
    }
    mhe.estimate(&mut [0.5]).unwrap();
    let blob = mhe.save();
    let save = per_call_us(|| drop(std::hint::black_box(mhe.save())));
    let restore = per_call_us(|| mhe.restore(&blob).unwrap());
    report("linear MHE (window 10)", &blob, save, restore);
}
