//! Adam (Kingma & Ba 2014) with a learning rate per coordinate, as PyTorch implements it (the
//! paper's optimiser): bias-corrected first and second moments, ε added to √v̂.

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
