//! The swimmer's batches (`Plant::step_many`, `Plant::step_jvp_many`): jobs run side by side on
//! the plant's pool give the bits of one call each, the last job keeps its checkpoints for a
//! gradient as `step` does, a failure is reported by the job that failed, the progress callback
//! is never called twice at once and a cancel stops every job; the estimator's results do not
//! depend on whether its records ran side by side (`side_by_side_records`, off by default).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use diffmpc::control::estimation::{Estimator, EstimatorOptions, EstimatorSolver};
use diffmpc::core::plant::{JvpJob, StepJob};
use diffmpc::fluid::SwimmerPlant;
use diffmpc::{Error, Plant};
use serde_json::{json, Value};

fn small(threads: usize) -> Value {
    json!({"kind": "swimmer",
        "grid": {"nx": 32, "ny": 32, "lx": 3.2, "ly": 3.2}, "dt": 2e-3,
        "rheology": {"model": "newtonian", "viscosity": 2e-3},
        "body": {"semi_major": 0.5, "semi_minor": 0.06, "center": [1.2, 1.6], "markers": 32},
        "gait": {"frequency": 2.0, "modes": 2, "initial": {"pitch_sin": [0.1], "heave_sin": [0.08]}},
        "periods_per_step": 1, "measure_periods": 1, "warmup_periods": 0, "threads": threads,
        "side_by_side_records": true})
}

/// A deterministic stream in [−1, 1).
fn noise(seed: &mut u64) -> f64 {
    *seed = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    ((*seed >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
}

/// `records` states along a trajectory under gaits perturbed at random, with those gaits.
fn records(plant: &mut SwimmerPlant, records: usize) -> Vec<(Vec<f64>, Vec<f64>)> {
    let d = plant.dims();
    let theta = plant.nominal_theta();
    let mut x = plant.initial_state().unwrap();
    let mut seed = 7u64;
    let mut out = vec![];
    for _ in 0..records {
        let u: Vec<f64> = plant
            .nominal_input()
            .iter()
            .map(|v| v + 0.02 * noise(&mut seed))
            .collect();
        let (mut x_next, mut y) = (vec![0.0; d.nx], vec![0.0; d.ny]);
        plant.step(&x, &u, &theta, &mut x_next, &mut y).unwrap();
        out.push((x, u));
        x = x_next;
    }
    out
}

/// One forward job per record, writing into `out`.
fn step_jobs<'a>(
    recs: &'a [(Vec<f64>, Vec<f64>)],
    out: &'a mut [(Vec<f64>, Vec<f64>)],
    theta: &'a [f64],
) -> Vec<StepJob<'a>> {
    recs.iter()
        .zip(out.iter_mut())
        .map(|((x, u), (x_next, y))| StepJob {
            x,
            u,
            theta,
            x_next,
            y,
        })
        .collect()
}

/// Buffers for one x_next and one y per record.
fn outputs(recs: &[(Vec<f64>, Vec<f64>)], nx: usize, ny: usize) -> Vec<(Vec<f64>, Vec<f64>)> {
    recs.iter()
        .map(|_| (vec![0.0; nx], vec![0.0; ny]))
        .collect()
}

fn bits(v: &[f64]) -> Vec<u64> {
    v.iter().map(|x| x.to_bits()).collect()
}

