//! Cheetah 0.8.4's `Dipole._track_drift_kick_drift` (Bmad-X, `cheetah/accelerator/dipole.py`)
//! on one particle in Bmad coordinates, generic over [`Scalar`] so its derivatives are the same
//! function on dual numbers ([`super::drift_kick_drift`]):
//!
//! 1. tilt into the bend frame (Bmad-X's `offset_particle_set` without offsets);
//! 2. the entrance's linear edge kick (`_bmadx_fringe_linear`): px += x g tan e,
//!    py += y · (−g tan(e − 2 fint h g (1 + sin² e)/cos e)), g = angle/length, h = gap/2;
//! 3. the exact sector-bend body (`_bmadx_body`): the particle's circle of radius (1 + pz)/g
//!    in the bend's plane, intersected with the exit face;
//! 4. the exit's edge kick (e2, fint_exit, the same gap: diffmpc's dipole has one `gap`, Cheetah's
//!    `gap_exit` defaults to it), and the tilt undone.
//!
//! Cheetah's `fringe_at` is taken at its default, `"both"`. The body has no k1 term in Cheetah
//! 0.8.4, so a dipole with k1 ≠ 0 is refused ([`super::drift_kick_drift::check_drift_kick_drift`]).
//! An rbend's faces are e + angle/2, as its linear map.
//!
//! The body's one branch, on |angle + φ₁| < π/2, picks one of two algebraically equal forms of
//! the exit x (the second avoids a cancellation past π/2), as Cheetah does: the same function on
//! either side, so the derivative is continuous across it.

use std::f64::consts::FRAC_PI_2;

use super::drift_kick_drift::Params;
use super::scalar::Scalar;

/// (√(a² + b) − a)/b, 1/(2a) at b = 0 (Cheetah's `sqrta2minusbdiva`).
fn sqrt_a2_minus_b_div_a<S: Scalar>(a: S, b: S) -> S {
    if b.value() == 0.0 {
        S::constant(1.0) / a.scale(2.0)
    } else {
        ((a * a + b).sqrt() - a) / b
    }
}

/// The linear edge kick of a face with pole angle `e`, fringe integral `fint` and half gap
/// `h_gap`: (px, py) after it.
fn edge<S: Scalar>(g: S, e: S, fint: S, h_gap: S, [x, px, y, py]: [S; 4]) -> (S, S) {
    let c = S::constant;
    let (sin_e, cos_e) = e.sin_cos();
    let tan = |a: S| {
        let (s, c) = a.sin_cos();
        s / c
    };
    let hx = g * (sin_e / cos_e);
    let hy = -(g * tan(e - (fint * h_gap * g * (c(1.0) + sin_e * sin_e)).scale(2.0) / cos_e));
    (px + x * hx, py + y * hy)
}

/// Bmad-X's `_bmadx_body`: (x, px, y, py, z) at the exit of the bend body (pz is unchanged).
fn body<S: Scalar>(p: &Params<S>, [x, px, y, py, z]: [S; 5], pz: S, p0c: f64, mc2: f64) -> [S; 5] {
    let c = S::constant;
    let one_pz = c(1.0) + pz;
    let px_norm = (one_pz * one_pz - py * py).sqrt();
    let phi1 = (px / px_norm).asin();
    let (angle, length) = (p.angle, p.length);
    let g = angle / length;
    let gp = g / px_norm;
    let sinc_a = angle.sinc();
    // cosc(a) = (cos a − 1)/a² = −½ sinc²(a/2).
    let half_sinc = angle.scale(0.5).sinc();
    let cosc_a = -(half_sinc * half_sinc).scale(0.5);
    let (sin_a, cos_a) = angle.sin_cos();
    let (sin_ap, cos_ap) = (angle + phi1).sin_cos();
    let one_gx = c(1.0) + g * x;
    let chord = one_gx * length * sinc_a;
    let alpha = (one_gx * sin_ap * length * sinc_a).scale(2.0) - gp * chord * chord;
    let x2_t1 = x * cos_a + length * length * g * cosc_a;
    let x2_t3 = cos_ap;
    let x2 = if (angle + phi1).value().abs() < FRAC_PI_2 {
        let x2_t2 = (cos_ap * cos_ap + gp * alpha).sqrt();
        x2_t1 + alpha / (x2_t2 + x2_t3)
    } else {
        x2_t1 + alpha * sqrt_a2_minus_b_div_a(x2_t3, gp * alpha)
    };
    let lcu = x2 - length * length * g * cosc_a - x * cos_a;
    let lcv = -(length * sinc_a) - x * sin_a;
    let theta_p = (angle + phi1 - c(FRAC_PI_2) - lcv.atan2(lcu)).scale(2.0);
    let lc = (lcu * lcu + lcv * lcv).sqrt();
    let lp = lc / theta_p.scale(0.5).sinc();
    let momentum = one_pz.scale(p0c);
    let beta = momentum / (momentum * momentum + c(mc2 * mc2)).sqrt();
    let beta0 = p0c / (p0c * p0c + mc2 * mc2).sqrt();
    let px_f = px_norm * (angle + phi1 - theta_p).sin_cos().0;
    let y_f = y + py * lp / px_norm;
    let z_f = z + beta * length.scale(1.0 / beta0) - one_pz * lp / px_norm;
    [x2, px_f, y_f, py, z_f]
}

/// One particle's (x, px, y, py, z) through the dipole (Bmad coordinates; pz is unchanged).
pub(super) fn dipole<S: Scalar>(
    p: &Params<S>,
    rbend: bool,
    [x, px, y, py, z]: [S; 5],
    pz: S,
    p0c: f64,
    mc2: f64,
) -> [S; 5] {
    let (sn, cs) = p.tilt.sin_cos();
    let (mut x, mut px, mut y, mut py) = (
        x * cs + y * sn,
        px * cs + py * sn,
        -(x * sn) + y * cs,
        -(px * sn) + py * cs,
    );
    let g = p.angle / p.length;
    let (e1, e2) = if rbend {
        (p.e1 + p.angle.scale(0.5), p.e2 + p.angle.scale(0.5))
    } else {
        (p.e1, p.e2)
    };
    let h_gap = p.gap.scale(0.5);
    (px, py) = edge(g, e1, p.fint, h_gap, [x, px, y, py]);
    let [x2, px2, y2, py2, z2] = body(p, [x, px, y, py, z], pz, p0c, mc2);
    (x, y) = (x2, y2);
    (px, py) = edge(g, e2, p.fint_exit, h_gap, [x, px2, y, py2]);
    [
        x * cs - y * sn,
        px * cs - py * sn,
        x * sn + y * cs,
        px * sn + py * cs,
        z2,
    ]
}
