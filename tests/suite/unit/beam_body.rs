//! Unit tests of `src/beam/body.rs` (moved out of the crate: a `#[cfg(test)]` module makes `cargo test`
//! compile the whole library a second time, as its own test harness).

use diffmpc::beam::body::*;
#[allow(unused_imports)]
use diffmpc::beam::species::Relativistic;
#[allow(unused_imports)]
use diffmpc::beam::Map7;

fn closed_form(z: f64) -> [f64; 4] {
    let (c0, c1) = if z > 0.0 {
        (z.sqrt().cos(), z.sqrt().sin() / z.sqrt())
    } else {
        ((-z).sqrt().cosh(), (-z).sqrt().sinh() / (-z).sqrt())
    };
    [c0, c1, (1.0 - c0) / z, (1.0 - c1) / z]
}

#[test]
fn series_and_closed_forms_agree_on_both_sides_of_the_switch() {
    // At |z| just below 1 the series is used, just above the closed form: the two must meet.
    for z in [-1.0 + 1e-12, 1.0 - 1e-12, 0.3, -0.7, 0.999] {
        let s = stumpff(z);
        let c = closed_form(z);
        for k in 0..4 {
            assert!(
                (s[k] - c[k]).abs() < 1e-15,
                "z={z} k={k}: {} vs {}",
                s[k],
                c[k]
            );
        }
    }
    let below = stumpff(1.0 - 1e-15);
    let above = stumpff(1.0 + 1e-15);
    for k in 0..6 {
        assert!((below[k] - above[k]).abs() < 1e-14, "k={k}");
    }
}

#[test]
fn stumpff_derivatives_match_central_differences() {
    for z in [-3.0, -0.4, 1e-3, 0.6, 2.5, 30.0] {
        let d = stumpff_derivative(&stumpff(z));
        let h = 1e-6 * (1.0 + z.abs());
        let (p, m) = (stumpff(z + h), stumpff(z - h));
        for k in 0..4 {
            let fd = (p[k] - m[k]) / (2.0 * h);
            assert!((d[k] - fd).abs() < 1e-8, "z={z} k={k}: {} vs {fd}", d[k]);
        }
    }
}
