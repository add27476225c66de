//! The excitation term of the MPC objective (issue 12, `"type": "excitation"`): it rewards the
//! information the planned trajectory carries about θ,
//!
//!     F(U) = ε I + Σ_k J_kᵀ R J_k,      J_k = ∂ỹ_k/∂θ along the plan,
//!     term = −w log det F   (`log_det`),   −w λ_min(F)   (`min_eig`),   −w tr F   (`trace`),
//!
//! with ỹ = s ∘ y the objective's scaled outputs, R = diag(output_weights) and the plan rolled out
//! from the current x̂ at the current θ̂. With a prior information matrix F₀ (set at run time by
//! [`crate::control::objective::Objective::set_excitation_prior`], typically the estimator's window
//! information `Estimator::information` at θ̂, in the same scaled units) the term scores
//!
//!     F(U) = F₀ + ε I + Σ_k J_kᵀ R J_k:
//!
//! log det then rewards information in the directions the window lacks (the gradient
//! −w F⁻¹ weighs a direction by the inverse of what F₀ already holds there), where without F₀ it
//! rewards whatever the plan alone informs (with horizon 1 and ny < p, a rank-deficient F whose
//! missing directions only ε fills). F₀ does not depend on the plan, so the gradient below is
//! unchanged in form: G is simply evaluated at the larger F. J_k is the total derivative through the states:
//! S_{k+1} = ∂x_{k+1}/∂θ and J_k come from one plant JVP per parameter per stage along the tangent
//! (ẋ, u̇, θ̇) = (S_k, 0, e_i), S_0 = 0 (x̂ is given). (The estimator's one-step residuals hold
//! each record's x_start fixed, so its information is Σ of the same J_k with S_k = 0; the two agree
//! for parameters of C and D, and the plan's F is the larger one for parameters of A, B, w.)
//!
//! Gradient w.r.t. the plan. With G = ∂term/∂F (−w F⁻¹, −w v vᵀ for the smallest eigenpair,
//! −w I) the cotangent of J_k is J̄_k = 2 R J_k G (scaled back by s). The forward-sensitivity sweep
//! (x_k, u_k, S_k) → (x_{k+1}, S_{k+1}, J_k) is reversed stage by stage from k = N−1:
//! - S̄_k[:, i] = ∂stepᵀ (S̄_{k+1}[:, i], J̄_k[:, i]) w.r.t. x (a `step_vjp`, the JVP being linear in
//!   its tangent);
//! - x̄_k, ū_k get ∂stepᵀ (x̄_{k+1}, 0) (a `step_vjp`) plus, for every i, the second-order part
//!   ∇_(x,u) ⟨(S̄_{k+1}[:, i], J̄_k[:, i]), ∂step·(S_k[:, i], 0, e_i)⟩: the plant's
//!   [`Plant::step_jvp_vjp`] where it has one (exact), otherwise the central difference of
//!   `step_vjp` along the tangent, [step_vjp(z + h t) − step_vjp(z − h t)] / 2h with
//!   h = 6e-6 · max(1, ‖z‖∞) / ‖t‖∞ (by the symmetry of second derivatives this is the same
//!   quantity; its error is O(h²) times the third derivative plus O(ε/h) rounding, ≈ 1e-10
//!   relative for well-scaled smooth plants, exact up to rounding for plants linear in (x, u)).
//!   The linear and beamline plants have the exact rule (the beamline's: forward-over-reverse
//!   through the moments, `beam/second_order.rs`). On the IPF (θ ~ 1e-3 m beside u ~ 3 m⁻², so
//!   h is ~1 % of θ) the fallback's term gradient is ≈ 1e-4 off, the exact rule's ≈ 1e-10, at
//!   ≈ 6× the cost (`examples/beam_timing.rs`, CPU time: 287 µs vs 50 µs for the term and its
//!   gradient, N = 5; one `step_jvp_vjp` 12.6 µs vs the fallback's two VJPs 0.84 µs, which the
//!   plant's record linearisations make cheap).
//!   A plant without `step_jvp` cannot give J_k: the term is then a configuration error that
//!   names the plant.
//!
//! Cost of one evaluation over N stages with p = ntheta: N plant steps and N·p JVPs for the value;
//! the gradient adds N + (N − 1)·p VJPs and N·p second-order calls (each one `step_jvp_vjp`, or
//! two `step_vjp` for the finite-difference fallback). Memory: the N + 1 states and N·p sensitivities
//! are held (no checkpointing).

use nalgebra::DMatrix;

use crate::control::identifiability::sorted_eigen;
use crate::core::plant::{Dims, Plant};
use crate::error::{Error, Result};

