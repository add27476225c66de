//! Unit tests of `src/beam/species.rs` (moved out of the crate: a `#[cfg(test)]` module makes `cargo test`
//! compile the whole library a second time, as its own test harness).

use diffmpc::beam::species::*;
#[allow(unused_imports)]
use diffmpc::core::config::ConfigObject;
#[allow(unused_imports)]
use diffmpc::error::{Error, Result};

#[test]
fn ipf_factors_match_the_conventions_file() {
    // CONVENTIONS §2 quotes these for 100 MeV kinetic protons, to the last printed digit.
    let rel = Relativistic::new(1_038_272_089.430_000_1, &Species::PROTON).unwrap();
    assert!((rel.gamma - 1.106_578_892_334_685).abs() < 1e-15);
    assert!((rel.beta - 0.428_195_484_730_183_26).abs() < 1e-15);
    let p0c = rel.beta * rel.gamma * PROTON_MASS_EV;
    assert!((p0c - 444_583_420.615_299_05).abs() < 1e-6);
}
