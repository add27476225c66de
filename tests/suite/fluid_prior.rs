//! The swimmer's smooth arrival prior (fluid::prior::SmoothVelocityPrior): Sᵀ is the adjoint of S
//! (dot-product identity), every cell's prior standard deviation is σ (σ_P on the pressure), the
//! pose rows are zero, and the correlation between neighbouring cells is the binomial filter's
//! analytic 2k / (2k + 1) along either axis.

use crate::common;

use common::{dot, Rng};
use diffmpc::control::mhe::PriorSquareRoot;
use diffmpc::fluid::prior::SmoothVelocityPrior;

/// A non-square grid (catches a swapped index) wide enough (≥ 4k + 1 cells) for the lag-1
/// autocorrelation not to wrap.
const NX: usize = 16;
const NY: usize = 14;
const PASSES: usize = 3;
const POSE: usize = 4;

fn prior(sigma_p: f64) -> SmoothVelocityPrior {
    SmoothVelocityPrior::new(NX, NY, 0.3, sigma_p, PASSES, 3 * NX * NY + POSE).unwrap()
}

#[test]
fn the_transpose_is_the_adjoint_at_random_points() {
    let mut rng = Rng(11);
    for sigma_p in [0.0, 0.7] {
        let s = prior(sigma_p);
        let m = s.whitened_len();
        assert_eq!(m, if sigma_p > 0.0 { 3 } else { 2 } * NX * NY);
        let w = rng.vector(m, -1.0, 1.0);
        let v = rng.vector(3 * NX * NY + POSE, -1.0, 1.0);
        let (mut sw, mut stv) = (vec![0.0; v.len()], vec![0.0; m]);
        s.apply(&w, &mut sw);
        s.apply_transpose(&v, &mut stv);
        let (a, b) = (dot(&sw, &v), dot(&w, &stv));
        assert!(
            (a - b).abs() <= 1e-12 * a.abs().max(b.abs()),
            "⟨Sw, v⟩ = {a:e}, ⟨w, Sᵀv⟩ = {b:e}"
        );
    }
}

#[test]
fn every_cell_has_the_prior_deviation_and_neighbours_the_binomial_correlation() {
    let s = prior(0.7);
    let (cells, n) = (NX * NY, 3 * NX * NY + POSE);
    // Row a of S Sᵀ (the covariance of cell a with every entry) is S (Sᵀ e_a).
    let covariance_row = |a: usize| {
        let mut e = vec![0.0; n];
        e[a] = 1.0;
        let mut t = vec![0.0; s.whitened_len()];
        s.apply_transpose(&e, &mut t);
        let mut row = vec![0.0; n];
        s.apply(&t, &mut row);
        row
    };
    let expected = 2.0 * PASSES as f64 / (2.0 * PASSES as f64 + 1.0);
    for (block, sigma) in [(0, 0.3), (1, 0.3), (2, 0.7)] {
        for (i, j) in [(0, 0), (5, 9), (NX - 1, NY - 1)] {
            let a = block * cells + i * NY + j;
            let row = covariance_row(a);
            let variance = sigma * sigma;
            assert!(
                (row[a] / variance - 1.0).abs() < 1e-14,
                "variance {}",
                row[a]
            );
            let along_x = row[block * cells + ((i + 1) % NX) * NY + j] / variance;
            let along_y = row[block * cells + i * NY + (j + 1) % NY] / variance;
            for c in [along_x, along_y] {
                assert!(
                    (c - expected).abs() < 1e-14,
                    "correlation {c} vs {expected}"
                );
            }
            // No correlation across blocks, and none with the pose.
            for (k, v) in row.iter().enumerate() {
                if k / cells != block {
                    assert_eq!(*v, 0.0, "entry {k} of the row of {a}");
                }
            }
        }
    }
    let mut w = vec![1.0; s.whitened_len()];
    w[0] = 3.0;
    let mut dz = vec![f64::NAN; n];
    s.apply(&w, &mut dz);
    assert!(dz[3 * cells..].iter().all(|v| *v == 0.0), "pose moved");
    assert!(SmoothVelocityPrior::new(NX, NY, 0.0, 0.0, 1, n).is_err());
    assert!(SmoothVelocityPrior::new(NX, NY, 0.1, 0.0, 1, 2 * cells).is_err());
}