/// Which scalar of F the term rewards.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ExcitationVariant {
    /// −log det F (D-optimal design).
    LogDet,
    /// −λ_min(F) (E-optimal design; its gradient assumes a simple smallest eigenvalue).
    MinEig,
    /// −tr F (A-optimal in the information; cheapest, but rewards the best-determined direction).
    Trace,
}

impl ExcitationVariant {
    pub fn from_name(name: &str) -> Result<Self> {
        match name {
            "log_det" => Ok(ExcitationVariant::LogDet),
            "min_eig" => Ok(ExcitationVariant::MinEig),
            "trace" => Ok(ExcitationVariant::Trace),
            other => Err(Error::Config(format!(
                "unknown excitation variant \"{other}\" (known: log_det, min_eig, trace)"
            ))),
        }
    }
}

/// The configuration of one excitation term (the weight lives with the objective's terms).
#[derive(Debug, Clone, PartialEq)]
pub struct ExcitationSpec {
    pub variant: ExcitationVariant,
    /// ε > 0: keeps F positive definite before the plan carries any information.
    pub epsilon: f64,
    /// R = diag(output_weights), ny values ≥ 0, on the scaled outputs.
    pub output_weights: Vec<f64>,
    /// The weight schedule: the term is on only while the estimator's information has its
    /// smallest eigenvalue below this (in the estimator's units: residual² per unit θ²); None =
    /// always on. Applied by [`crate::control::objective::Objective::schedule_excitation`].
    pub active_below_min_eig: Option<f64>,
    /// Whether the schedule has the term on now (always true without a schedule).
    pub active: bool,
    /// F₀, the information the estimator already holds (ntheta × ntheta, symmetric positive
    /// semidefinite, in the units of Σ JᵀRJ), added inside F; None = no prior. Run-time state
    /// (not in the JSON): set by [`crate::control::objective::Objective::set_excitation_prior`].
    pub prior: Option<DMatrix<f64>>,
}

/// How the second-order part is computed (learned from the plant on first use).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SecondOrder {
    /// The plant's `step_jvp_vjp`.
    Exact,
    /// Central differences of `step_vjp` along the tangent.
    FiniteDifferences,
}

/// The term's value and gradient at one plan.
#[derive(Debug, Clone, PartialEq)]
pub struct ExcitationEvaluation {
    /// w × the variant's scalar (the term as it enters J).
    pub loss: f64,
    /// F(U) (ntheta × ntheta).
    pub information: DMatrix<f64>,
    /// ∂loss/∂U (N × nu), empty when no gradient was asked for.
    pub u_bar: Vec<f64>,
    /// Plant calls made: steps, JVPs, VJPs, second-order calls (`step_jvp_vjp`).
    pub calls: PlantCalls,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PlantCalls {
    pub steps: usize,
    pub jvps: usize,
    pub vjps: usize,
    pub second_order: usize,
}

/// Everything the term needs from the MPC at one plan.
pub struct ExcitationInput<'a> {
    pub x0: &'a [f64],
    pub plan: &'a [f64],
    pub theta: &'a [f64],
    /// The objective's per-output scale s (ny values).
    pub output_scale: &'a [f64],
    pub weight: f64,
}

fn no_jvp(kind: &str) -> Error {
    Error::Config(format!(
        "objective excitation term: the {kind} plant has no forward-mode rule (step_jvp), which \
         the term needs for ∂y/∂θ along the plan"
    ))
}

