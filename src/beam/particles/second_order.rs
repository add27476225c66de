//! Cheetah's `second_order` tracking method (`Element._track_second_order`) for drift,
//! quadrupole and sextupole (a dipole's, with curvature and pole faces, is
//! `second_order_dipole.rs`; dispatched from here):
//!
//!     x'ᵢ = Σⱼₖ Tᵢⱼₖ xⱼ xₖ,   T = R_exit ∘ T_body ∘ (R_entry, R_entry)
//!
//! T_body is `track_methods.base_ttensor(L, k1, k2, hx = 0)` (MAD's second-order map, hx = 0 for
//! these three types) with its first-order map written into T[:, 6, :] (the affine coordinate is
//! 1, so that slice is the linear part); R_entry / R_exit are the tilt-and-misalignment maps of
//! CONVENTIONS §3.3, applied as Cheetah's einsum `ij,jkl,kn,lm->inm`. A sextupole defaults to
//! this method in Cheetah 0.8.4; drift and quadrupole default to `linear`.
//!
//! The trigonometric pieces are Stumpff functions of z = K L² ([`crate::beam::body`]): Cheetah's
//! sx = L sinc(√K L) = L c1, cx = c0, dx = L² sinc²(√K L/2)/2 = L² c2 and
//! j1 = L³ si1mdiv(K L²) = L³ c3, entire in z (focusing, defocusing and the drift limit alike).
//! The k2 terms use Cheetah's K = 0 limits of its divided differences (jc = L²/2, js = L³/6,
//! jd = L⁴/3, jf = L⁵/120): exact for a sextupole (k1 = 0); a quadrupole has k2 = 0, so they
//! never meet a non-zero k1.
//!
//! Reverse rule, per particle with cotangent x̄':
//!
//!     x̄ⱼ = Σᵢₖ x̄'ᵢ (Tᵢⱼₖ + Tᵢₖⱼ) xₖ,   T̄ᵢⱼₖ = Σₙ x̄'ᵢ xⱼ xₖ,   key̅ = ⟨T̄, ∂T/∂key⟩
//!
//! with ∂T/∂key from [`second_order_tensor_derivative`]: the same generic construction evaluated
//! on a dual number seeded in the key (forward-mode chain rule, exact to rounding).

use rayon::prelude::*;

use super::scalar::{Dual, Scalar};
use super::second_order_dipole::{dipole_tensor, DipoleParams};
use super::{Particle, CHUNK};
use crate::beam::dipole::Dipole;
use crate::beam::element::Element;
use crate::beam::optics::Key;
use crate::beam::species::Relativistic;

/// A 7×7×7 second-order map T[i][j][k].
pub type Tensor7 = [[[f64; 7]; 7]; 7];

/// The keys of an element that second-order tracking reads.
#[derive(Debug, Clone, Copy)]
struct Params<S> {
    length: S,
    k1: S,
    k2: S,
    tilt: S,
    dx: S,
    dy: S,
}

/// Whether `element` has a second-order map (Cheetah's `supported_tracking_methods`).
pub fn supports_second_order(element: &Element) -> bool {
    matches!(
        element,
        Element::Drift(_) | Element::Quadrupole(_) | Element::Sextupole(_) | Element::Dipole(_)
    )
}

fn params(element: &Element) -> Params<f64> {
    let zero = 0.0;
    match element {
        Element::Drift(d) => Params {
            length: d.length,
            k1: zero,
            k2: zero,
            tilt: zero,
            dx: zero,
            dy: zero,
        },
        Element::Quadrupole(q) => Params {
            length: q.length,
            k1: q.k1,
            k2: zero,
            tilt: q.tilt,
            dx: q.misalignment[0],
            dy: q.misalignment[1],
        },
        Element::Sextupole(s) => Params {
            length: s.length,
            k1: zero,
            k2: s.k2,
            tilt: s.tilt,
            dx: s.misalignment[0],
            dy: s.misalignment[1],
        },
        other => panic!("a {} has no second-order map", other.type_name()),
    }
}

/// T of a drift, quadrupole or sextupole (panics for other types: check
/// [`supports_second_order`]).
pub fn second_order_tensor(element: &Element, rel: &Relativistic) -> Tensor7 {
    if let Element::Dipole(d) = element {
        return dipole_tensor(&DipoleParams::of(d), d.rbend, rel);
    }
    build(&params(element), rel)
}

