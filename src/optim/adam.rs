//! Adam (Kingma & Ba 2014) with a learning rate per coordinate, as PyTorch implements it (the
//! paper's optimiser): bias-corrected first and second moments, ε added to √v̂.
//!
//! The moments can outlive one run: a receding-horizon controller that carries them into the
//! next solve (shifted with its plan, [`Adam::shift`]) continues one Adam run across cycles
//! instead of restarting it. A fresh run's first step is −rate · sign(g) in every coordinate,
//! whatever |g|, so a gradient component near zero flips the step by 2 · rate when its sign
//! flips; a continued run divides by √v̂ of the gradients seen so far, and its step is a
//! continuous function of g.

use crate::error::{Error, Result};

/// Adam's hyper-parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamParameters {
    pub beta1: f64,
    pub beta2: f64,
    pub epsilon: f64,
}

impl Default for AdamParameters {
    fn default() -> Self {
        AdamParameters {
            beta1: 0.9,
            beta2: 0.999,
            epsilon: 1e-8,
        }
    }
}

/// Adam's moment state over a vector of n coordinates.
#[derive(Debug, Clone)]
pub struct Adam {
    parameters: AdamParameters,
    m: Vec<f64>,
    v: Vec<f64>,
    t: i32,
}

impl Adam {
    pub fn new(n: usize, parameters: AdamParameters) -> Self {
        Adam {
            parameters,
            m: vec![0.0; n],
            v: vec![0.0; n],
            t: 0,
        }
    }

    /// Moments carried over from an earlier run (see [`Adam::state`]); `t` is the number of
    /// steps already taken. Fails when m and v differ in length or a value is not finite or v
    /// is negative.
    pub fn from_state(
        parameters: AdamParameters,
        m: Vec<f64>,
        v: Vec<f64>,
        t: u64,
    ) -> std::result::Result<Self, String> {
        if m.len() != v.len() {
            return Err(format!(
                "m has {} values and v {}, they must have one per coordinate",
                m.len(),
                v.len()
            ));
        }
        if m.iter().chain(&v).any(|x| !x.is_finite()) || v.iter().any(|x| *x < 0.0) {
            return Err("a moment is not finite, or a second moment is negative".into());
        }
        let t = i32::try_from(t).map_err(|_| format!("step count {t} is too large"))?;
        Ok(Adam {
            parameters,
            m,
            v,
            t,
        })
    }

    /// (m, v, t): the moments and the number of steps taken.
    pub fn state(&self) -> (&[f64], &[f64], u64) {
        (&self.m, &self.v, self.t as u64)
    }

    pub fn parameters(&self) -> AdamParameters {
        self.parameters
    }

    /// Ok when these moments can continue a run of `len` coordinates with `parameters`.
    pub fn check_fits(&self, parameters: AdamParameters, len: usize) -> Result<()> {
        if self.parameters == parameters && self.m.len() == len {
            return Ok(());
        }
        Err(Error::InvalidArgument(format!(
            "continued Adam: the moments ({} coordinates, {:?}) do not fit the run ({len} \
             coordinates, {parameters:?})",
            self.m.len(),
            self.parameters
        )))
    }

    /// How many coordinates the moments cover.
    pub fn len(&self) -> usize {
        self.m.len()
    }

    pub fn is_empty(&self) -> bool {
        self.m.is_empty()
    }

    /// The receding-horizon shift of a plan of `stage`-long blocks, applied to the moments: block
    /// k takes block k + 1's, the last block keeps its own (the plan's new last stage repeats the
    /// old last one). The step count is kept, so the bias correction continues.
    pub fn shift(&mut self, stage: usize) {
        // Copying [stage, n) onto [0, n − stage) leaves the last block as it was, so the last
        // two blocks both hold the old last one.
        if stage == 0 || stage >= self.m.len() {
            return;
        }
        self.m.copy_within(stage.., 0);
        self.v.copy_within(stage.., 0);
    }

    /// The step Δ (to be added to the iterate) for gradient `g` and per-coordinate rates `lr`.
    pub fn direction(&mut self, g: &[f64], lr: &[f64], step: &mut [f64]) {
        let AdamParameters {
            beta1,
            beta2,
            epsilon,
        } = self.parameters;
        self.t += 1;
        let c1 = 1.0 - beta1.powi(self.t);
        let c2 = 1.0 - beta2.powi(self.t);
        for i in 0..g.len() {
            self.m[i] = beta1 * self.m[i] + (1.0 - beta1) * g[i];
            self.v[i] = beta2 * self.v[i] + (1.0 - beta2) * g[i] * g[i];
            let m_hat = self.m[i] / c1;
            let v_hat = self.v[i] / c2;
            step[i] = -lr[i] * m_hat / (v_hat.sqrt() + epsilon);
        }
    }
}
