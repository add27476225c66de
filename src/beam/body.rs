//! Cheetah's universal first-order body map `base_rmatrix(L, k1, hx)` (CONVENTIONS §3.1), shared by
//! the quadrupole and the dipoles, and its derivative with respect to (L, k1, hx).
//!
//! With Kx = k1 + hx², Ky = −k1 and z = K L², every entry is a polynomial in (L, K, hx) times one of
//! the Stumpff functions c_k(z) = Σ_n (−z)^n / (2n + k)!:
//!
//!     cos(√K L) = c0(Kx L²),   sin(√K L)/√K = L c1,   hx (1 − cos)/K = hx L² c2,
//!     hx² (L − sin/√K)/K = hx² L³ c3,
//!
//! which are entire in z: focusing (z > 0), defocusing (z < 0) and the drift limit (z = 0) are one
//! formula with no 0/0, and their derivatives follow from c_k' = (k c_{k+2} − c_{k+1})/2.

use super::species::Relativistic;
use super::Map7;

/// c_0(z) … c_5(z). A power series for |z| < 1 (then the downward recurrence
/// c_k = 1/k! − z c_{k+2}, which is stable there), closed forms beyond.
pub fn stumpff(z: f64) -> [f64; 6] {
    if z.abs() < 1.0 {
        // Terms (−z)^n/(2n+k)! with n ≤ 9 leave < 1/24! ≈ 2e-24 relative. Split into even and
        // odd n (Horner in z²) so the four chains run in parallel: this sits in every variable
        // quadrupole's map and derivative, on the hot path of each MPC iteration.
        let w = z * z;
        let (mut e4, mut o4, mut e5, mut o5) = (0.0, 0.0, 0.0, 0.0);
        for m in (0..5).rev() {
            e4 = e4 * w + INVERSE_FACTORIAL[4 * m + 4];
            o4 = o4 * w + INVERSE_FACTORIAL[4 * m + 6];
            e5 = e5 * w + INVERSE_FACTORIAL[4 * m + 5];
            o5 = o5 * w + INVERSE_FACTORIAL[4 * m + 7];
        }
        let c4 = e4 - z * o4;
        let c5 = e5 - z * o5;
        let c3 = 1.0 / 6.0 - z * c5;
        let c2 = 0.5 - z * c4;
        let c1 = 1.0 - z * c3;
        let c0 = 1.0 - z * c2;
        [c0, c1, c2, c3, c4, c5]
    } else {
        let (c0, c1) = if z > 0.0 {
            let s = z.sqrt();
            (s.cos(), s.sin() / s)
        } else {
            let s = (-z).sqrt();
            (s.cosh(), s.sinh() / s)
        };
        let c2 = (1.0 - c0) / z;
        let c3 = (1.0 - c1) / z;
        let c4 = (0.5 - c2) / z;
        let c5 = (1.0 / 6.0 - c3) / z;
        [c0, c1, c2, c3, c4, c5]
    }
}

/// dc_k/dz for k = 0..3 from c_0..c_5.
pub fn stumpff_derivative(c: &[f64; 6]) -> [f64; 4] {
    [
        -0.5 * c[1],
        0.5 * (c[3] - c[2]),
        0.5 * (2.0 * c[4] - c[3]),
        0.5 * (3.0 * c[5] - c[4]),
    ]
}

/// 1/n! for n = 0..=23 (the series reads up to 4·4 + 7 = 23), as `1.0 / (n! as f64)` (Python-printed, round-trip exact).
const INVERSE_FACTORIAL: [f64; 24] = [
    1.0,
    1.0,
    0.5,
    0.16666666666666666,
    0.041666666666666664,
    0.008333333333333333,
    0.001388888888888889,
    0.0001984126984126984,
    2.48015873015873e-05,
    2.7557319223985893e-06,
    2.755731922398589e-07,
    2.505210838544172e-08,
    2.08767569878681e-09,
    1.6059043836821613e-10,
    1.1470745597729725e-11,
    7.647163731819816e-13,
    4.779477332387385e-14,
    2.8114572543455206e-15,
    1.5619206968586225e-16,
    8.22063524662433e-18,
    4.110317623312165e-19,
    1.9572941063391263e-20,
    8.896791392450574e-22,
    3.8681701706306835e-23,
];

/// The body map of a thick element of path length `length`, focusing `k1` and curvature `hx`.
pub fn body_map(length: f64, k1: f64, hx: f64, rel: &Relativistic) -> Map7 {
    let kx2 = k1 + hx * hx;
    let ky2 = -k1;
    let l2 = length * length;
    let cx = stumpff(kx2 * l2);
    let cy = stumpff(ky2 * l2);
    let beta = rel.beta;
    let mut r = Map7::identity();
    r[(0, 0)] = cx[0];
    r[(0, 1)] = length * cx[1];
    r[(1, 0)] = -kx2 * length * cx[1];
    r[(1, 1)] = cx[0];
    r[(2, 2)] = cy[0];
    r[(2, 3)] = length * cy[1];
    r[(3, 2)] = -ky2 * length * cy[1];
    r[(3, 3)] = cy[0];
    // p is an energy deviation dE/(P0 c): momentum deviation p/β, hence the 1/β (CONVENTIONS §7.2).
    let dispersion = hx * l2 * cx[2] / beta;
    let bend_sine = hx * length * cx[1] / beta;
    r[(0, 5)] = dispersion;
    r[(1, 5)] = bend_sine;
    r[(4, 0)] = bend_sine;
    r[(4, 1)] = dispersion;
    r[(4, 5)] =
        hx * hx * l2 * length * cx[3] / (beta * beta) - length * rel.igamma2 / (beta * beta);
    r
}