/// ∂T/∂key.
pub fn second_order_tensor_derivative(element: &Element, rel: &Relativistic, key: Key) -> Tensor7 {
    if let Element::Dipole(d) = element {
        return dipole_tensor_derivative(d, rel, key);
    }
    let p = params(element);
    let c = Dual::constant;
    let mut d = Params {
        length: c(p.length),
        k1: c(p.k1),
        k2: c(p.k2),
        tilt: c(p.tilt),
        dx: c(p.dx),
        dy: c(p.dy),
    };
    match key {
        Key::Length => d.length = Dual::variable(p.length),
        Key::K1 => d.k1 = Dual::variable(p.k1),
        Key::K2 => d.k2 = Dual::variable(p.k2),
        Key::Tilt => d.tilt = Dual::variable(p.tilt),
        Key::MisalignmentX => d.dx = Dual::variable(p.dx),
        Key::MisalignmentY => d.dy = Dual::variable(p.dy),
        other => panic!(
            "a {} has no key {} in second-order tracking",
            element.type_name(),
            other.name()
        ),
    }
    let t = build(&d, rel);
    std::array::from_fn(|i| std::array::from_fn(|j| std::array::from_fn(|k| t[i][j][k].d)))
}

/// ∂T/∂key of a dipole. `fint` also moves the exit face while `fint_exit` follows it.
fn dipole_tensor_derivative(d: &Dipole, rel: &Relativistic, key: Key) -> Tensor7 {
    let p = DipoleParams::of(d);
    let c = Dual::constant;
    let mut q = DipoleParams {
        length: c(p.length),
        angle: c(p.angle),
        k1: c(p.k1),
        e1: c(p.e1),
        e2: c(p.e2),
        fint: c(p.fint),
        fint_exit: c(p.fint_exit),
        gap: c(p.gap),
        tilt: c(p.tilt),
    };
    match key {
        Key::Length => q.length = Dual::variable(p.length),
        Key::Angle => q.angle = Dual::variable(p.angle),
        Key::K1 => q.k1 = Dual::variable(p.k1),
        Key::E1 => q.e1 = Dual::variable(p.e1),
        Key::E2 => q.e2 = Dual::variable(p.e2),
        Key::Fint => {
            q.fint = Dual::variable(p.fint);
            if d.fint_exit.is_none() {
                q.fint_exit = Dual::variable(p.fint_exit);
            }
        }
        Key::FintExit => q.fint_exit = Dual::variable(p.fint_exit),
        Key::Gap => q.gap = Dual::variable(p.gap),
        Key::Tilt => q.tilt = Dual::variable(p.tilt),
        other => panic!(
            "a dipole has no key {} in second-order tracking",
            other.name()
        ),
    }
    let t = dipole_tensor(&q, d.rbend, rel);
    std::array::from_fn(|i| std::array::from_fn(|j| std::array::from_fn(|k| t[i][j][k].d)))
}