#[test]
fn batched_steps_and_jvps_are_the_bits_of_one_call_each() {
    let mut plant = SwimmerPlant::from_config(&small(2)).unwrap();
    let d = plant.dims();
    // Five jobs on two threads: a wave of four and a wave of one.
    let recs = records(&mut plant, 5);
    let theta: Vec<f64> = plant.nominal_theta().iter().map(|t| t + 0.1).collect();
    let mut seed = 99u64;
    let tangents: Vec<(Vec<f64>, Vec<f64>, Vec<f64>)> = recs
        .iter()
        .map(|_| {
            (
                (0..d.nx).map(|_| 1e-3 * noise(&mut seed)).collect(),
                (0..d.nu).map(|_| 1e-2 * noise(&mut seed)).collect(),
                (0..d.ntheta).map(|_| noise(&mut seed)).collect(),
            )
        })
        .collect();
    // One call each, on a plant of its own.
    let mut single = SwimmerPlant::from_config(&small(2)).unwrap();
    let mut expected = vec![];
    for ((x, u), (xd, ud, td)) in recs.iter().zip(&tangents) {
        let (mut xn, mut y) = (vec![0.0; d.nx], vec![0.0; d.ny]);
        single.step(x, u, &theta, &mut xn, &mut y).unwrap();
        let (mut xv, mut yv) = (vec![0.0; d.nx], vec![0.0; d.ny]);
        let (mut xnd, mut yd) = (vec![0.0; d.nx], vec![0.0; d.ny]);
        single
            .step_jvp_with_value(
                x, u, &theta, xd, ud, td, &mut xv, &mut yv, &mut xnd, &mut yd,
            )
            .unwrap();
        assert_eq!(bits(&xv), bits(&xn), "the JVP's value is the step's");
        expected.push((xn, y, xnd, yd));
    }
    // Twice, so that the second batch runs on the workers the first one made.
    for round in 0..2 {
        let mut out = outputs(&recs, d.nx, d.ny);
        let mut jobs = step_jobs(&recs, &mut out, &theta);
        plant.step_many(&mut jobs).unwrap();
        for (k, ((xn, y), e)) in out.iter().zip(&expected).enumerate() {
            assert_eq!(bits(xn), bits(&e.0), "round {round}, job {k}: x_next");
            assert_eq!(bits(y), bits(&e.1), "round {round}, job {k}: y");
        }
        // JVPs, values asked for by every other job.
        let mut tangent_out: Vec<_> = recs
            .iter()
            .map(|_| {
                (
                    vec![0.0; d.nx],
                    vec![0.0; d.ny],
                    vec![0.0; d.nx],
                    vec![0.0; d.ny],
                )
            })
            .collect();
        let mut jobs: Vec<JvpJob> = recs
            .iter()
            .zip(&tangents)
            .zip(tangent_out.iter_mut())
            .enumerate()
            .map(|(k, (((x, u), (xd, ud, td)), (xnd, yd, xv, yv)))| JvpJob {
                x,
                u,
                theta: &theta,
                x_dot: xd,
                u_dot: ud,
                theta_dot: td,
                x_next_dot: xnd,
                y_dot: yd,
                value: (k % 2 == 0).then_some((&mut xv[..], &mut yv[..])),
            })
            .collect();
        plant.step_jvp_many(&mut jobs).unwrap();
        for (k, ((xnd, yd, xv, yv), e)) in tangent_out.iter().zip(&expected).enumerate() {
            assert_eq!(bits(xnd), bits(&e.2), "round {round}, job {k}: x_next_dot");
            assert_eq!(bits(yd), bits(&e.3), "round {round}, job {k}: y_dot");
            if k % 2 == 0 {
                assert_eq!(bits(xv), bits(&e.0), "round {round}, job {k}: value x_next");
                assert_eq!(bits(yv), bits(&e.1), "round {round}, job {k}: value y");
            }
        }
    }
    // The last job of a forward batch keeps its checkpoints, as `step` does: the gradient at its
    // point runs no first pass of its own, exactly like the one after a single step.
    let gradient_steps = |p: &mut SwimmerPlant, x: &[f64], u: &[f64]| {
        let (mut xb, mut ub, mut tb) = (vec![0.0; d.nx], vec![0.0; d.nu], vec![0.0; d.ntheta]);
        p.step_vjp(
            x,
            u,
            &theta,
            &vec![0.0; d.nx],
            &[1.0, 0.5],
            &mut xb,
            &mut ub,
            &mut tb,
        )
        .unwrap();
        (p.last_sweep().forward_steps, bits(&xb), bits(&tb))
    };
    let (x_last, u_last) = recs.last().unwrap();
    let (mut xn, mut y) = (vec![0.0; d.nx], vec![0.0; d.ny]);
    single
        .step(x_last, u_last, &theta, &mut xn, &mut y)
        .unwrap();
    let after_single = gradient_steps(&mut single, x_last, u_last);
    let mut out = outputs(&recs, d.nx, d.ny);
    let mut jobs = step_jobs(&recs, &mut out, &theta);
    plant.step_many(&mut jobs).unwrap();
    let after_batch = gradient_steps(&mut plant, x_last, u_last);
    assert_eq!(after_batch, after_single);
    // A cold gradient runs the first pass too: the comparison above can tell them apart.
    let mut cold = SwimmerPlant::from_config(&small(2)).unwrap();
    let cold_steps = gradient_steps(&mut cold, x_last, u_last);
    assert!(
        cold_steps.0 > after_single.0,
        "{} vs {}",
        cold_steps.0,
        after_single.0
    );
    assert_eq!(cold_steps.1, after_single.1);
}

