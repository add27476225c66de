//! Cheetah 0.8.4's `second_order` map of a dipole (`Dipole.second_order_transfer_map`):
//!
//!     T = rotᵀ ∘ (E₂ ∘ T_body ∘ (E₁, E₁)) ∘ (rot, rot)
//!
//! T_body is `base_ttensor(L, k1, k2 = 0, hx = angle/L)` with `base_rmatrix(L, k1, hx)` in
//! T[:, 6, :]; E₁, E₂ the pole-face edge maps (the first-order map's, [`crate::beam::dipole`]);
//! rot Cheetah's `rotation_matrix(tilt)`. A dipole has k2 = 0, so every k2 term of base_ttensor
//! (and with them its divided differences jc, js, jd, jf) is exactly 0 and is left out;
//! khk = k2 + 2 hx k1 = 2 hx k1.
//!
//! Cheetah's pieces in Stumpff functions of z = kx2 L² (kx2 = k1 + hx²): sx = L c1, cx = c0,
//! dx = L² c2, j1 = L³ si1mdiv(z) = L³ c3, j2 = L³ sipsicos3mdiv(z) = L³ (3c3 − c2 + z c2 c3)/2
//! (the same function, free of its 0/0), and j3 as Cheetah writes it,
//! (15L − 22.5 sx + 9 sx cx − 1.5 sx cx² + kx2 sx³)/(6 kx2³), L⁷/56 at kx2 = 0 (Cheetah's own
//! stand-in: the expression grows like L³/(12 kx2²) as kx2 → 0; it only enters multiplied by
//! khk, so a pure bend (k1 = 0) never reads it).
//!
//! The derivative with respect to every dipole key is the same function on a dual number
//! ([`super::scalar`]).

use super::scalar::Scalar;
use super::second_order::compose;
use crate::beam::dipole::Dipole;
use crate::beam::species::Relativistic;

/// The keys the map reads, as scalars (pole faces as configured; `rbend` adds angle/2).
#[derive(Debug, Clone, Copy)]
pub(super) struct DipoleParams<S> {
    pub length: S,
    pub angle: S,
    pub k1: S,
    pub e1: S,
    pub e2: S,
    pub fint: S,
    pub fint_exit: S,
    pub gap: S,
    pub tilt: S,
}

impl DipoleParams<f64> {
    pub fn of(d: &Dipole) -> DipoleParams<f64> {
        DipoleParams {
            length: d.length,
            angle: d.angle,
            k1: d.k1,
            e1: d.e1,
            e2: d.e2,
            fint: d.fint,
            fint_exit: d.fint_exit.unwrap_or(d.fint),
            gap: d.gap,
            tilt: d.tilt,
        }
    }
}

/// An edge map as 7×7 scalars: identity with [1][0] = hx tan e, [3][2] = −hx tan(e − φ),
/// φ = fint hx gap (1 + sin² e)/cos e.
fn edge<S: Scalar>(hx: S, e: S, fint: S, gap: S) -> [[S; 7]; 7] {
    let (zero, one) = (S::constant(0.0), S::constant(1.0));
    let mut m = [[zero; 7]; 7];
    for (i, row) in m.iter_mut().enumerate() {
        row[i] = one;
    }
    let (sin_e, cos_e) = e.sin_cos();
    let phi = fint * hx * gap * (one + sin_e * sin_e) / cos_e;
    let (sin_psi, cos_psi) = (e - phi).sin_cos();
    m[1][0] = hx * sin_e / cos_e;
    m[3][2] = -(hx * sin_psi / cos_psi);
    m
}

