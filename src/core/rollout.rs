//! Rollouts over a horizon and their exact reverse (VJP) and forward (JVP) derivatives
//! (SPEC §1): from x_0 and u_{0..n-1}, the outputs y_{0..n-1} and x_n; the VJP maps
//! (ȳ_{0..n-1}, x̄_n) to (ū_{0..n-1}, θ̄, x̄_0) by composing the plant's `step_vjp` backwards,
//! with the states recovered by [`crate::core::checkpoint`] under a memory budget.

use crate::core::alloc::{checked_size, try_zeros};
use crate::core::checkpoint::{reverse_sweep, MemoryBudget, ReverseSweep, SweepStats};
use crate::core::plant::{Dims, Plant};
use crate::error::{check_len, check_vector, Error, Result};

/// Outputs of a rollout.
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    /// y_0..y_{n-1}, row-major (n × ny).
    pub y: Vec<f64>,
    /// x_n (empty for a static plant).
    pub x_final: Vec<f64>,
}

/// The VJP of a rollout.
#[derive(Debug, Clone, PartialEq)]
pub struct RolloutGradient {
    /// ū_0..ū_{n-1}, row-major (n × nu).
    pub u_bar: Vec<f64>,
    pub theta_bar: Vec<f64>,
    pub x0_bar: Vec<f64>,
    pub stats: SweepStats,
}

/// The number of steps of `u_seq`, checking it against the plant's dimensions.
pub fn steps_of(dims: Dims, u_seq: &[f64]) -> Result<usize> {
    if dims.nu == 0 || u_seq.len() % dims.nu != 0 || u_seq.is_empty() {
        return Err(Error::LengthMismatch(format!(
            "rollout: u has {} values, expected a positive multiple of nu = {}",
            u_seq.len(),
            dims.nu
        )));
    }
    Ok(u_seq.len() / dims.nu)
}

fn check_primal(dims: Dims, x0: &[f64], u_seq: &[f64], theta: &[f64]) -> Result<usize> {
    let n = steps_of(dims, u_seq)?;
    check_vector("rollout: x0", x0, dims.nx)?;
    check_vector("rollout: u", u_seq, n * dims.nu)?;
    check_vector("rollout: theta", theta, dims.ntheta)?;
    Ok(n)
}

/// Whether a rollout lets non-finite values through (the optimisers read an infinite loss as
/// "step too far" and back off) or fails at the first one (the C ABI: never OK with inf/NaN).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Finiteness {
    Permissive,
    Required,
}

/// Fails with [`Error::Numerical`] naming the step and the first non-finite entry of `values`
/// (`"rollout step 1023: y[0] is inf"`), so that a rollout and the gradient at the same point
/// report the same failure.
pub fn check_step_finite(phase: &str, k: usize, what: &str, values: &[f64]) -> Result<()> {
    match values.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(i) => Err(Error::Numerical(format!(
            "{phase} step {k}: {what}[{i}] is {} (the computation overflowed or is undefined at \
             this point)",
            values[i]
        ))),
    }
}

/// y_{0..n-1} and x_n from x_0 and u_{0..n-1} (paper eq. 4, the prediction rollout).
pub fn rollout(
    plant: &mut dyn Plant,
    x0: &[f64],
    u_seq: &[f64],
    theta: &[f64],
) -> Result<Trajectory> {
    rollout_with(plant, x0, u_seq, theta, Finiteness::Permissive)
}

/// [`rollout`], optionally failing at the first step whose state or output is not finite.
pub fn rollout_with(
    plant: &mut dyn Plant,
    x0: &[f64],
    u_seq: &[f64],
    theta: &[f64],
    finiteness: Finiteness,
) -> Result<Trajectory> {
    let dims = plant.dims();
    let n = check_primal(dims, x0, u_seq, theta)?;
    let mut y = try_zeros("rollout: y", checked_size("rollout: y", n, dims.ny)?)?;
    let mut x = x0.to_vec();
    let mut x_next = vec![0.0; dims.nx];
    for k in 0..n {
        let y_k = &mut y[k * dims.ny..(k + 1) * dims.ny];
        plant
            .step(
                &x,
                &u_seq[k * dims.nu..(k + 1) * dims.nu],
                theta,
                &mut x_next,
                y_k,
            )
            .map_err(|e| e.context(&format!("rollout step {k}")))?;
        if finiteness == Finiteness::Required {
            check_step_finite("rollout", k, "y", y_k)?;
            check_step_finite("rollout", k, "x_next", &x_next)?;
        }
        std::mem::swap(&mut x, &mut x_next);
    }
    Ok(Trajectory { y, x_final: x })
}

struct VjpChain<'a> {
    plant: &'a mut dyn Plant,
    dims: Dims,
    u_seq: &'a [f64],
    theta: &'a [f64],
    y_bar: &'a [f64],
    y_scratch: Vec<f64>,
    x_bar: Vec<f64>,
    x_bar_prev: Vec<f64>,
    u_bar: Vec<f64>,
    theta_bar: Vec<f64>,
    theta_bar_step: Vec<f64>,
    finiteness: Finiteness,
}