#[test]
fn a_failing_job_is_reported_by_its_index_and_a_cancel_stops_every_job() {
    let mut plant = SwimmerPlant::from_config(&small(2)).unwrap();
    let d = plant.dims();
    let recs = records(&mut plant, 4);
    let theta = plant.nominal_theta();
    let mut too_fast = recs[2].1.clone();
    too_fast[3 * 2] = 5.0; // β_1 = 5 m: the Courant guard refuses it before any solver step.
    let mut out = outputs(&recs, d.nx, d.ny);
    let mut jobs: Vec<StepJob> = recs
        .iter()
        .zip(out.iter_mut())
        .enumerate()
        .map(|(k, ((x, u), (xn, y)))| StepJob {
            x,
            u: if k == 2 { &too_fast } else { u },
            theta: &theta,
            x_next: xn,
            y,
        })
        .collect();
    match plant.step_many(&mut jobs) {
        Err((2, Error::Numerical(m))) => assert!(m.contains("Courant"), "{m}"),
        Err((k, e)) => panic!("expected job 2's Courant error, got job {k}: {e}"),
        Ok(()) => panic!("a too-fast gait passed"),
    }
    drop(jobs);
    // The same batch without the bad job passes: nothing of the failure stays behind.
    let mut jobs = step_jobs(&recs, &mut out, &theta);
    plant.step_many(&mut jobs).unwrap();
    drop(jobs);

    // Progress: one call at a time, the jobs' mean fraction never going back, and a cancel at
    // 30 % stops the whole batch with `Cancelled`.
    let busy = Arc::new(AtomicBool::new(false));
    let heard = Arc::new(Mutex::new(Vec::<f64>::new()));
    let (b, h) = (Arc::clone(&busy), Arc::clone(&heard));
    plant.set_progress(Some(Arc::new(move |f: f64| {
        assert!(
            !b.swap(true, Ordering::SeqCst),
            "progress called twice at once"
        );
        std::thread::sleep(std::time::Duration::from_micros(200));
        h.lock().unwrap().push(f);
        b.store(false, Ordering::SeqCst);
        f < 0.3
    })));
    let mut jobs = step_jobs(&recs, &mut out, &theta);
    match plant.step_many(&mut jobs) {
        Err((_, Error::Cancelled(m))) => assert!(m.contains("progress callback"), "{m}"),
        other => panic!("expected a cancel, got {:?}", other.err()),
    }
    let heard = heard.lock().unwrap();
    assert!(heard.len() >= 4, "{heard:?}");
    assert!(heard.windows(2).all(|w| w[1] >= w[0]), "{heard:?}");
    assert!(heard.iter().all(|f| (0.0..=1.0).contains(f)));
    // It stopped near 30 %, not after every job had run to the end.
    assert!(*heard.last().unwrap() < 0.5, "{heard:?}");
}

#[test]
fn an_estimate_is_the_same_whether_its_records_run_side_by_side_or_not() {
    let run = |threads: usize, side_by_side: bool| {
        let mut plant = SwimmerPlant::from_config(&small(threads)).unwrap();
        let d = plant.dims();
        let recs = records(&mut plant, 3);
        let theta_true = plant.nominal_theta();
        let mut estimator = Estimator::new(
            plant.clone_box(),
            EstimatorOptions {
                window: 3,
                capacity: 3,
                solver: EstimatorSolver::LevenbergMarquardt,
                max_iterations: 4,
                tolerance: 0.0,
                output_scale: 1.0,
                ..EstimatorOptions::default()
            },
        )
        .unwrap();
        estimator.set_record_batching(side_by_side);
        for (x, u) in &recs {
            let (mut xn, mut y) = (vec![0.0; d.nx], vec![0.0; d.ny]);
            plant.step(x, u, &theta_true, &mut xn, &mut y).unwrap();
            estimator.push(x, u, &y).unwrap();
        }
        let mut theta: Vec<f64> = theta_true.iter().map(|t| t + 0.3).collect();
        let info = estimator.estimate(&mut theta).unwrap();
        (
            bits(&theta),
            bits(estimator.loss_history()),
            info.loss_evaluations,
            info.gradient_evaluations,
            theta_true,
        )
    };
    let side_by_side = run(2, true);
    // One thread (the batch runs its jobs in turn) and two threads with the records one after
    // another: the same bits.
    for serial in [run(1, true), run(2, false)] {
        assert_eq!(serial.0, side_by_side.0);
        assert_eq!(serial.1, side_by_side.1);
        assert_eq!((serial.2, serial.3), (side_by_side.2, side_by_side.3));
    }
    // And it estimated something: η̂ moved most of the way back from the 35 % start.
    let theta = f64::from_bits(side_by_side.0[0]);
    assert!(
        (theta - side_by_side.4[0]).abs() < 0.1,
        "{theta} vs {}",
        side_by_side.4[0]
    );
}
