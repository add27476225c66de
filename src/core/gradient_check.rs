//! Checking a plant's reverse-mode rule against its own forward map, for any [`Plant`] (the first
//! thing a user who hand-writes a VJP needs). With random cotangents (ȳ, x̄_n) fixed, the scalar
//!
//!     L(x_0, u, θ) = ⟨ȳ, y(x_0, u, θ)⟩ + ⟨x̄_n, x_n(x_0, u, θ)⟩
//!
//! has gradient (x̄_0, ū, θ̄) = the rollout VJP. For each argument a ∈ {u, θ, x_0} and random
//! directions d, the VJP's ⟨ā, d⟩ is compared with
//! - central differences of L along d, Richardson-extrapolated, (4 D(h/2) − D(h)) / 3 with
//!   D(h) = (L(a + h d) − L(a − h d)) / 2h: error O(h⁴) instead of O(h²), so a step large enough
//!   to keep round-off far below 1e-7 still resolves a correct VJP to ~1e-9;
//! - where the plant has a JVP, ⟨ȳ, ẏ⟩ + ⟨x̄_n, ẋ_n⟩ along d (the dot-product identity: equal to
//!   round-off when the two rules are each other's transpose).
//!
//! The reported error of a comparison is |a − b| / max(|a|, |b|, noise), where `noise` bounds the
//! round-off of the difference quotient (a few ulps of the summed |terms| of L, divided by h): a
//! direction along which L truly does not change then reports 0, not round-off over round-off.

use crate::core::checkpoint::MemoryBudget;
use crate::core::plant::{Dims, Plant};
use crate::core::rollout::{rollout, rollout_jvp, rollout_vjp, steps_of};
use crate::error::{check_vector, Error, Result};

/// How the check probes the plant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GradientCheckOptions {
    /// Random directions per argument; the worst is reported.
    pub directions: usize,
    /// h, relative to each entry's magnitude (1 for entries that are 0).
    pub relative_step: f64,
    /// Seeds the random cotangents and directions (the same seed gives the same check).
    pub seed: u64,
}

impl Default for GradientCheckOptions {
    fn default() -> Self {
        GradientCheckOptions {
            directions: 3,
            relative_step: 1e-4,
            seed: 1,
        }
    }
}

/// The worst relative errors for one argument (0 when the argument is empty).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArgumentCheck {
    /// VJP against central differences of the rollout.
    pub vjp_vs_differences: f64,
    /// VJP against JVP (dot-product identity); `None` when the plant has no JVP.
    pub vjp_vs_jvp: Option<f64>,
}

/// The result of [`check_gradient`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GradientCheck {
    pub u: ArgumentCheck,
    pub theta: ArgumentCheck,
    pub x0: ArgumentCheck,
    /// Whether the plant's JVP took part.
    pub has_jvp: bool,
    pub directions: usize,
}

impl GradientCheck {
    /// The largest of all reported errors.
    pub fn worst(&self) -> f64 {
        [self.u, self.theta, self.x0]
            .iter()
            .flat_map(|a| [Some(a.vjp_vs_differences), a.vjp_vs_jvp])
            .flatten()
            .fold(0.0, f64::max)
    }
}

/// SplitMix64 (Steele, Lea & Flood 2014): small, deterministic, good enough for test directions.
struct SplitMix64(u64);

impl SplitMix64 {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in [-1, 1).
    fn symmetric(&mut self) -> f64 {
        2.0 * ((self.next_u64() >> 11) as f64 / (1u64 << 53) as f64) - 1.0
    }
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

fn abs_dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x * y).abs()).sum()
}

fn relative_error(a: f64, b: f64, floor: f64) -> Result<f64> {
    if !a.is_finite() || !b.is_finite() {
        return Err(Error::NonFinite(format!(
            "gradient check: compared values {a} and {b} are not finite"
        )));
    }
    let scale = a.abs().max(b.abs()).max(floor);
    Ok(if scale == 0.0 {
        0.0
    } else {
        (a - b).abs() / scale
    })
}