/// Evaluates the term (and its plan gradient when `gradient` is true). `second_order` caches the
/// plant's capability between calls (None = not yet known).
pub fn evaluate_excitation(
    plant: &mut dyn Plant,
    spec: &ExcitationSpec,
    input: &ExcitationInput,
    gradient: bool,
    second_order: &mut Option<SecondOrder>,
) -> Result<ExcitationEvaluation> {
    let Dims { nx, nu, ny, ntheta } = plant.dims();
    let p = ntheta;
    if p == 0 {
        return Err(Error::Config(format!(
            "objective excitation term: the {} plant has no unknown parameters (ntheta = 0)",
            plant.kind()
        )));
    }
    let n = input.plan.len() / nu;
    let mut calls = PlantCalls::default();
    // Forward: states x_0..x_N, sensitivities S_k[i] (nx each) and J_k (ny × p, scaled outputs).
    let mut states = vec![input.x0.to_vec()];
    let mut sens: Vec<Vec<Vec<f64>>> = vec![vec![vec![0.0; nx]; p]];
    let mut jac: Vec<DMatrix<f64>> = Vec::with_capacity(n);
    let (mut x_next, mut y) = (vec![0.0; nx], vec![0.0; ny]);
    let (zeros_u, mut theta_dot, mut y_dot) = (vec![0.0; nu], vec![0.0; p], vec![0.0; ny]);
    for k in 0..n {
        let u_k = &input.plan[k * nu..(k + 1) * nu];
        plant
            .step(&states[k], u_k, input.theta, &mut x_next, &mut y)
            .map_err(|e| e.context(&format!("excitation term, stage {k}")))?;
        calls.steps += 1;
        let mut s_next = Vec::with_capacity(p);
        let mut j_k = DMatrix::<f64>::zeros(ny, p);
        for i in 0..p {
            theta_dot.fill(0.0);
            theta_dot[i] = 1.0;
            let mut s = vec![0.0; nx];
            match plant.step_jvp(
                &states[k],
                u_k,
                input.theta,
                &sens[k][i],
                &zeros_u,
                &theta_dot,
                &mut s,
                &mut y_dot,
            ) {
                Err(Error::Unsupported(_)) => return Err(no_jvp(plant.kind())),
                other => other.map_err(|e| e.context(&format!("excitation term, stage {k}")))?,
            }
            calls.jvps += 1;
            for o in 0..ny {
                j_k[(o, i)] = input.output_scale[o] * y_dot[o];
            }
            s_next.push(s);
        }
        states.push(x_next.clone());
        sens.push(s_next);
        jac.push(j_k);
    }
    let r = &spec.output_weights;
    let mut information = DMatrix::<f64>::identity(p, p) * spec.epsilon;
    if let Some(prior) = &spec.prior {
        if prior.shape() != (p, p) {
            return Err(Error::LengthMismatch(format!(
                "excitation term: the prior information is {}×{}, the {} plant has ntheta = {p}",
                prior.nrows(),
                prior.ncols(),
                plant.kind()
            )));
        }
        information += prior;
    }
    for j_k in &jac {
        let rj = DMatrix::from_fn(ny, p, |o, i| r[o] * j_k[(o, i)]);
        information += j_k.transpose() * rj;
    }
    let w = input.weight;
    // The variant's scalar and G = ∂loss/∂F.
    let (value, g) = match spec.variant {
        ExcitationVariant::LogDet => {
            let chol = information.clone().cholesky().ok_or_else(|| {
                Error::Numerical(
                    "excitation term: F₀ + ε I + Σ JᵀRJ is not positive definite".into(),
                )
            })?;
            let log_det: f64 = 2.0 * chol.l().diagonal().iter().map(|d| d.ln()).sum::<f64>();
            (-log_det, chol.inverse() * -w)
        }
        ExcitationVariant::MinEig => {
            let (values, vectors) = sorted_eigen(&information);
            let v = vectors.column(0).into_owned();
            (-values[0], &v * v.transpose() * -w)
        }
        ExcitationVariant::Trace => (-information.trace(), DMatrix::identity(p, p) * -w),
    };
    let loss = w * value;
    if !loss.is_finite() {
        return Err(Error::Numerical(format!(
            "excitation term: the loss is {loss} (the plan's sensitivities overflowed)"
        )));
    }
    if !gradient {
        return Ok(ExcitationEvaluation {
            loss,
            information,
            u_bar: Vec::new(),
            calls,
        });
    }

    // Reverse of the sensitivity sweep.
    let mut u_bar = vec![0.0; n * nu];
    let mut x_bar_next = vec![0.0; nx];
    let mut s_bar_next: Vec<Vec<f64>> = vec![vec![0.0; nx]; p];
    let (mut xb, mut ub, mut tb) = (vec![0.0; nx], vec![0.0; nu], vec![0.0; p]);
    let zeros_y = vec![0.0; ny];
    let mut y_dot_bar = vec![0.0; ny];
    for k in (0..n).rev() {
        let u_k = &input.plan[k * nu..(k + 1) * nu];
        let x_k = &states[k];
        let mut x_bar = vec![0.0; nx];
        let ub_k = &mut u_bar[k * nu..(k + 1) * nu];
        plant.step_vjp(
            x_k,
            u_k,
            input.theta,
            &x_bar_next,
            &zeros_y,
            &mut xb,
            &mut ub,
            &mut tb,
        )?;
        calls.vjps += 1;
        add(&mut x_bar, &xb);
        add(ub_k, &ub);
        // J̄_k = 2 R J_k G, back in the unscaled outputs the plant speaks.
        let jbar = &jac[k] * &g * 2.0;
        let mut s_bar = Vec::with_capacity(p);
        for i in 0..p {
            for o in 0..ny {
                y_dot_bar[o] = r[o] * jbar[(o, i)] * input.output_scale[o];
            }
            theta_dot.fill(0.0);
            theta_dot[i] = 1.0;
            let tangent = Tangent {
                x_dot: &sens[k][i],
                u_dot: &zeros_u,
                theta_dot: &theta_dot,
            };
            let cotangent = (&s_bar_next[i][..], &y_dot_bar[..]);
            second_order_part(
                plant,
                second_order,
                (x_k, u_k, input.theta),
                &tangent,
                cotangent,
                (&mut xb, &mut ub, &mut tb),
                &mut calls,
            )?;
            add(&mut x_bar, &xb);
            add(ub_k, &ub);
            if k > 0 {
                plant.step_vjp(
                    x_k,
                    u_k,
                    input.theta,
                    cotangent.0,
                    cotangent.1,
                    &mut xb,
                    &mut ub,
                    &mut tb,
                )?;
                calls.vjps += 1;
                s_bar.push(xb.clone());
            }
        }
        x_bar_next = x_bar;
        if k > 0 {
            s_bar_next = s_bar;
        }
    }
    Ok(ExcitationEvaluation {
        loss,
        information,
        u_bar,
        calls,
    })
}