/// Cheetah's `base_ttensor` at hx = 0, the first-order fill, and the tilt/misalignment einsum.
fn build<S: Scalar>(p: &Params<S>, rel: &Relativistic) -> [[[S; 7]; 7]; 7] {
    let zero = S::constant(0.0);
    let beta = rel.beta;
    let ib = 1.0 / beta;
    let l = p.length;
    let (k1, k2) = (p.k1, p.k2);
    let l2 = l * l;
    let kx2 = k1;
    let ky2 = -k1;
    let cxs = (kx2 * l2).stumpff4();
    let cys = (ky2 * l2).stumpff4();
    let cx = cxs[0];
    let sx = l * cxs[1];
    let dx = l2 * cxs[2];
    let j1 = l2 * l * cxs[3];
    let cy = cys[0];
    let sy = l * cys[1];
    // Cheetah's divided differences at K = 0 (see module doc).
    let jc = l2.scale(0.5);
    let js = (l2 * l).scale(1.0 / 6.0);
    let jd = (l2 * l2).scale(1.0 / 3.0);
    let khk = k2;
    let q = 0.25 * ib;

    let mut t = [[[zero; 7]; 7]; 7];
    t[0][0][0] = -(khk * (sx * sx + dx)).scale(1.0 / 6.0);
    t[0][0][1] = (-(khk * sx * dx).scale(1.0 / 6.0)).scale(2.0);
    t[0][1][1] = -(khk * dx * dx).scale(1.0 / 6.0);
    t[0][0][5] = (k1 * l * sx).scale(2.0 * q);
    t[0][1][5] = (-(sx + l * cx)).scale(2.0 * q);
    t[0][2][2] = k1 * k2 * jd + (k2 * dx).scale(0.5);
    t[0][2][3] = k2 * js;
    t[0][3][3] = k2 * jd;
    t[1][0][0] = -(khk * sx * (cx.scale(2.0) + S::constant(1.0))).scale(1.0 / 6.0);
    t[1][0][1] = -(khk * dx * (cx.scale(2.0) + S::constant(1.0))).scale(2.0 / 6.0);
    t[1][1][1] = -(khk * sx * dx).scale(1.0 / 3.0);
    t[1][0][5] = (-(k1 * (sx - l * cx))).scale(2.0 * q);
    t[1][1][5] = (k1 * l * sx).scale(2.0 * q);
    t[1][2][2] = k1 * k2 * js + (k2 * sx).scale(0.5);
    t[1][2][3] = k2 * jc;
    t[1][3][3] = k2 * js;
    t[2][0][2] = k2 * (cy * jc - (k1 * sy * js).scale(2.0));
    t[2][0][3] = k2 * (sy * jc - (cy * js).scale(2.0));
    t[2][1][2] = k2 * (cy * js - (k1 * sy * jd).scale(2.0));
    t[2][1][3] = k2 * (sy * js - (cy * jd).scale(2.0));
    t[2][2][5] = (-(k1 * l * sy)).scale(2.0 * q);
    t[2][3][5] = (-(sy + l * cy)).scale(2.0 * q);
    t[3][0][2] = k1 * k2 * ((cy * js).scale(2.0) - sy * jc) + k2 * sx * cy;
    t[3][0][3] = k2 * ((k1 * sy * js).scale(2.0) - cy * jc) + k2 * sx * sy;
    t[3][1][2] = k1 * k2 * ((cy * jd).scale(2.0) - sy * js) + k2 * dx * cy;
    t[3][1][3] = k2 * ((k1 * sy * jd).scale(2.0) - cy * js) + k2 * dx * sy;
    t[3][2][5] = (k1 * (sy - l * cy)).scale(2.0 * q);
    t[3][3][5] = (-(k1 * l * sy)).scale(2.0 * q);
    t[4][0][0] = (k1 * (l - sx * cx)).scale(q);
    t[4][0][1] = (-(k1 * sx * sx)).scale(2.0 * q);
    t[4][1][1] = sx.scale(0.5 * ib) + (k1 * (j1 - sx * dx)).scale(q);
    t[4][5][5] = l.scale(1.5 / (beta * beta * beta) * rel.igamma2);
    t[4][2][2] = -(k1 * (l - cy * sy)).scale(q);
    t[4][2][3] = (k1 * sy * sy).scale(2.0 * q);
    t[4][3][3] = (l + cy * sy).scale(q);

    // The first-order map (base_rmatrix at hx = 0) in T[:, 6, :].
    let one = S::constant(1.0);
    for i in 0..7 {
        t[i][6][i] = one;
    }
    t[0][6][0] = cx;
    t[0][6][1] = sx;
    t[1][6][0] = -(kx2 * sx);
    t[1][6][1] = cx;
    t[2][6][2] = cy;
    t[2][6][3] = sy;
    t[3][6][2] = -(ky2 * sy);
    t[3][6][3] = cy;
    t[4][6][5] = -(l.scale(rel.igamma2 / (beta * beta)));

    if is_zero(&p.tilt) && is_zero(&p.dx) && is_zero(&p.dy) {
        return t;
    }
    let (sn, cs) = p.tilt.sin_cos();
    let mut entry = [[zero; 7]; 7];
    for (i, row) in entry.iter_mut().enumerate() {
        row[i] = one;
    }
    entry[0][0] = cs;
    entry[0][2] = sn;
    entry[1][1] = cs;
    entry[1][3] = sn;
    entry[2][0] = -sn;
    entry[2][2] = cs;
    entry[3][1] = -sn;
    entry[3][3] = cs;
    let mut exit = [[zero; 7]; 7];
    for i in 0..7 {
        for j in 0..7 {
            exit[i][j] = entry[j][i];
        }
    }
    entry[0][6] = -(p.dx * cs) - p.dy * sn;
    entry[2][6] = p.dx * sn - p.dy * cs;
    exit[0][6] = p.dx;
    exit[2][6] = p.dy;

    compose(&exit, &t, &entry)
}

/// T'ᵢₙₘ = Σⱼₖₗ exitᵢⱼ Tⱼₖₗ entryₖₙ entryₗₘ (Cheetah's einsum `ij,jkl,kn,lm->inm`), one index
/// at a time.
pub(super) fn compose<S: Scalar>(
    exit: &[[S; 7]; 7],
    t: &[[[S; 7]; 7]; 7],
    entry: &[[S; 7]; 7],
) -> [[[S; 7]; 7]; 7] {
    let zero = S::constant(0.0);
    let mut a = [[[zero; 7]; 7]; 7];
    for j in 0..7 {
        for k in 0..7 {
            for l in 0..7 {
                let v = t[j][k][l];
                for n in 0..7 {
                    a[j][n][l] = a[j][n][l] + v * entry[k][n];
                }
            }
        }
    }
    let mut b = [[[zero; 7]; 7]; 7];
    for j in 0..7 {
        for n in 0..7 {
            for l in 0..7 {
                let v = a[j][n][l];
                for m in 0..7 {
                    b[j][n][m] = b[j][n][m] + v * entry[l][m];
                }
            }
        }
    }
    let mut out = [[[zero; 7]; 7]; 7];
    for i in 0..7 {
        for j in 0..7 {
            let e = exit[i][j];
            for n in 0..7 {
                for m in 0..7 {
                    out[i][n][m] = out[i][n][m] + e * b[j][n][m];
                }
            }
        }
    }
    out
}