#[derive(Clone, Copy, PartialEq)]
enum Argument {
    U,
    Theta,
    X0,
}

struct Probe<'a> {
    plant: &'a mut dyn Plant,
    x0: &'a [f64],
    u_seq: &'a [f64],
    theta: &'a [f64],
    y_bar: Vec<f64>,
    x_final_bar: Vec<f64>,
}

impl Probe<'_> {
    fn base(&self, which: Argument) -> &[f64] {
        match which {
            Argument::U => self.u_seq,
            Argument::Theta => self.theta,
            Argument::X0 => self.x0,
        }
    }

    /// L and the sum of |terms| of L at `base(which) + t d`.
    fn loss(&mut self, which: Argument, t: f64, d: &[f64]) -> Result<(f64, f64)> {
        let moved: Vec<f64> = self
            .base(which)
            .iter()
            .zip(d)
            .map(|(a, d)| a + t * d)
            .collect();
        let (x0, u, theta) = match which {
            Argument::U => (self.x0, &moved[..], self.theta),
            Argument::Theta => (self.x0, self.u_seq, &moved[..]),
            Argument::X0 => (&moved[..], self.u_seq, self.theta),
        };
        let trajectory = rollout(self.plant, x0, u, theta)?;
        let value = dot(&self.y_bar, &trajectory.y) + dot(&self.x_final_bar, &trajectory.x_final);
        let magnitude =
            abs_dot(&self.y_bar, &trajectory.y) + abs_dot(&self.x_final_bar, &trajectory.x_final);
        Ok((value, magnitude))
    }

    /// The Richardson-extrapolated central difference of L along d, and its round-off bound.
    fn central_difference(&mut self, which: Argument, h: f64, d: &[f64]) -> Result<(f64, f64)> {
        let (plus, m1) = self.loss(which, h, d)?;
        let (minus, m2) = self.loss(which, -h, d)?;
        let (plus_half, m3) = self.loss(which, 0.5 * h, d)?;
        let (minus_half, m4) = self.loss(which, -0.5 * h, d)?;
        let coarse = (plus - minus) / (2.0 * h);
        let fine = (plus_half - minus_half) / h;
        // Each L carries ~ulp·magnitude of round-off; the extrapolation multiplies it by ~(4·2 + 1)/3
        // over h, and the margin of 64 keeps ordinary round-off well inside the floor.
        let noise = 64.0 * f64::EPSILON * m1.max(m2).max(m3).max(m4) / h;
        Ok(((4.0 * fine - coarse) / 3.0, noise))
    }

    /// ⟨ȳ, ẏ⟩ + ⟨x̄_n, ẋ_n⟩ along d in `which`; `None` when the plant has no JVP.
    fn jvp(&mut self, which: Argument, d: &[f64]) -> Result<Option<f64>> {
        let zeros = |n: usize| vec![0.0; n];
        let (x0_dot, u_dot, theta_dot) = match which {
            Argument::U => (zeros(self.x0.len()), d.to_vec(), zeros(self.theta.len())),
            Argument::Theta => (zeros(self.x0.len()), zeros(self.u_seq.len()), d.to_vec()),
            Argument::X0 => (d.to_vec(), zeros(self.u_seq.len()), zeros(self.theta.len())),
        };
        match rollout_jvp(
            self.plant, self.x0, self.u_seq, self.theta, &x0_dot, &u_dot, &theta_dot,
        ) {
            Ok(t) => Ok(Some(
                dot(&self.y_bar, &t.y) + dot(&self.x_final_bar, &t.x_final),
            )),
            Err(Error::Unsupported(_)) => Ok(None),
            Err(e) => Err(e),
        }
    }
}

