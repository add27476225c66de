//! Save and restore (issue 17): a closed loop of MPC, parameter estimator and MHE on the linear
//! plant, saved after step k and restored into freshly created objects, continues bit for bit
//! as the loop that never stopped; truncated, corrupted and foreign blobs are errors that leave
//! the object as it was. The same for the IPF beamline's MPC + estimator loop.

#![allow(clippy::needless_range_loop)]

use crate::common;

use common::Rng;
use diffmpc::beam::plant::BeamlinePlant;
use diffmpc::control::estimation::{Estimator, EstimatorOptions, EstimatorSolver};
use diffmpc::control::mhe::{Mhe, MheOptions};
use diffmpc::control::mpc::{Mpc, MpcOptions, MpcSolver};
use diffmpc::control::objective::Objective;
use diffmpc::plants::plant_from_json;
use diffmpc::Plant;

const LINEAR: &str = r#"{"kind": "linear",
    "A": [[0.9, 0.2, 0.0], [-0.1, 0.8, 0.1], [0.0, 0.1, 0.7]],
    "B": [[0.0, 0.1], [0.5, 0.0], [0.1, 0.3]],
    "C": [[1.0, 0.3, 0.0], [0.0, 0.5, 1.0]],
    "D": [[0.0, 0.1], [0.2, 0.0]],
    "x0": [0.3, -0.2, 0.1], "parameters": ["C.0.1", "D.1.0"]}"#;

const OBJECTIVE: &str = r#"{"terms": [
    {"type": "track", "outputs": "all", "reference": [0.5, -0.2]},
    {"type": "smooth", "weight": 0.1},
    {"type": "soft_upper", "outputs": [0], "bound": 0.8, "weight": 10}]}"#;

/// The three objects of the loop, created as a caller creates them (the run-time settings made
/// after creation are part of what a restore must bring back, so they are made in `configure`).
struct Loop {
    mpc: Mpc,
    estimator: Estimator,
    mhe: Mhe,
}

fn linear() -> Box<dyn Plant> {
    plant_from_json(LINEAR).unwrap()
}

fn create() -> Loop {
    let plant = linear();
    let dims = plant.dims();
    let options = MpcOptions {
        horizon: 6,
        solver: MpcSolver::ProjectedQuasiNewton,
        max_iterations: 15,
        ..MpcOptions::default()
    };
    let objective = Objective::from_json(OBJECTIVE, dims.ny, dims.nu).unwrap();
    let mpc = Mpc::new(plant.clone_box(), options, objective).unwrap();
    let estimator = Estimator::new(
        plant.clone_box(),
        EstimatorOptions {
            window: 6,
            solver: EstimatorSolver::LevenbergMarquardt,
            max_iterations: 10,
            ..EstimatorOptions::default()
        },
    )
    .unwrap();
    let mhe = Mhe::new(
        plant,
        MheOptions {
            window: 4,
            ..MheOptions::default()
        },
    )
    .unwrap();
    Loop {
        mpc,
        estimator,
        mhe,
    }
}

fn configure(l: &mut Loop) {
    l.mpc
        .set_bounds(&[-1.0, -1.0], &[1.0, 1.0], &[0.3, 0.3])
        .unwrap();
    l.mpc.set_learning_rates(&[0.05, 0.02]).unwrap();
    l.estimator.set_bounds(&[-2.0, -2.0], &[2.0, 2.0]).unwrap();
    l.estimator.set_prior(&[0.3, 0.2], 1e-3).unwrap();
    l.estimator.set_output_weights(&[1.0, 2.0]).unwrap();
    l.mhe.set_arrival_prior(&[0.0; 3], &[0.1]).unwrap();
    l.mhe.set_output_weights(&[100.0, 50.0]).unwrap();
}

/// What the caller carries between steps (its own variables, not the library's).
#[derive(Clone)]
struct Carry {
    x_true: Vec<f64>,
    x_hat: Vec<f64>,
    theta_hat: Vec<f64>,
    u_prev: Vec<f64>,
    rng: u64,
}

