//! Tilt and misalignment of a magnet (CONVENTIONS §3.3, §8), and their derivatives.
//!
//!     R = T(+d) · Rot(t)ᵀ · R_body · Rot(t) · T(−d)
//!
//! Rot(t): x' = cos t x + sin t y, y' = −sin t x + cos t y (same on px, py): the lab frame seen
//! from the magnet's rotated frame. T(d) adds d = (dx, dy) to (x, y) through the affine column, so a
//! pure offset moves `mu` and never `cov`.

use super::Map7;

/// Rot(t) as a 7×7 map.
pub fn rotation(tilt: f64) -> Map7 {
    let (s, c) = tilt.sin_cos();
    let mut r = Map7::identity();
    for (a, b) in [(0, 2), (1, 3)] {
        r[(a, a)] = c;
        r[(a, b)] = s;
        r[(b, a)] = -s;
        r[(b, b)] = c;
    }
    r
}

/// dRot/dt (zero outside the transverse block).
pub fn rotation_derivative(tilt: f64) -> Map7 {
    let (s, c) = tilt.sin_cos();
    let mut r = Map7::zeros();
    for (a, b) in [(0, 2), (1, 3)] {
        r[(a, a)] = -s;
        r[(a, b)] = c;
        r[(b, a)] = -c;
        r[(b, b)] = -s;
    }
    r
}

/// Rot(t)ᵀ M Rot(t): M as seen from the lab frame when the magnet is rolled by t.
pub fn tilted(m: &Map7, tilt: f64) -> Map7 {
    if tilt == 0.0 {
        return *m;
    }
    let rot = rotation(tilt);
    rot.transpose() * m * rot
}

/// d/dε of Rot(t)ᵀ M(ε) Rot(t) given dM/dε.
pub fn tilted_jvp(dm: &Map7, tilt: f64) -> Map7 {
    tilted(dm, tilt)
}

/// d/dt of Rot(t)ᵀ M Rot(t) at fixed M.
pub fn tilted_tilt_derivative(m: &Map7, tilt: f64) -> Map7 {
    let rot = rotation(tilt);
    let d_rot = rotation_derivative(tilt);
    d_rot.transpose() * m * rot + rot.transpose() * m * d_rot
}

/// T(d) M T(−d) = M with d̃ − M d̃ added to the affine column (d̃ = dx e_x + dy e_y).
pub fn misaligned(m: &Map7, dx: f64, dy: f64) -> Map7 {
    let mut r = *m;
    if dx != 0.0 || dy != 0.0 {
        for i in 0..7 {
            r[(i, 6)] -= m[(i, 0)] * dx + m[(i, 2)] * dy;
        }
        r[(0, 6)] += dx;
        r[(2, 6)] += dy;
    }
    r
}

/// d/dε of T(d) M(ε) T(−d) at fixed d, given dM/dε.
pub fn misaligned_jvp(dm: &Map7, dx: f64, dy: f64) -> Map7 {
    let mut r = *dm;
    for i in 0..7 {
        r[(i, 6)] -= dm[(i, 0)] * dx + dm[(i, 2)] * dy;
    }
    r
}

/// d/d(dx) (`axis` 0) or d/d(dy) (`axis` 1) of T(d) M T(−d): only the affine column moves.
pub fn misaligned_offset_derivative(m: &Map7, axis: usize) -> Map7 {
    let j = if axis == 0 { 0 } else { 2 };
    let mut r = Map7::zeros();
    for i in 0..7 {
        r[(i, 6)] = -m[(i, j)];
    }
    r[(j, 6)] += 1.0;
    r
}
