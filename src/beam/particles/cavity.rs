//! A particle beam through an active cavity, as Cheetah 0.8.4's `Cavity.track` on a
//! `ParticleBeam` (CONVENTIONS §"Cavity"): per particle x (entering) and y (leaving),
//!
//!     y    = R x                                   (R at the entrance energy)
//!     y[5] = x5 s + o (cos(φ − x4 t) − cos φ)     (replaces (R x)[5]; p for the new reference)
//!     y[4] = (R x)[4] + T566 x5² + T556 x4 x5 + T555 x4²
//!
//! with s = E β0/(E1 β1), o = V β0/(E1 β1), t = β0 k the coefficients of
//! [`crate::beam::cavity::TrackCoefficients`] (their gradients in the five inputs E, length,
//! voltage, phase, frequency come with them). The reference energy E1 = E + ΔE is the tracker's
//! business ([`super::tracker`]).
//!
//! Reverse rule, ȳ the cotangent of the leaving particle (ȳ' = ȳ with ȳ5 = 0, since R's row 5 is
//! overwritten):
//!
//!     x̄ = Rᵀ ȳ' + ȳ5 (s e5 + o t sin(φ − x4 t) e4) + ȳ4 ((2 T566 x5 + T556 x4) e5 + (T556 x5 + 2 T555 x4) e4)
//!     R̄ = Σₙ ȳ'ₙ xₙᵀ,  c̄ = Σₙ ∂y/∂c ȳ for each coefficient c, then input̄ = Σ_c c̄ ∂c/∂input.
//!
//! Chunked as [`super::linear`]: per-chunk sums added in chunk order, bit-identical for any thread
//! count.

use rayon::prelude::*;

use super::linear::apply;
use super::{Particle, CHUNK};
use crate::beam::cavity::TrackCoefficients;
use crate::beam::Map7;

/// The coefficients' plain values, in the order of [`Coefficients::jets`].
const COUNT: usize = 7;

/// Plain values of the seven coefficients a particle sees.
#[derive(Debug, Clone, Copy)]
struct Coefficients {
    t566: f64,
    t556: f64,
    t555: f64,
    p_scale: f64,
    p_offset: f64,
    tau_phase: f64,
    phi: f64,
}

impl Coefficients {
    fn of(c: &TrackCoefficients<5>) -> Coefficients {
        Coefficients {
            t566: c.t566.v,
            t556: c.t556.v,
            t555: c.t555.v,
            p_scale: c.p_scale.v,
            p_offset: c.p_offset.v,
            tau_phase: c.tau_phase.v,
            phi: c.phi.v,
        }
    }

    /// The gradients in (E, length, voltage, phase, frequency), same order as the cotangent array.
    fn jets(c: &TrackCoefficients<5>) -> [[f64; 5]; COUNT] {
        [
            c.t566.g,
            c.t556.g,
            c.t555.g,
            c.p_scale.g,
            c.p_offset.g,
            c.tau_phase.g,
            c.phi.g,
        ]
    }

    /// y for one particle.
    #[inline]
    fn track(&self, r: &Map7, x: &Particle) -> Particle {
        let mut y = apply(r, x);
        let (tau, p) = (x[4], x[5]);
        y[5] = p * self.p_scale
            + self.p_offset * ((self.phi - tau * self.tau_phase).cos() - self.phi.cos());
        y[4] += self.t566 * p * p + self.t556 * tau * p + self.t555 * tau * tau;
        y
    }
}

/// Cheetah's `Cavity.track` on every particle, in place.
pub fn track_cavity(r: &Map7, c: &TrackCoefficients<5>, particles: &mut [Particle]) {
    let k = Coefficients::of(c);
    particles.par_chunks_mut(CHUNK).for_each(|chunk| {
        for x in chunk {
            *x = k.track(r, x);
        }
    });
}