fn add(acc: &mut [f64], v: &[f64]) {
    for (a, b) in acc.iter_mut().zip(v) {
        *a += b;
    }
}

struct Tangent<'a> {
    x_dot: &'a [f64],
    u_dot: &'a [f64],
    theta_dot: &'a [f64],
}

/// ∇_(x,u,θ) ⟨c, ∂step·t⟩ at z = (x, u, θ): exact by `step_jvp_vjp`, or by central differences
/// of `step_vjp` along t where the plant has no second-order rule.
#[allow(clippy::type_complexity)]
fn second_order_part(
    plant: &mut dyn Plant,
    mode: &mut Option<SecondOrder>,
    (x, u, theta): (&[f64], &[f64], &[f64]),
    t: &Tangent,
    (c_x, c_y): (&[f64], &[f64]),
    (x_bar, u_bar, theta_bar): (&mut [f64], &mut [f64], &mut [f64]),
    calls: &mut PlantCalls,
) -> Result<()> {
    if *mode != Some(SecondOrder::FiniteDifferences) {
        match plant.step_jvp_vjp(
            x,
            u,
            theta,
            t.x_dot,
            t.u_dot,
            t.theta_dot,
            c_x,
            c_y,
            x_bar,
            u_bar,
            theta_bar,
        ) {
            Ok(()) => {
                *mode = Some(SecondOrder::Exact);
                calls.second_order += 1;
                return Ok(());
            }
            Err(Error::Unsupported(_)) => *mode = Some(SecondOrder::FiniteDifferences),
            Err(e) => return Err(e),
        }
    }
    let norm = |v: &[f64]| v.iter().fold(0.0f64, |m, a| m.max(a.abs()));
    let t_norm = norm(t.x_dot).max(norm(t.u_dot)).max(norm(t.theta_dot));
    if t_norm == 0.0 {
        x_bar.fill(0.0);
        u_bar.fill(0.0);
        theta_bar.fill(0.0);
        return Ok(());
    }
    let scale = 1.0f64.max(norm(x)).max(norm(u)).max(norm(theta));
    let h = 6e-6 * scale / t_norm;
    let shifted = |base: &[f64], dir: &[f64], sign: f64| -> Vec<f64> {
        base.iter()
            .zip(dir)
            .map(|(b, d)| b + sign * h * d)
            .collect()
    };
    let (nx, nu, p) = (x.len(), u.len(), theta.len());
    let mut plus = (vec![0.0; nx], vec![0.0; nu], vec![0.0; p]);
    plant.step_vjp(
        &shifted(x, t.x_dot, 1.0),
        &shifted(u, t.u_dot, 1.0),
        &shifted(theta, t.theta_dot, 1.0),
        c_x,
        c_y,
        &mut plus.0,
        &mut plus.1,
        &mut plus.2,
    )?;
    plant.step_vjp(
        &shifted(x, t.x_dot, -1.0),
        &shifted(u, t.u_dot, -1.0),
        &shifted(theta, t.theta_dot, -1.0),
        c_x,
        c_y,
        x_bar,
        u_bar,
        theta_bar,
    )?;
    calls.vjps += 2;
    for (out, pl) in [
        (&mut *x_bar, &plus.0),
        (&mut *u_bar, &plus.1),
        (&mut *theta_bar, &plus.2),
    ] {
        for (o, a) in out.iter_mut().zip(pl) {
            *o = (a - *o) / (2.0 * h);
        }
    }
    Ok(())
}
