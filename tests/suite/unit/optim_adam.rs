//! Unit tests of `src/optim/adam.rs` (moved out of the crate: a `#[cfg(test)]` module makes `cargo test`
//! compile the whole library a second time, as its own test harness).

use diffmpc::optim::adam::*;

#[test]
fn first_step_is_learning_rate_times_sign_of_gradient() {
    // With bias correction, m̂/√v̂ = g/|g| on the first step.
    let mut adam = Adam::new(2, AdamParameters::default());
    let mut step = [0.0; 2];
    adam.direction(&[3.0, -0.5], &[0.1, 0.01], &mut step);
    assert!(
        (step[0] + 0.1).abs() < 1e-9 && (step[1] - 0.01).abs() < 1e-9,
        "{step:?}"
    );
}