/// Reverse rule of [`track_cavity`]: given the particles *entering* and the cotangents of the
/// leaving ones, overwrites `bar` with the entering cotangents and returns (R̄, the cotangent of
/// the five coefficient inputs (E, length, voltage, phase, frequency) through the coefficients
/// alone: R̄'s share and the outgoing energy's are the caller's).
pub fn track_cavity_vjp(
    r: &Map7,
    c: &TrackCoefficients<5>,
    entering: &[Particle],
    bar: &mut [Particle],
) -> (Map7, [f64; 5]) {
    assert_eq!(entering.len(), bar.len());
    let k = Coefficients::of(c);
    let partial: Vec<([[f64; 7]; 7], [f64; COUNT])> = entering
        .par_chunks(CHUNK)
        .zip(bar.par_chunks_mut(CHUNK))
        .map(|(xs, bars)| {
            let mut r_bar = [[0.0f64; 7]; 7];
            let mut c_bar = [0.0f64; COUNT];
            for (x, b) in xs.iter().zip(bars.iter_mut()) {
                let (tau, p) = (x[4], x[5]);
                let (y4_bar, y5_bar) = (b[4], b[5]);
                // The linear part with row 5 overwritten.
                let mut lin = *b;
                lin[5] = 0.0;
                for (i, row) in r_bar.iter_mut().enumerate() {
                    let bi = lin[i];
                    for (j, v) in row.iter_mut().enumerate() {
                        *v += bi * x[j];
                    }
                }
                let mut back = [0.0; 7];
                for (j, bj) in back.iter_mut().enumerate() {
                    let mut s = 0.0;
                    for (i, bi) in lin.iter().enumerate() {
                        s += r[(i, j)] * bi;
                    }
                    *bj = s;
                }
                let angle = k.phi - tau * k.tau_phase;
                let (sin_a, cos_a) = angle.sin_cos();
                // y5 = p s + o (cos(φ − τ t) − cos φ)
                back[5] += y5_bar * k.p_scale;
                back[4] += y5_bar * k.p_offset * k.tau_phase * sin_a;
                c_bar[3] += y5_bar * p;
                c_bar[4] += y5_bar * (cos_a - k.phi.cos());
                c_bar[5] += y5_bar * k.p_offset * sin_a * tau;
                c_bar[6] += y5_bar * k.p_offset * (k.phi.sin() - sin_a);
                // y4 += T566 p² + T556 τ p + T555 τ²
                back[5] += y4_bar * (2.0 * k.t566 * p + k.t556 * tau);
                back[4] += y4_bar * (k.t556 * p + 2.0 * k.t555 * tau);
                c_bar[0] += y4_bar * p * p;
                c_bar[1] += y4_bar * tau * p;
                c_bar[2] += y4_bar * tau * tau;
                *b = back;
            }
            (r_bar, c_bar)
        })
        .collect();
    let mut r_bar = Map7::zeros();
    let mut c_bar = [0.0; COUNT];
    for (rb, cb) in &partial {
        r_bar += Map7::from_fn(|i, j| rb[i][j]);
        for (a, b) in c_bar.iter_mut().zip(cb) {
            *a += b;
        }
    }
    let mut input_bar = [0.0; 5];
    for (cb, g) in c_bar.iter().zip(Coefficients::jets(c)) {
        for (slot, gi) in input_bar.iter_mut().zip(g) {
            *slot += cb * gi;
        }
    }
    (r_bar, input_bar)
}

/// Forward rule of [`track_cavity`]: ẏ from the entering particles' tangents `dot` (overwritten),
/// Ṙ (keys and energy, the caller's sum) and the five coefficient inputs' tangents
/// (Ė, length, voltage, phase, frequency).
pub fn track_cavity_jvp(
    r: &Map7,
    r_dot: &Map7,
    c: &TrackCoefficients<5>,
    input_dot: &[f64; 5],
    entering: &[Particle],
    dot: &mut [Particle],
) {
    assert_eq!(entering.len(), dot.len());
    let k = Coefficients::of(c);
    let jets = Coefficients::jets(c);
    let along = |g: &[f64; 5]| g.iter().zip(input_dot).map(|(a, b)| a * b).sum::<f64>();
    let cd: [f64; COUNT] = std::array::from_fn(|i| along(&jets[i]));
    dot.par_chunks_mut(CHUNK)
        .zip(entering.par_chunks(CHUNK))
        .for_each(|(dots, xs)| {
            for (d, x) in dots.iter_mut().zip(xs) {
                let (tau, p) = (x[4], x[5]);
                let (tau_dot, p_dot) = (d[4], d[5]);
                let a = apply(r, d);
                let b = apply(r_dot, x);
                let mut y: Particle = std::array::from_fn(|i| a[i] + b[i]);
                let angle = k.phi - tau * k.tau_phase;
                let (sin_a, cos_a) = angle.sin_cos();
                let angle_dot = cd[6] - tau_dot * k.tau_phase - tau * cd[5];
                y[5] = p_dot * k.p_scale
                    + p * cd[3]
                    + cd[4] * (cos_a - k.phi.cos())
                    + k.p_offset * (-sin_a * angle_dot + k.phi.sin() * cd[6]);
                y[4] += cd[0] * p * p
                    + 2.0 * k.t566 * p * p_dot
                    + cd[1] * tau * p
                    + k.t556 * (tau_dot * p + tau * p_dot)
                    + cd[2] * tau * tau
                    + 2.0 * k.t555 * tau * tau_dot;
                *d = y;
            }
        });
}