/// Every number a step produced, as bit patterns.
fn bits(v: &[f64]) -> Vec<u64> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// One closed-loop step; returns its trace. Step 3 moves the set point and the window, step 5
/// masks a reading, so run-time changes and masks are part of what is saved.
fn step(l: &mut Loop, truth: &mut dyn Plant, c: &mut Carry, t: usize) -> Vec<Vec<u64>> {
    let theta_true = [0.45, 0.35];
    if t == 3 {
        l.mpc
            .objective_mut()
            .set_reference(0, &[0.3, 0.1], 6)
            .unwrap();
        l.mpc.objective_mut().set_term_weight(1, 0.2).unwrap();
        l.estimator.set_window(5).unwrap();
    }
    let solution = l.mpc.solve(&c.x_hat, &c.theta_hat, &c.u_prev).unwrap();
    let u = solution.u_apply.clone();
    let mut x_next = vec![0.0; 3];
    let mut y = vec![0.0; 2];
    truth
        .step(&c.x_true, &u, &theta_true, &mut x_next, &mut y)
        .unwrap();
    let mut rng = Rng(c.rng);
    for v in y.iter_mut() {
        *v += 1e-3 * rng.gaussian();
    }
    c.rng = rng.0;
    let mask = if t == 5 {
        Some(&[true, false][..])
    } else {
        None
    };
    l.estimator.push_masked(&c.x_hat, &u, &y, mask).unwrap();
    let estimate = l.estimator.estimate(&mut c.theta_hat).unwrap();
    l.mhe.push(&u, &y, mask).unwrap();
    let mut theta = c.theta_hat.clone();
    let mhe_info = l.mhe.estimate(&mut theta).unwrap();
    c.x_hat = l.mhe.state_estimate().to_vec();
    c.x_true = x_next;
    c.u_prev = u.clone();
    vec![
        bits(&u),
        bits(l.mpc.plan()),
        bits(l.mpc.loss_history()),
        bits(&[
            solution.info.final_loss,
            estimate.final_loss,
            mhe_info.final_loss,
        ]),
        bits(&c.theta_hat),
        bits(l.estimator.loss_history()),
        bits(&c.x_hat),
        bits(l.mhe.loss_history()),
    ]
}

fn start() -> (Loop, Box<dyn Plant>, Carry) {
    let mut l = create();
    configure(&mut l);
    let mut truth = linear();
    let carry = Carry {
        x_true: truth.initial_state().unwrap(),
        x_hat: vec![0.0; 3],
        theta_hat: vec![0.3, 0.2],
        u_prev: vec![0.0, 0.0],
        rng: 17,
    };
    (l, truth, carry)
}

#[test]
fn a_restored_linear_loop_continues_bit_for_bit() {
    const K: usize = 6;
    let (mut a, mut truth_a, mut carry_a) = start();
    let uninterrupted: Vec<_> = (0..2 * K)
        .map(|t| step(&mut a, truth_a.as_mut(), &mut carry_a, t))
        .collect();

    let (mut b, mut truth_b, mut carry_b) = start();
    for t in 0..K {
        let trace = step(&mut b, truth_b.as_mut(), &mut carry_b, t);
        assert_eq!(trace, uninterrupted[t], "step {t} before the save");
    }
    let blobs = (b.mpc.save(), b.estimator.save(), b.mhe.save());
    drop(b);
    // Fresh objects, created but not configured: the bounds, rates, prior, weights, window and
    // set point must all come back from the blobs.
    let mut restored = create();
    restored.mpc.restore(&blobs.0).unwrap();
    restored.estimator.restore(&blobs.1).unwrap();
    restored.mhe.restore(&blobs.2).unwrap();
    assert_eq!(
        restored.mpc.save(),
        blobs.0,
        "save ∘ restore is the identity"
    );
    assert_eq!(restored.estimator.save(), blobs.1);
    assert_eq!(restored.mhe.save(), blobs.2);
    for t in K..2 * K {
        let trace = step(&mut restored, truth_b.as_mut(), &mut carry_b, t);
        assert_eq!(trace, uninterrupted[t], "step {t} after the restore");
    }
}

/// Every way a blob can be wrong, each refused with its own message.
fn assert_refused(result: diffmpc::Result<()>, needle: &str) {
    let message = result.expect_err("the blob must be refused").to_string();
    assert!(message.contains(needle), "{message} (expected {needle:?})");
}