/// T of the dipole at `p` (`rbend`: faces e + angle/2).
pub(super) fn dipole_tensor<S: Scalar>(
    p: &DipoleParams<S>,
    rbend: bool,
    rel: &Relativistic,
) -> [[[S; 7]; 7]; 7] {
    let c = S::constant;
    let (zero, one) = (c(0.0), c(1.0));
    let beta = rel.beta;
    let (ib, ib2, ib3) = (1.0 / beta, 1.0 / (beta * beta), 1.0 / (beta * beta * beta));
    let g2 = rel.igamma2;
    let l = p.length;
    let k1 = p.k1;
    let hx = p.angle / l;
    let hx2 = hx * hx;
    let hx3 = hx2 * hx;
    let l2 = l * l;
    let kx2 = k1 + hx2;
    let ky2 = -k1;
    let z = kx2 * l2;
    let cxs = z.stumpff4();
    let cys = (ky2 * l2).stumpff4();
    let cx = cxs[0];
    let sx = l * cxs[1];
    let dx = l2 * cxs[2];
    let j1 = l2 * l * cxs[3];
    let j2 = (l2 * l * (cxs[3].scale(3.0) - cxs[2] + z * cxs[2] * cxs[3])).scale(0.5);
    let j3 = if kx2.value() != 0.0 {
        (l.scale(15.0) - sx.scale(22.5) + (sx * cx).scale(9.0) - (sx * cx * cx).scale(1.5)
            + kx2 * sx * sx * sx)
            / (kx2 * kx2 * kx2).scale(6.0)
    } else {
        (l2 * l2 * l2 * l).scale(1.0 / 56.0)
    };
    let cy = cys[0];
    let sy = l * cys[1];
    let khk = (hx * k1).scale(2.0);
    let hk = hx * k1;
    let dx2 = dx * dx;

    let mut t = [[[zero; 7]; 7]; 7];
    t[0][0][0] = -(khk * (sx * sx + dx)).scale(1.0 / 6.0) - (hx * kx2 * sx * sx).scale(0.5);
    t[0][0][1] = (-(khk * sx * dx).scale(1.0 / 6.0) + (hx * sx * cx).scale(0.5)).scale(2.0);
    t[0][1][1] = -(khk * dx2).scale(1.0 / 6.0) + (hx * dx * cx).scale(0.5);
    t[0][0][5] = (-(hx * khk * (sx * j1).scale(3.0) - hx * khk * dx2).scale(ib / 12.0)
        + (hx2 * sx * sx).scale(0.5 * ib)
        + (k1 * l * sx).scale(0.25 * ib))
    .scale(2.0);
    t[0][1][5] = (-(hx * khk * (sx * dx2 - (cx * j2).scale(2.0))).scale(ib / 12.0)
        + (hx2 * (sx * dx + cx * j1)).scale(0.25 * ib)
        - (sx + l * cx).scale(0.25 * ib))
    .scale(2.0);
    t[0][5][5] = -(hx2 * khk * (dx2 * dx - (sx * j2).scale(2.0))).scale(ib2 / 6.0)
        + (hx3 * sx * j1).scale(0.5 * ib2)
        - (hx * l * sx).scale(0.5 * ib2)
        - (hx * dx).scale(0.5 * ib2 * g2);
    t[0][2][2] = (hk * dx).scale(0.5);
    t[0][3][3] = -(hx * dx).scale(0.5);
    t[1][0][0] = -(khk * sx * (one + cx.scale(2.0))).scale(1.0 / 6.0);
    t[1][0][1] = -(khk * dx * (one + cx.scale(2.0))).scale(2.0 / 6.0);
    t[1][1][1] = -(khk * sx * dx).scale(1.0 / 3.0) - (hx * sx).scale(0.5);
    t[1][0][5] = (-(hx * khk * ((cx * j1).scale(3.0) + sx * dx)).scale(ib / 12.0)
        - (k1 * (sx - l * cx)).scale(0.25 * ib))
    .scale(2.0);
    t[1][1][5] = (-(hx * khk * ((sx * j1).scale(3.0) + dx2)).scale(ib / 12.0)
        + (k1 * l * sx).scale(0.25 * ib))
    .scale(2.0);
    t[1][5][5] = -(hx2 * khk * (sx * dx2 - (cx * j2).scale(2.0))).scale(ib2 / 6.0)
        - (hx * k1 * (cx * j1 - sx * dx)).scale(0.5 * ib2)
        - (hx * sx).scale(0.5 * ib2 * g2);
    t[1][2][2] = (hk * sx).scale(0.5);
    t[1][3][3] = -(hx * sx).scale(0.5);
    t[2][0][2] = (hk * sx * sy).scale(0.5).scale(2.0);
    t[2][0][3] = (hx * sx * cy).scale(0.5).scale(2.0);
    t[2][1][2] = (hk * dx * sy).scale(0.5).scale(2.0);
    t[2][1][3] = (hx * dx * cy).scale(0.5).scale(2.0);
    t[2][2][5] = ((hx2 * k1 * j1 * sy).scale(0.5 * ib) - (k1 * l * sy).scale(0.25 * ib)).scale(2.0);
    t[2][3][5] = ((hx2 * j1 * cy).scale(0.5 * ib) - (sy + l * cy).scale(0.25 * ib)).scale(2.0);
    t[3][0][2] = (hk * sx * cy).scale(0.5).scale(2.0);
    t[3][0][3] = (hk * sx * sy).scale(0.5).scale(2.0);
    t[3][1][2] = (hk * dx * cy).scale(0.5).scale(2.0);
    t[3][1][3] = (hk * dx * sy).scale(0.5).scale(2.0);
    t[3][2][5] =
        ((hx * hk * j1 * cy).scale(0.5 * ib) + (k1 * (sy - l * cy)).scale(0.25 * ib)).scale(2.0);
    t[3][3][5] = ((hx * hk * j1 * sy).scale(0.5 * ib) - (k1 * l * sy).scale(0.25 * ib)).scale(2.0);
    t[4][0][0] = -((hx * khk * (sx * dx + j1.scale(3.0))).scale(ib / 12.0)
        - (k1 * (l - sx * cx)).scale(0.25 * ib));
    t[4][0][1] = -((hx * khk * dx2).scale(ib / 12.0) + (k1 * sx * sx).scale(0.25 * ib)).scale(2.0);
    t[4][1][1] = -((hx * khk * j2).scale(ib / 6.0)
        - sx.scale(0.5 * ib)
        - (k1 * (j1 - sx * dx)).scale(0.25 * ib));
    t[4][0][5] = -((hx2 * khk * ((dx * j1).scale(3.0) - j2.scale(4.0))).scale(ib2 / 12.0)
        + (hx * k1 * j1 * (one + cx)).scale(0.25 * ib2)
        + (hx * sx).scale(0.5 * ib2 * g2))
    .scale(2.0);
    t[4][1][5] = -((hx2 * khk * (dx * dx2 - (sx * j2).scale(2.0))).scale(ib2 / 12.0)
        + (hx * k1 * sx * j1).scale(0.25 * ib2)
        + (hx * dx).scale(0.5 * ib2 * g2))
    .scale(2.0);
    t[4][5][5] = -((hx3 * khk * (j3.scale(3.0) - (dx * j2).scale(2.0))).scale(ib3 / 6.0)
        + (hx2 * k1 * (sx * dx2 - j2 * (one + cx.scale(2.0)))).scale(ib3 / 6.0)
        + (hx2 * j1 - l).scale(1.5 * ib3 * g2));
    t[4][2][2] = -(-(hx * hk * j1).scale(0.5 * ib) + (k1 * (l - cy * sy)).scale(0.25 * ib));
    t[4][2][3] = -(-(k1 * sy * sy).scale(0.25 * ib)).scale(2.0);
    t[4][3][3] = -((hx2 * j1).scale(0.5 * ib) - (l + cy * sy).scale(0.25 * ib));

    // base_rmatrix(L, k1, hx) in T[:, 6, :].
    for i in 0..7 {
        t[i][6][i] = one;
    }
    let dx_r = hx * dx;
    t[0][6][0] = cx;
    t[0][6][1] = sx;
    t[0][6][5] = dx_r.scale(ib);
    t[1][6][0] = -(kx2 * sx);
    t[1][6][1] = cx;
    t[1][6][5] = (sx * hx).scale(ib);
    t[2][6][2] = cy;
    t[2][6][3] = sy;
    t[3][6][2] = -(ky2 * sy);
    t[3][6][3] = cy;
    t[4][6][0] = (sx * hx).scale(ib);
    t[4][6][1] = dx_r.scale(ib);
    t[4][6][5] = (hx2 * l2 * l * cxs[3]).scale(ib2) - l.scale(ib2 * g2);

    let half = |a: S| a.scale(0.5);
    let (e1, e2) = if rbend {
        (p.e1 + half(p.angle), p.e2 + half(p.angle))
    } else {
        (p.e1, p.e2)
    };
    let entry = edge(hx, e1, p.fint, p.gap);
    let exit = edge(hx, e2, p.fint_exit, p.gap);
    let t = compose(&exit, &t, &entry);
    if p.tilt.is_exact_zero() {
        return t;
    }
    let (sn, cs) = p.tilt.sin_cos();
    let mut rot = [[zero; 7]; 7];
    for (i, row) in rot.iter_mut().enumerate() {
        row[i] = one;
    }
    rot[0][0] = cs;
    rot[0][2] = sn;
    rot[1][1] = cs;
    rot[1][3] = sn;
    rot[2][0] = -sn;
    rot[2][2] = cs;
    rot[3][1] = -sn;
    rot[3][3] = cs;
    let mut rot_t = [[zero; 7]; 7];
    for i in 0..7 {
        for j in 0..7 {
            rot_t[i][j] = rot[j][i];
        }
    }
    compose(&rot_t, &t, &rot)
}