impl ReverseSweep<Vec<f64>> for VjpChain<'_> {
    fn forward(&mut self, k: usize, x: &Vec<f64>, x_next: &mut Vec<f64>) -> Result<()> {
        let nu = self.dims.nu;
        self.plant
            .step(
                x,
                &self.u_seq[k * nu..(k + 1) * nu],
                self.theta,
                x_next,
                &mut self.y_scratch,
            )
            .map_err(|e| e.context(&format!("rollout step {k}")))?;
        if self.finiteness == Finiteness::Required {
            check_step_finite("rollout", k, "y", &self.y_scratch)?;
            check_step_finite("rollout", k, "x_next", x_next)?;
        }
        Ok(())
    }

    fn backward(&mut self, k: usize, x: &Vec<f64>) -> Result<()> {
        let Dims { nu, ny, .. } = self.dims;
        self.plant
            .step_vjp(
                x,
                &self.u_seq[k * nu..(k + 1) * nu],
                self.theta,
                &self.x_bar,
                &self.y_bar[k * ny..(k + 1) * ny],
                &mut self.x_bar_prev,
                &mut self.u_bar[k * nu..(k + 1) * nu],
                &mut self.theta_bar_step,
            )
            .map_err(|e| e.context(&format!("gradient step {k}")))?;
        std::mem::swap(&mut self.x_bar, &mut self.x_bar_prev);
        for (acc, step) in self.theta_bar.iter_mut().zip(&self.theta_bar_step) {
            *acc += step;
        }
        if self.finiteness == Finiteness::Required {
            check_step_finite("gradient", k, "u_bar", &self.u_bar[k * nu..(k + 1) * nu])?;
            check_step_finite("gradient", k, "x_bar", &self.x_bar)?;
            check_step_finite("gradient", k, "theta_bar", &self.theta_bar)?;
        }
        Ok(())
    }
}

/// The VJP of [`rollout`]: ū, θ̄ and x̄_0 from ȳ (n × ny) and optionally x̄_n.
pub fn rollout_vjp(
    plant: &mut dyn Plant,
    x0: &[f64],
    u_seq: &[f64],
    theta: &[f64],
    y_bar: &[f64],
    x_final_bar: Option<&[f64]>,
    budget: MemoryBudget,
) -> Result<RolloutGradient> {
    rollout_vjp_with(
        plant,
        x0,
        u_seq,
        theta,
        y_bar,
        x_final_bar,
        budget,
        Finiteness::Permissive,
    )
}

/// [`rollout_vjp`], optionally failing at the first non-finite state or output of its forward
/// pass (with the same message as [`rollout_with`]) or cotangent of its reverse pass.
#[allow(clippy::too_many_arguments)]
pub fn rollout_vjp_with(
    plant: &mut dyn Plant,
    x0: &[f64],
    u_seq: &[f64],
    theta: &[f64],
    y_bar: &[f64],
    x_final_bar: Option<&[f64]>,
    budget: MemoryBudget,
    finiteness: Finiteness,
) -> Result<RolloutGradient> {
    let dims = plant.dims();
    let n = check_primal(dims, x0, u_seq, theta)?;
    check_vector(
        "gradient: y_bar",
        y_bar,
        checked_size("gradient: y_bar", n, dims.ny)?,
    )?;
    let x_bar = match x_final_bar {
        Some(bar) => {
            check_vector("gradient: x_final_bar", bar, dims.nx)?;
            bar.to_vec()
        }
        None => vec![0.0; dims.nx],
    };
    // A static plant's states are empty: storing them all costs nothing.
    let budget = if dims.nx == 0 {
        MemoryBudget::StoreAll
    } else {
        budget
    };
    let mut chain = VjpChain {
        plant,
        dims,
        u_seq,
        theta,
        y_bar,
        y_scratch: vec![0.0; dims.ny],
        x_bar,
        x_bar_prev: vec![0.0; dims.nx],
        u_bar: try_zeros("gradient: u_bar", u_seq.len())?,
        theta_bar: vec![0.0; dims.ntheta],
        theta_bar_step: vec![0.0; dims.ntheta],
        finiteness,
    };
    let stats = reverse_sweep(&mut chain, n, &x0.to_vec(), budget)?;
    Ok(RolloutGradient {
        u_bar: chain.u_bar,
        theta_bar: chain.theta_bar,
        x0_bar: chain.x_bar,
        stats,
    })
}

/// The JVP of [`rollout`]: (ẏ_{0..n-1}, ẋ_n) along (ẋ_0, u̇, θ̇).
pub fn rollout_jvp(
    plant: &mut dyn Plant,
    x0: &[f64],
    u_seq: &[f64],
    theta: &[f64],
    x0_dot: &[f64],
    u_dot: &[f64],
    theta_dot: &[f64],
) -> Result<Trajectory> {
    let dims = plant.dims();
    let n = check_primal(dims, x0, u_seq, theta)?;
    check_len("jvp: x0_dot", x0_dot, dims.nx)?;
    check_len("jvp: u_dot", u_dot, n * dims.nu)?;
    check_len("jvp: theta_dot", theta_dot, dims.ntheta)?;
    let Dims { nx, nu, ny, .. } = dims;
    let mut x = x0.to_vec();
    let mut x_next = vec![0.0; nx];
    let mut x_dot = x0_dot.to_vec();
    let mut x_next_dot = vec![0.0; nx];
    let mut y_scratch = vec![0.0; ny];
    let mut y_dot = try_zeros("jvp: y_dot", checked_size("jvp: y_dot", n, ny)?)?;
    for k in 0..n {
        let u = &u_seq[k * nu..(k + 1) * nu];
        plant.step_jvp(
            &x,
            u,
            theta,
            &x_dot,
            &u_dot[k * nu..(k + 1) * nu],
            theta_dot,
            &mut x_next_dot,
            &mut y_dot[k * ny..(k + 1) * ny],
        )?;
        if k + 1 < n {
            plant.step(&x, u, theta, &mut x_next, &mut y_scratch)?;
            std::mem::swap(&mut x, &mut x_next);
        }
        std::mem::swap(&mut x_dot, &mut x_next_dot);
    }
    Ok(Trajectory {
        y: y_dot,
        x_final: x_dot,
    })
}