#[test]
fn truncated_corrupted_and_foreign_blobs_are_errors_that_change_nothing() {
    let (mut l, mut truth, mut carry) = start();
    for t in 0..4 {
        step(&mut l, truth.as_mut(), &mut carry, t);
    }
    let (mpc, estimator, mhe) = (l.mpc.save(), l.estimator.save(), l.mhe.save());
    for (name, blob) in [("mpc", &mpc), ("estimator", &estimator), ("mhe", &mhe)] {
        let mut fresh = create();
        let before = (fresh.mpc.save(), fresh.estimator.save(), fresh.mhe.save());
        let restore = |fresh: &mut Loop, bytes: &[u8]| match name {
            "mpc" => fresh.mpc.restore(bytes),
            "estimator" => fresh.estimator.restore(bytes),
            _ => fresh.mhe.restore(bytes),
        };
        assert_refused(restore(&mut fresh, &blob[..blob.len() - 1]), "truncated");
        assert_refused(restore(&mut fresh, &blob[..20]), "truncated");
        assert_refused(restore(&mut fresh, &[]), "not a diffmpc snapshot");
        let mut flipped = blob.clone();
        flipped[blob.len() / 2] ^= 0x10;
        assert_refused(restore(&mut fresh, &flipped), "corrupted");
        let mut version = blob.clone();
        version[8] = 2;
        assert_refused(restore(&mut fresh, &version), "format version 2");
        let mut rng = Rng(99);
        for _ in 0..200 {
            let len = (rng.next_u64() % (2 * blob.len() as u64)) as usize;
            let noise: Vec<u8> = (0..len).map(|_| rng.next_u64() as u8).collect();
            assert!(restore(&mut fresh, &noise).is_err());
            // Random bytes behind a valid header: refused by the checksum.
            let mut framed = blob[..40.min(blob.len())].to_vec();
            framed.extend_from_slice(&noise);
            assert!(restore(&mut fresh, &framed).is_err());
        }
        let after = (fresh.mpc.save(), fresh.estimator.save(), fresh.mhe.save());
        assert_eq!(
            before, after,
            "{name}: a refused restore changed the object"
        );
    }
    // Foreign: another kind, another plant, other options.
    let mut fresh = create();
    assert_refused(
        fresh.mpc.restore(&estimator),
        "parameter estimator, not an MPC",
    );
    assert_refused(fresh.estimator.restore(&mhe), "foreign");
    assert_refused(fresh.mhe.restore(&mpc), "foreign");
    let other_plant = plant_from_json(&LINEAR.replace(r#""C.0.1", "#, "")).unwrap();
    let mut other = Estimator::new(other_plant, EstimatorOptions::default()).unwrap();
    assert_refused(other.restore(&estimator), "another plant");
    let plant = linear();
    let dims = plant.dims();
    let objective = Objective::from_json(OBJECTIVE, dims.ny, dims.nu).unwrap();
    let mut longer = Mpc::new(
        plant,
        MpcOptions {
            horizon: 7,
            ..MpcOptions::default()
        },
        objective,
    )
    .unwrap();
    assert_refused(longer.restore(&mpc), "other options");
}

/// The IPF beamline as the estimator and controller see it; `linearise` switches the plant's
/// record linearisations (ARCHITECTURE.md, "Fast static plant") through the config key a C
/// caller has (`record_linearisation`).
fn ipf(linearise: bool) -> Box<dyn Plant> {
    let mut config: serde_json::Value = serde_json::from_str(diffmpc::beam::IPF_CONFIG).unwrap();
    config["record_linearisation"] = serde_json::json!(linearise);
    let plant = BeamlinePlant::from_config(&config).unwrap();
    assert_eq!(plant.linearised_records(), 0);
    Box::new(plant)
}

/// The beamline loop (MPC on the incoming beam estimated by LM, true beam off nominal), run
/// 2K steps uninterrupted and K + K steps with a save and restore in between; returns the two
/// traces of (u, θ̂, plan) after the restore point.
/// (u, θ̂, plan) of each step.
type Traces = Vec<[Vec<f64>; 3]>;

fn beamline_traces(linearise: bool) -> (Traces, Traces) {
    const K: usize = 3;
    let make = || {
        let plant = ipf(linearise);
        let dims = plant.dims();
        let objective = Objective::from_json(
            r#"{"output_scale": 1000, "terms": [
                {"type": "track", "outputs": "all", "reference": 0.01}]}"#,
            dims.ny,
            dims.nu,
        )
        .unwrap();
        let mpc = Mpc::new(
            plant.clone_box(),
            MpcOptions {
                max_iterations: 20,
                ..MpcOptions::default()
            },
            objective,
        )
        .unwrap();
        let estimator = Estimator::new(
            plant,
            EstimatorOptions {
                solver: EstimatorSolver::LevenbergMarquardt,
                max_iterations: 8,
                output_scale: 1000.0,
                ..EstimatorOptions::default()
            },
        )
        .unwrap();
        (mpc, estimator)
    };
    let mut truth = ipf(false);
    let dims = truth.dims();
    // The true incoming beam off nominal (issue 17's 0.75, 1.3, 1.25, 0.8 × nominal).
    let truth_theta: Vec<f64> = truth
        .nominal_theta()
        .iter()
        .zip([0.75, 1.3, 1.25, 0.8].iter().cycle())
        .map(|(t, f)| t * f)
        .collect();
    let mut run = |mpc: &mut Mpc,
                   estimator: &mut Estimator,
                   theta_hat: &mut Vec<f64>,
                   u_prev: &mut Vec<f64>| {
        let u = mpc.solve(&[], theta_hat, u_prev).unwrap().u_apply;
        let mut y = vec![0.0; dims.ny];
        truth.step(&[], &u, &truth_theta, &mut [], &mut y).unwrap();
        estimator.push(&[], &u, &y).unwrap();
        estimator.estimate(theta_hat).unwrap();
        *u_prev = u.clone();
        [u, theta_hat.clone(), mpc.plan().to_vec()]
    };
    let nominal = (truth_theta.len(), ipf(false).nominal_input());
    let theta0 = ipf(false).nominal_theta();
    let (mut mpc, mut estimator) = make();
    let (mut theta_hat, mut u_prev) = (theta0.clone(), nominal.1.clone());
    let uninterrupted: Vec<_> = (0..2 * K)
        .map(|_| run(&mut mpc, &mut estimator, &mut theta_hat, &mut u_prev))
        .collect();
    let (mut mpc, mut estimator) = make();
    let (mut theta_hat, mut u_prev) = (theta0, nominal.1);
    for _ in 0..K {
        run(&mut mpc, &mut estimator, &mut theta_hat, &mut u_prev);
    }
    let (mpc_blob, estimator_blob) = (mpc.save(), estimator.save());
    let (mut mpc, mut estimator) = make();
    mpc.restore(&mpc_blob).unwrap();
    estimator.restore(&estimator_blob).unwrap();
    let restored: Vec<_> = (K..2 * K)
        .map(|_| run(&mut mpc, &mut estimator, &mut theta_hat, &mut u_prev))
        .collect();
    (uninterrupted[K..].to_vec(), restored)
}

