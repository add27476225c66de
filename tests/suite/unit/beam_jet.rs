//! Unit tests of `src/beam/jet.rs` (moved out of the crate: a `#[cfg(test)]` module makes `cargo test`
//! compile the whole library a second time, as its own test harness).

use diffmpc::beam::jet::*;
#[allow(unused_imports)]
use std::ops::{Add, Div, Mul, Neg, Sub};

#[test]
fn elementary_rules_match_central_differences() {
    let f = |x: Jet<1>| {
        (x.sin() * x.cos() + x.tan() / x.sqrt()).log1pdiv() * (x * 0.7).sinc() - x.powi(3)
    };
    for x0 in [0.3, 0.8, 1.2] {
        let j = f(Jet::variable(x0, 0));
        let h = 1e-6;
        let fd = (f(Jet::constant(x0 + h)).v - f(Jet::constant(x0 - h)).v) / (2.0 * h);
        assert!(
            (j.g[0] - fd).abs() < 1e-8 * fd.abs().max(1.0),
            "{x0}: {} vs {fd}",
            j.g[0]
        );
    }
}
