//! The elliptical foil (REFERENCE_SCHEME.md §4): body-frame markers uniform in x, rigid placement
//! X_l = R(ψ)X⁰_l + X_c, and rigid velocities U_l = Ẋ_c + ψ̇ ẑ × (X_l − X_c), with their adjoint.
//! ΔS_l is the polygon's edge length in the body frame: a rotation preserves it exactly, so it is
//! a constant of the motion (and has no derivative), where recomputing it from rotated positions
//! would only add round-off.

use super::immersed::{Markers, MarkersBar};
use super::real::Real;

/// The foil in its own frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Ellipse {
    pub semi_major: f64,
    pub semi_minor: f64,
    /// X⁰_l, Y⁰_l (m).
    pub x0: Vec<f64>,
    pub y0: Vec<f64>,
    /// ΔS_l (m).
    pub ds: Vec<f64>,
}

impl Ellipse {
    /// jax_ib's demo layout: n_up = (N + 2)/2 markers over the top from −a to +a (both ends),
    /// the remaining N − n_up back along the bottom (both ends excluded); `jnp.linspace` in f64.
    pub fn new(semi_major: f64, semi_minor: f64, markers: usize) -> Ellipse {
        let a = semi_major;
        let b = semi_minor;
        let n_up = (markers + 2) / 2;
        let s = |k: usize| k as f64 / (n_up - 1) as f64;
        let profile = |x: f64| (b / a) * (a * a - x * x).max(0.0).sqrt();
        let mut x0 = Vec::with_capacity(markers);
        let mut y0 = Vec::with_capacity(markers);
        for k in 0..n_up {
            // linspace(−a, a): start·(1 − s) + stop·s, with the last point exactly `stop`.
            let x = if k == n_up - 1 {
                a
            } else {
                -a * (1.0 - s(k)) + a * s(k)
            };
            x0.push(x);
            y0.push(profile(x));
        }
        for k in 1..=(markers - n_up) {
            let x = a * (1.0 - s(k)) - a * s(k);
            x0.push(x);
            y0.push(-profile(x));
        }
        let n = x0.len();
        let ds = (0..n)
            .map(|l| {
                let m = (l + 1) % n;
                ((x0[m] - x0[l]).powi(2) + (y0[m] - y0[l]).powi(2)).sqrt()
            })
            .collect();
        Ellipse {
            semi_major,
            semi_minor,
            x0,
            y0,
            ds,
        }
    }

    pub fn len(&self) -> usize {
        self.x0.len()
    }

    pub fn is_empty(&self) -> bool {
        self.x0.is_empty()
    }
}

/// The rigid pose and its rates at one instant.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Pose<T> {
    /// Pitch ψ (rad, counter-clockwise) and its rate ψ̇ (rad/s).
    pub pitch: T,
    pub pitch_rate: T,
    /// Heave velocity ḣ = ẏ_c (m/s); there is no prescribed x motion (station keeping).
    pub heave_rate: T,
    /// Centre X_c (m).
    pub centre_x: T,
    pub centre_y: T,
}

/// Writes the world-frame markers of `body` at `pose` into `markers`.
pub fn place_markers<T: Real>(body: &Ellipse, pose: &Pose<T>, markers: &mut Markers<T>) {
    let (s, c) = (pose.pitch.sin(), pose.pitch.cos());
    for l in 0..body.len() {
        let (x0, y0) = (body.x0[l], body.y0[l]);
        // Body-fixed arm R(ψ)X⁰.
        let rx = c * x0 - s * y0;
        let ry = s * x0 + c * y0;
        markers.x[l] = rx + pose.centre_x;
        markers.y[l] = ry + pose.centre_y;
        markers.velocity_x[l] = -(pose.pitch_rate * ry);
        markers.velocity_y[l] = pose.heave_rate + pose.pitch_rate * rx;
        markers.ds[l] = body.ds[l];
    }
}

/// The adjoint of [`place_markers`]: the pose cotangent from the markers' cotangents.
pub fn place_markers_vjp(body: &Ellipse, pose: &Pose<f64>, bar: &MarkersBar) -> Pose<f64> {
    let (s, c) = pose.pitch.sin_cos();
    let mut out = Pose::default();
    for l in 0..body.len() {
        let (x0, y0) = (body.x0[l], body.y0[l]);
        let rx = c * x0 - s * y0;
        let ry = s * x0 + c * y0;
        let (xb, yb, uxb, uyb) = (bar.x[l], bar.y[l], bar.velocity_x[l], bar.velocity_y[l]);
        out.centre_x += xb;
        out.centre_y += yb;
        out.heave_rate += uyb;
        out.pitch_rate += -uxb * ry + uyb * rx;
        // ∂rx/∂ψ = −ry, ∂ry/∂ψ = rx.
        out.pitch += -xb * ry + yb * rx - uxb * pose.pitch_rate * rx - uyb * pose.pitch_rate * ry;
    }
    out
}