#[test]
fn a_restored_beamline_loop_continues_bit_for_bit_without_record_linearisations() {
    let (uninterrupted, restored) = beamline_traces(false);
    for (t, (a, b)) in uninterrupted.iter().zip(&restored).enumerate() {
        for (what, (x, y)) in ["u", "θ̂", "plan"].iter().zip(a.iter().zip(b)) {
            assert_eq!(bits(x), bits(y), "{what} at step {t} after the restore");
        }
    }
}

#[test]
fn with_record_linearisations_a_restored_beamline_loop_agrees_to_rounding() {
    // The plant's record linearisations are a cache that is not saved: a restored plant starts
    // without them and propagates where the uninterrupted one evaluated a linearisation, which
    // agrees with the propagation to rounding (1e-13, tests/suite/beam_gradients.rs), not bit for
    // bit. Over a few solves that stays far below 1e-9 relative.
    let (uninterrupted, restored) = beamline_traces(true);
    for (t, (a, b)) in uninterrupted.iter().zip(&restored).enumerate() {
        for (what, (x, y)) in ["u", "θ̂", "plan"].iter().zip(a.iter().zip(b)) {
            for (i, (p, q)) in x.iter().zip(y).enumerate() {
                let rel = (p - q).abs() / p.abs().max(q.abs()).max(1e-12);
                assert!(
                    rel <= 1e-9,
                    "{what}[{i}] at step {t}: {p} vs {q} ({rel:.1e})"
                );
            }
        }
    }
}
