//! Save and restore of a whole closed loop (`ClosedLoop::save`/`restore`): a loop of MPC,
//! parameter estimator and MHE on a noisy linear plant, saved after step k and restored into a
//! freshly built loop, continues bit for bit as the loop that never stopped; truncated,
//! corrupted and foreign blobs (a nested one included) are errors that leave the loop as it was.
//! The swimmer's loop is checked the same way in `swimmer_closed_loop.rs`.

use diffmpc::control::closed_loop::{ClosedLoop, ClosedLoopOptions, StepRecord};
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
    {"type": "smooth", "weight": 0.1}]}"#;

const THETA_TRUE: [f64; 2] = [0.45, 0.35];

fn linear() -> Box<dyn Plant> {
    plant_from_json(LINEAR).unwrap()
}

/// The loop as a caller builds it: noise on both outputs, θ re-estimated every second step,
/// the state from an MHE. `estimator_window` is the estimator's capacity (another one makes the
/// nested estimator blob foreign while the loop's own setup is the same).
fn build(theta_true: [f64; 2], estimator_window: usize) -> ClosedLoop {
    let plant = linear();
    let dims = plant.dims();
    let options = MpcOptions {
        horizon: 5,
        solver: MpcSolver::ProjectedQuasiNewton,
        max_iterations: 12,
        ..MpcOptions::default()
    };
    let objective = Objective::from_json(OBJECTIVE, dims.ny, dims.nu).unwrap();
    let mut mpc = Mpc::new(plant.clone_box(), options, objective).unwrap();
    mpc.set_bounds(&[-1.0, -1.0], &[1.0, 1.0], &[0.3, 0.3])
        .unwrap();
    let estimator = Estimator::new(
        plant.clone_box(),
        EstimatorOptions {
            window: estimator_window,
            capacity: estimator_window,
            solver: EstimatorSolver::LevenbergMarquardt,
            max_iterations: 10,
            ..EstimatorOptions::default()
        },
    )
    .unwrap();
    let mhe = Mhe::new(
        plant.clone_box(),
        MheOptions {
            window: 4,
            ..MheOptions::default()
        },
    )
    .unwrap();
    ClosedLoop::new(
        plant,
        &theta_true,
        mpc,
        estimator,
        &[0.3, 0.2],
        &[0.0, 0.0],
        ClosedLoopOptions {
            estimate_every: 2,
            noise_std: vec![1e-3, 2e-3],
            seed: 11,
        },
    )
    .unwrap()
    .with_state_estimator(mhe)
    .unwrap()
}

/// Every number of a step record except the wall times, as bit patterns.
fn trace(r: &StepRecord) -> Vec<Vec<u64>> {
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<u64>>();
    vec![
        vec![r.step as u64],
        bits(&r.u),
        bits(&r.y_true),
        bits(&r.y_measured),
        bits(&r.theta_used),
        bits(&r.theta_after),
        bits(&[r.mpc.final_loss]),
        bits(&r.mpc_loss_history),
        bits(&r.estimation.as_ref().map_or(vec![], |e| vec![e.final_loss])),
        bits(&r.estimation_loss_history),
        bits(&r.x_used),
        bits(&r.x_true),
    ]
}

#[test]
fn a_restored_closed_loop_continues_bit_for_bit() {
    const K: usize = 5;
    let mut straight = build(THETA_TRUE, 6);
    let uninterrupted: Vec<_> = (0..2 * K)
        .map(|_| trace(&straight.step().unwrap()))
        .collect();

    let mut first = build(THETA_TRUE, 6);
    for expected in &uninterrupted[..K] {
        assert_eq!(&trace(&first.step().unwrap()), expected);
    }
    let blob = first.save();
    drop(first);
    let mut resumed = build(THETA_TRUE, 6);
    resumed.restore(&blob).unwrap();
    assert_eq!(resumed.save(), blob, "save ∘ restore is the identity");
    assert_eq!(resumed.steps_taken(), K);
    for (t, expected) in uninterrupted.iter().enumerate().skip(K) {
        assert_eq!(
            &trace(&resumed.step().unwrap()),
            expected,
            "step {t} after the restore"
        );
    }
}

fn assert_refused(result: diffmpc::Result<()>, needle: &str) {
    let message = result.expect_err("the blob must be refused").to_string();
    assert!(message.contains(needle), "{message} (expected {needle:?})");
}

#[test]
fn refused_closed_loop_blobs_change_nothing() {
    let mut saved = build(THETA_TRUE, 6);
    saved.run(4).unwrap();
    let blob = saved.save();

    let mut fresh = build(THETA_TRUE, 6);
    fresh.step().unwrap();
    let before = fresh.save();
    assert_refused(fresh.restore(&blob[..blob.len() - 1]), "truncated");
    let mut flipped = blob.clone();
    flipped[blob.len() / 3] ^= 0x04;
    assert_refused(fresh.restore(&flipped), "corrupted");
    // Another θ_true is another experiment.
    assert_refused(build([0.45, 0.36], 6).restore(&blob), "other options");
    // A nested blob refused after the MPC's was applied: the MPC is rolled back.
    let mut other_estimator = build(THETA_TRUE, 7);
    other_estimator.step().unwrap();
    let other_before = other_estimator.save();
    assert_refused(other_estimator.restore(&blob), "other options");
    assert_eq!(
        other_estimator.save(),
        other_before,
        "a refused nested restore changed the loop"
    );
    // An MPC, estimator or MHE blob is not a closed loop's.
    let mpc_blob = saved.mpc().save();
    assert_refused(
        fresh.restore(&mpc_blob),
        "an MPC controller, not a closed loop",
    );
    assert_eq!(fresh.save(), before, "a refused restore changed the loop");
}
