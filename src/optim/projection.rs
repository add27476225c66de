//! The feasible set of an MPC plan (paper eqs. 15–16): per input j and stage k,
//!
//!     u_min_j ≤ v_kj ≤ u_max_j,     |v_kj − v_{k−1,j}| ≤ Δu_max_j,     v_{−1} = u_prev,
//!
//! with the paper's sequential clamp (stage by stage: clamp to the rate band around the previous
//! projected input, then to the box) and its VJP, and the same set as linear inequalities for the
//! exact Euclidean projection and the quasi-Newton subproblems of [`crate::optim::qp`].

use crate::error::{Error, Result};
use crate::optim::qp::Constraint;

/// Box and rate bounds for a plan of `horizon` stages of `nu` inputs. Infinite bounds are absent.
#[derive(Debug, Clone, PartialEq)]
pub struct PlanBounds {
    pub u_min: Vec<f64>,
    pub u_max: Vec<f64>,
    pub du_max: Vec<f64>,
}

impl PlanBounds {
    /// No constraints at all.
    pub fn unbounded(nu: usize) -> Self {
        PlanBounds {
            u_min: vec![f64::NEG_INFINITY; nu],
            u_max: vec![f64::INFINITY; nu],
            du_max: vec![f64::INFINITY; nu],
        }
    }

    /// Validated bounds: NaN nowhere, u_min ≤ u_max, Δu_max ≥ 0.
    pub fn new(u_min: &[f64], u_max: &[f64], du_max: &[f64]) -> Result<Self> {
        let nu = u_min.len();
        if u_max.len() != nu || du_max.len() != nu {
            return Err(Error::LengthMismatch(format!(
                "bounds: u_min has {nu} values, u_max {}, du_max {} (all must be nu)",
                u_max.len(),
                du_max.len()
            )));
        }
        for j in 0..nu {
            if u_min[j].is_nan() || u_max[j].is_nan() || du_max[j].is_nan() {
                return Err(Error::NonFinite(format!(
                    "bounds: input {j} has a NaN bound"
                )));
            }
            if u_min[j] > u_max[j] {
                return Err(Error::InvalidArgument(format!(
                    "bounds: input {j} has u_min {} > u_max {} (inverted bounds)",
                    u_min[j], u_max[j]
                )));
            }
            if du_max[j] < 0.0 {
                return Err(Error::InvalidArgument(format!(
                    "bounds: input {j} has du_max {} < 0",
                    du_max[j]
                )));
            }
            if u_min[j] == f64::INFINITY || u_max[j] == f64::NEG_INFINITY {
                return Err(Error::InvalidArgument(format!(
                    "bounds: input {j} has an empty box [{}, {}]",
                    u_min[j], u_max[j]
                )));
            }
        }
        Ok(PlanBounds {
            u_min: u_min.to_vec(),
            u_max: u_max.to_vec(),
            du_max: du_max.to_vec(),
        })
    }

    pub fn nu(&self) -> usize {
        self.u_min.len()
    }

    /// Fails when u_prev is so far outside the box that no first input satisfies both the box and
    /// the rate limit (the feasible set is empty).
    pub fn check_reachable(&self, u_prev: &[f64]) -> Result<()> {
        for j in 0..self.nu() {
            let (lo, hi, d) = (self.u_min[j], self.u_max[j], self.du_max[j]);
            if u_prev[j] + d < lo || u_prev[j] - d > hi {
                return Err(Error::InvalidArgument(format!(
                    "bounds: input {j}: u_prev = {} is more than du_max = {d} outside [{lo}, {hi}], \
                     so no feasible plan exists",
                    u_prev[j]
                )));
            }
        }
        Ok(())
    }

    /// The paper's projection: v_k = clamp(clamp(z_k, v_{k−1} ± Δu_max), u_min, u_max). Writes the
    /// plan and, per entry, which clamp was active (for the VJP).
    pub fn sequential_clamp(&self, z: &[f64], u_prev: &[f64], v: &mut [f64], active: &mut [Clamp]) {
        let nu = self.nu();
        // Stage by stage: the rate band of stage k is centred on the already projected v_{k−1}.
        for k in 0..z.len() / nu {
            for j in 0..nu {
                let i = k * nu + j;
                let prev = if k == 0 { u_prev[j] } else { v[i - nu] };
                let d = self.du_max[j];
                let mut value = z[i];
                let mut clamp = Clamp::Free;
                if value > prev + d {
                    value = prev + d;
                    clamp = Clamp::Rate;
                } else if value < prev - d {
                    value = prev - d;
                    clamp = Clamp::Rate;
                }
                if value > self.u_max[j] {
                    value = self.u_max[j];
                    clamp = Clamp::Box;
                } else if value < self.u_min[j] {
                    value = self.u_min[j];
                    clamp = Clamp::Box;
                }
                v[i] = value;
                active[i] = clamp;
            }
        }
    }

    /// VJP of [`PlanBounds::sequential_clamp`]: z̄ from v̄. A free entry passes its cotangent
    /// through, a rate-clamped one (v_k = v_{k−1} ± Δu) hands it to the previous stage, a
    /// box-clamped one stops it.
    pub fn sequential_clamp_vjp(&self, active: &[Clamp], v_bar: &[f64], z_bar: &mut [f64]) {
        let nu = self.nu();
        let n = v_bar.len() / nu;
        let mut carry = v_bar.to_vec();
        for k in (0..n).rev() {
            for j in 0..nu {
                let i = k * nu + j;
                match active[i] {
                    Clamp::Free => z_bar[i] = carry[i],
                    Clamp::Box => z_bar[i] = 0.0,
                    Clamp::Rate => {
                        z_bar[i] = 0.0;
                        if k > 0 {
                            carry[i - nu] += carry[i];
                        }
                    }
                }
            }
        }
    }

    /// The feasible set of a `horizon`-stage plan as inequalities aᵀv ≥ b (finite bounds only).
    pub fn constraints(&self, horizon: usize, u_prev: &[f64]) -> Vec<Constraint> {
        let nu = self.nu();
        let mut out = Vec::new();
        for k in 0..horizon {
            for j in 0..nu {
                let i = k * nu + j;
                if self.u_min[j].is_finite() {
                    out.push(Constraint::single(i, 1.0, self.u_min[j]));
                }
                if self.u_max[j].is_finite() {
                    out.push(Constraint::single(i, -1.0, -self.u_max[j]));
                }
                let d = self.du_max[j];
                if d.is_finite() {
                    if k == 0 {
                        out.push(Constraint::single(i, 1.0, u_prev[j] - d));
                        out.push(Constraint::single(i, -1.0, -u_prev[j] - d));
                    } else {
                        out.push(Constraint::pair(i, 1.0, i - nu, -1.0, -d));
                        out.push(Constraint::pair(i, -1.0, i - nu, 1.0, -d));
                    }
                }
            }
        }
        out
    }
}

/// Which clamp of the sequential projection was active for one entry.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Clamp {
    Free,
    Rate,
    Box,
}
