//! The paper's accelerator result (§VI, `experiment.json` "expected"), asserted on the closed loop
//! of `examples/ipf_closed_loop.rs` (the same code, included here): starting from sizes above
//! 14 mm, all 8 sizes stay below 14 mm from step 3 on, and the terminal sizes end within 0.5 mm of
//! 10 mm with the paper's solvers; with diffmpc's solvers within 0.05 mm, and θ̂ within 1% of
//! θ_true after the first update.

use crate::ipf;

use ipf::{first_feasible_step, quality, run_loop, terminal_error_mm, Variant, LIMIT_MM};

#[test]
fn the_paper_solvers_reach_the_paper_result() {
    let run = run_loop(Variant::Paper, 11).unwrap();
    assert!(
        run[0].y_mm.iter().any(|&v| v > LIMIT_MM),
        "the loop must start infeasible: {:?}",
        run[0].y_mm
    );
    let first = first_feasible_step(&run);
    assert!(
        first.is_some_and(|t| t <= 3),
        "all sizes below 14 mm from step {first:?}, expected from step 3 on"
    );
    let terminal = terminal_error_mm(&run);
    assert!(terminal <= 0.5, "terminal sizes {terminal} mm from 10 mm");
}

#[test]
fn diffmpc_solvers_track_to_0_05_mm_and_identify_theta_at_the_first_update() {
    let run = run_loop(Variant::Diffmpc, 11).unwrap();
    assert!(run[0].y_mm.iter().any(|&v| v > LIMIT_MM));
    let first = first_feasible_step(&run);
    assert!(
        first.is_some_and(|t| t <= 3),
        "feasible from step {first:?}"
    );
    let terminal = terminal_error_mm(&run);
    assert!(terminal <= 0.05, "terminal sizes {terminal} mm from 10 mm");
    assert!(
        run[0].theta_error <= 0.01,
        "θ̂ after the first update is {:.3e} from θ_true (relative)",
        run[0].theta_error
    );
}

#[test]
fn diffmpc_solvers_travel_to_the_target_at_least_as_well_as_the_paper_solvers() {
    // Issue 11's control quality: on the whole trajectory, not only at the end.
    let paper = quality(&run_loop(Variant::Paper, 11).unwrap());
    let run = run_loop(Variant::Diffmpc, 11).unwrap();
    let ours = quality(&run);
    assert!(
        ours.integrated_mm <= paper.integrated_mm,
        "integrated |σ_D − 10 mm|: {ours:?} vs the paper's {paper:?}"
    );
    assert!(
        ours.worst_overshoot_mm <= paper.worst_overshoot_mm,
        "worst overshoot: {ours:?} vs the paper's {paper:?}"
    );
    assert!(
        ours.settle_step.is_some() && ours.settle_step <= paper.settle_step,
        "settling step: {ours:?} vs the paper's {paper:?}"
    );
    assert!(
        ours.max_size_from_step_2_mm < LIMIT_MM,
        "a size above 14 mm from step 2: {ours:?}"
    );
    // And the final result stays exact.
    let terminal = terminal_error_mm(&run);
    assert!(terminal <= 1e-6, "terminal sizes {terminal} mm from 10 mm");
}