/// d(body_map)/dE: only the dispersion entries (1/β), R56 (1/β², 1/γ²) read the energy.
pub fn body_map_energy_derivative(length: f64, k1: f64, hx: f64, rel: &Relativistic) -> Map7 {
    let kx2 = k1 + hx * hx;
    let l2 = length * length;
    let cx = stumpff(kx2 * l2);
    let beta = rel.beta;
    let d = rel.energy_tangent();
    // d(1/β) = −dβ/β², d(1/β²) = −2 dβ/β³.
    let d_inv_beta = -d.beta / (beta * beta);
    let d_inv_beta2 = -2.0 * d.beta / (beta * beta * beta);
    let mut r = Map7::zeros();
    let dispersion = hx * l2 * cx[2] * d_inv_beta;
    let bend_sine = hx * length * cx[1] * d_inv_beta;
    r[(0, 5)] = dispersion;
    r[(1, 5)] = bend_sine;
    r[(4, 0)] = bend_sine;
    r[(4, 1)] = dispersion;
    r[(4, 5)] = hx * hx * l2 * length * cx[3] * d_inv_beta2
        - length * (d.igamma2 / (beta * beta) + rel.igamma2 * d_inv_beta2);
    r
}

/// The directional derivative of [`body_map`] along (d_length, d_k1, d_hx).
pub fn body_map_jvp(
    length: f64,
    k1: f64,
    hx: f64,
    rel: &Relativistic,
    d_length: f64,
    d_k1: f64,
    d_hx: f64,
) -> Map7 {
    let kx2 = k1 + hx * hx;
    let ky2 = -k1;
    let l2 = length * length;
    let cx = stumpff(kx2 * l2);
    let cy = stumpff(ky2 * l2);
    let dcx = stumpff_derivative(&cx);
    let dcy = stumpff_derivative(&cy);
    let d_kx2 = d_k1 + 2.0 * hx * d_hx;
    let d_ky2 = -d_k1;
    let d_zx = d_kx2 * l2 + 2.0 * kx2 * length * d_length;
    let d_zy = d_ky2 * l2 + 2.0 * ky2 * length * d_length;
    let beta = rel.beta;
    let mut r = Map7::zeros();
    // x plane
    let d_c0x = dcx[0] * d_zx;
    let d_c1x = dcx[1] * d_zx;
    r[(0, 0)] = d_c0x;
    r[(1, 1)] = d_c0x;
    r[(0, 1)] = d_length * cx[1] + length * d_c1x;
    r[(1, 0)] = -(d_kx2 * length * cx[1] + kx2 * d_length * cx[1] + kx2 * length * d_c1x);
    // y plane
    let d_c0y = dcy[0] * d_zy;
    let d_c1y = dcy[1] * d_zy;
    r[(2, 2)] = d_c0y;
    r[(3, 3)] = d_c0y;
    r[(2, 3)] = d_length * cy[1] + length * d_c1y;
    r[(3, 2)] = -(d_ky2 * length * cy[1] + ky2 * d_length * cy[1] + ky2 * length * d_c1y);
    // dispersion terms
    let d_dispersion =
        (d_hx * l2 * cx[2] + hx * 2.0 * length * d_length * cx[2] + hx * l2 * dcx[2] * d_zx) / beta;
    let d_bend_sine = (d_hx * length * cx[1] + hx * d_length * cx[1] + hx * length * d_c1x) / beta;
    r[(0, 5)] = d_dispersion;
    r[(1, 5)] = d_bend_sine;
    r[(4, 0)] = d_bend_sine;
    r[(4, 1)] = d_dispersion;
    r[(4, 5)] = (2.0 * hx * d_hx * l2 * length * cx[3]
        + hx * hx * 3.0 * l2 * d_length * cx[3]
        + hx * hx * l2 * length * dcx[3] * d_zx)
        / (beta * beta)
        - d_length * rel.igamma2 / (beta * beta);
    r
}

/// d²c_k/dz² for k = 0, 1 from c_0..c_5 (c_k' = (k c_{k+2} − c_{k+1})/2 applied twice).
pub fn stumpff_second_derivative(c: &[f64; 6]) -> [f64; 2] {
    let d = stumpff_derivative(c);
    // c0'' = −c1'/2; c1'' = (c3' − c2')/2 with c3' = (3 c5 − c4)/2, c2' = (2 c4 − c3)/2.
    [-0.5 * d[1], 0.25 * (3.0 * c[5] - 3.0 * c[4] + c[3])]
}

/// ∂²[`body_map`]/∂k1² at hx = 0 (a quadrupole's body): per plane K = ±k1, z = K L², so
/// dz/dk1 = ±L² and (dz/dk1)² = L⁴; the entries c0(z), L c1(z), −K L c1(z) give
/// c0'' L⁴, L c1'' L⁴ and −2 (dK/dk1) L c1' (dz/dk1) − K L c1'' L⁴. Nothing else depends on k1.
pub fn body_map_k1_second_derivative(length: f64, k1: f64, _rel: &Relativistic) -> Map7 {
    let l2 = length * length;
    let l4 = l2 * l2;
    let mut r = Map7::zeros();
    // (plane rows, K, dK/dk1)
    for (i, k, dk) in [(0, k1, 1.0), (2, -k1, -1.0)] {
        let c = stumpff(k * l2);
        let d = stumpff_derivative(&c);
        let dd = stumpff_second_derivative(&c);
        let dz = dk * l2;
        r[(i, i)] = dd[0] * l4;
        r[(i + 1, i + 1)] = dd[0] * l4;
        r[(i, i + 1)] = length * dd[1] * l4;
        r[(i + 1, i)] = -2.0 * dk * length * d[1] * dz - k * length * dd[1] * l4;
    }
    r
}