/// Compares the plant's VJP over an n-step rollout from (x0, u_seq, theta) with central
/// differences of its rollout and, where it has one, with its JVP, in `options.directions` random
/// directions per argument. Correct rules report ≲ 1e-8; a wrong one (a transposed block, a
/// missing term) reports errors of order 1. Fails only when the plant itself fails.
pub fn check_gradient(
    plant: &mut dyn Plant,
    x0: &[f64],
    u_seq: &[f64],
    theta: &[f64],
    options: &GradientCheckOptions,
) -> Result<GradientCheck> {
    let dims = plant.dims();
    let n = steps_of(dims, u_seq)?;
    check_vector("gradient check: x0", x0, dims.nx)?;
    check_vector("gradient check: u_seq", u_seq, n * dims.nu)?;
    check_vector("gradient check: theta", theta, dims.ntheta)?;
    if options.directions == 0 {
        return Err(Error::InvalidArgument(
            "gradient check: directions is 0".into(),
        ));
    }
    if !(options.relative_step > 0.0 && options.relative_step < 1.0) {
        return Err(Error::InvalidArgument(format!(
            "gradient check: relative_step is {}, expected in (0, 1)",
            options.relative_step
        )));
    }
    let Dims { nx, ny, .. } = dims;
    let mut rng = SplitMix64(options.seed);
    let y_bar: Vec<f64> = (0..n * ny).map(|_| rng.symmetric()).collect();
    let x_final_bar: Vec<f64> = (0..nx).map(|_| rng.symmetric()).collect();
    let gradient = rollout_vjp(
        plant,
        x0,
        u_seq,
        theta,
        &y_bar,
        Some(&x_final_bar),
        MemoryBudget::Auto,
    )
    .map_err(|e| e.context("gradient check: VJP"))?;
    let mut probe = Probe {
        plant,
        x0,
        u_seq,
        theta,
        y_bar,
        x_final_bar,
    };
    let mut has_jvp = true;
    let mut check = |which: Argument, bar: &[f64], what: &str| -> Result<ArgumentCheck> {
        let mut result = ArgumentCheck {
            vjp_vs_differences: 0.0,
            vjp_vs_jvp: has_jvp.then_some(0.0),
        };
        if bar.is_empty() {
            return Ok(result);
        }
        for _ in 0..options.directions {
            // Each entry moves on its own scale, so a temperature of 350 K and a concentration
            // of 0.5 are probed alike.
            let d: Vec<f64> = probe
                .base(which)
                .iter()
                .map(|a| rng.symmetric() * if *a == 0.0 { 1.0 } else { a.abs() })
                .collect();
            let adjoint = dot(bar, &d);
            let (difference, noise) = probe
                .central_difference(which, options.relative_step, &d)
                .map_err(|e| e.context(&format!("gradient check: {what} differences")))?;
            let error = relative_error(adjoint, difference, noise)?;
            result.vjp_vs_differences = result.vjp_vs_differences.max(error);
            if has_jvp {
                match probe
                    .jvp(which, &d)
                    .map_err(|e| e.context(&format!("gradient check: {what} JVP")))?
                {
                    Some(tangent) => {
                        let error = relative_error(adjoint, tangent, f64::MIN_POSITIVE)?;
                        result.vjp_vs_jvp = result.vjp_vs_jvp.map(|e| e.max(error));
                    }
                    None => {
                        has_jvp = false;
                        result.vjp_vs_jvp = None;
                    }
                }
            }
        }
        Ok(result)
    };
    let u = check(Argument::U, &gradient.u_bar, "u")?;
    let theta = check(Argument::Theta, &gradient.theta_bar, "theta")?;
    let x0 = check(Argument::X0, &gradient.x0_bar, "x0")?;
    // A JVP found missing on a later argument means the earlier ones had none either.
    let strip = |a: ArgumentCheck| ArgumentCheck {
        vjp_vs_jvp: if has_jvp { a.vjp_vs_jvp } else { None },
        ..a
    };
    Ok(GradientCheck {
        u: strip(u),
        theta: strip(theta),
        x0: strip(x0),
        has_jvp,
        directions: options.directions,
    })
}
