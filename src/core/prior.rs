//! A prior's covariance given by a square root, for the moving-horizon estimator's arrival cost.
//!
//! A diagonal weight P on a field state treats every cell as independent: fitting a few probes
//! then moves a few thin streaks of cells (the readings' adjoint footprints), and the rest of a
//! smooth error stays. A correlated prior Σ = S Sᵀ spreads each reading's correction over the
//! correlation length. The estimator solves over the whitened variable w with z = x̄ + S w and
//! the arrival cost ‖w‖² (= ‖z − x̄‖²_{Σ⁻¹} where Σ is invertible), so it never forms Σ or Σ⁻¹;
//! the same change of variables is the preconditioning of variational data assimilation
//! (Courtier et al. 1994's control-variable transform): the Hessian in w is I + Sᵀ HᵀRH S.

/// S, an n × m square root of a prior covariance Σ = S Sᵀ over an n-entry state, applied
/// matrix-free. `apply_transpose` must be the exact adjoint of `apply`.
pub trait PriorSquareRoot: Send {
    /// m, the length of the whitened variable w.
    fn whitened_len(&self) -> usize;
    /// δz = S w (overwrites `dz`, n entries).
    fn apply(&self, w: &[f64], dz: &mut [f64]);
    /// w̄ = Sᵀ z̄ (overwrites `w_bar`, m entries).
    fn apply_transpose(&self, z_bar: &[f64], w_bar: &mut [f64]);
}