/// Whether a key is exactly zero and not differentiated (then its rotation is the identity and
/// is skipped, as the einsum with an identity changes no bit).
fn is_zero<S: Scalar>(v: &S) -> bool {
    v.is_exact_zero()
}

/// x'ᵢ = Σⱼₖ Tᵢⱼₖ xⱼ xₖ in place.
pub fn track_second_order(t: &Tensor7, particles: &mut [Particle]) {
    particles.par_chunks_mut(CHUNK).for_each(|chunk| {
        for p in chunk {
            *p = apply(t, p);
        }
    });
}

#[inline]
fn apply(t: &Tensor7, x: &Particle) -> Particle {
    std::array::from_fn(|i| {
        let mut s = 0.0;
        for (j, tj) in t[i].iter().enumerate() {
            let mut r = 0.0;
            for (k, tjk) in tj.iter().enumerate() {
                r += tjk * x[k];
            }
            s += r * x[j];
        }
        s
    })
}

/// Reverse rule of [`track_second_order`]: overwrites `bar` (cotangents of the exiting particles)
/// with those of the entering ones and returns T̄. Chunk sums are added in chunk order
/// (bit-identical for any thread count).
pub fn track_second_order_vjp(t: &Tensor7, entering: &[Particle], bar: &mut [Particle]) -> Tensor7 {
    assert_eq!(entering.len(), bar.len());
    let partial: Vec<Box<Tensor7>> = entering
        .par_chunks(CHUNK)
        .zip(bar.par_chunks_mut(CHUNK))
        .map(|(xs, bars)| {
            let mut t_bar: Box<Tensor7> = Box::new([[[0.0; 7]; 7]; 7]);
            for (x, b) in xs.iter().zip(bars.iter_mut()) {
                let mut back = [0.0; 7];
                for i in 0..7 {
                    let bi = b[i];
                    if bi == 0.0 {
                        continue;
                    }
                    for j in 0..7 {
                        let bij = bi * x[j];
                        for k in 0..7 {
                            t_bar[i][j][k] += bij * x[k];
                            back[j] += bi * t[i][j][k] * x[k];
                            back[k] += bij * t[i][j][k];
                        }
                    }
                }
                *b = back;
            }
            t_bar
        })
        .collect();
    let mut sum: Tensor7 = [[[0.0; 7]; 7]; 7];
    for part in &partial {
        for i in 0..7 {
            for j in 0..7 {
                for k in 0..7 {
                    sum[i][j][k] += part[i][j][k];
                }
            }
        }
    }
    sum
}

/// ⟨A, B⟩ over all 343 entries.
pub fn tensor_dot(a: &Tensor7, b: &Tensor7) -> f64 {
    let mut s = 0.0;
    for i in 0..7 {
        for j in 0..7 {
            for k in 0..7 {
                s += a[i][j][k] * b[i][j][k];
            }
        }
    }
    s
}

/// Forward rule of [`track_second_order`]: ẋ'ᵢ = Σⱼₖ Tᵢⱼₖ (ẋⱼ xₖ + xⱼ ẋₖ) + Σⱼₖ Ṫᵢⱼₖ xⱼ xₖ, with
/// `entering` the particles before the map; overwrites `dot`.
pub fn track_second_order_jvp(
    t: &Tensor7,
    t_dot: &Tensor7,
    entering: &[Particle],
    dot: &mut [Particle],
) {
    assert_eq!(entering.len(), dot.len());
    dot.par_chunks_mut(CHUNK)
        .zip(entering.par_chunks(CHUNK))
        .for_each(|(dots, xs)| {
            for (d, x) in dots.iter_mut().zip(xs) {
                let from_t_dot = apply(t_dot, x);
                *d = std::array::from_fn(|i| {
                    let mut s = from_t_dot[i];
                    for j in 0..7 {
                        for k in 0..7 {
                            s += t[i][j][k] * (d[j] * x[k] + x[j] * d[k]);
                        }
                    }
                    s
                });
            }
        });
}
