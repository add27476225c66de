//! Cheetah's `drift_kick_drift` tracking method (the Bmad-X routines of `cheetah/utils/bmadx.py`,
//! formerly the `bmadx` method) for drift, quadrupole and dipole/rbend (and the transverse
//! deflecting cavity, whose only method it is: [`super::deflecting_cavity`], sharing the
//! conversions and the drift below):
//!
//! - Cheetah (τ, p) ↔ Bmad (z, pz): with P0c = √(E0² − m²), E = E0 + p P0c, P = √(E² − m²),
//!   β = P/E: z = −β τ, pz = P/P0c − 1 (and back);
//! - drift: Bmad's exact drift, x += L Px/Pl, y += L Py/Pl with Pl = √(1 − Px² − Py²),
//!   Px = px/(1 + pz), and z advanced by L (β/β0 − 1/Pl) in its cancellation-free form;
//! - quadrupole: misalignment/tilt into the magnet frame, `num_steps` thick-lens steps with the
//!   chromatic strength k1/(1 + pz) and the second-order path-length terms of z plus the
//!   low-energy correction of z, then back to the lab frame;
//! - dipole and rbend: tilt into the bend frame, Cheetah's linear edge kicks at both faces, the
//!   exact sector-bend body ([`super::drift_kick_drift_dipole`]), back to the lab frame.
//!
//! Nonlinear in every coordinate, so the map of a particle is a function, not a matrix. The
//! particle-level function is written once, generic over [`Scalar`]; its derivatives (the 6×6
//! Jacobian of one particle, and ∂x'/∂key) are that function on dual numbers seeded in one input
//! each — forward-mode chain rule through the same operations, exact to rounding. The reverse
//! rule is then x̄ = Jᵀ x̄', key̅ = Σₙ x̄'ₙ · ∂x'ₙ/∂key (one dual pass per coordinate and key, per
//! particle: 6 + keys passes of the forward cost).

use rayon::prelude::*;

use super::deflecting_cavity::{
    track_deflecting_cavity, track_deflecting_cavity_jvp, track_deflecting_cavity_vjp,
};
use super::drift_kick_drift_dipole::dipole;
use super::scalar::{Dual, Scalar};
use super::{Particle, CHUNK};
use crate::beam::element::Element;
use crate::beam::optics::Key;
use crate::error::{Error, Result};

/// The reference: total energy E0 and rest energy m, eV, and the species' charge in units of
/// the elementary charge (the sign of a deflecting cavity's kick).
#[derive(Debug, Clone, Copy)]
pub struct Reference {
    pub energy_ev: f64,
    pub mass_ev: f64,
    pub charge_e: f64,
}

impl Reference {
    /// P0 c = √(E0² − m²), eV.
    pub fn p0c(&self) -> f64 {
        let (e0, mc2) = (self.energy_ev, self.mass_ev);
        (e0 * e0 - mc2 * mc2).sqrt()
    }
}

/// Which body a particle goes through.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Drift,
    Quadrupole,
    /// A sector bend; `rbend` adds angle/2 to each pole face (Cheetah's `RBend`).
    Dipole {
        rbend: bool,
    },
}

/// Every key a drift_kick_drift element reads (the others' are 0 and never seeded). A dipole's
/// `fint_exit` is `fint` until given (as the element's own: [`crate::beam::dipole`]), so a
/// tangent of `fint` then moves both faces.
#[derive(Debug, Clone, Copy)]
pub(super) struct Params<S> {
    pub length: S,
    pub k1: S,
    pub tilt: S,
    pub dx: S,
    pub dy: S,
    pub angle: S,
    pub e1: S,
    pub e2: S,
    pub fint: S,
    pub fint_exit: S,
    pub gap: S,
}

/// Ok for a drift, a quadrupole of non-zero length (Cheetah divides by it), or a dipole/rbend
/// of non-zero length without k1 (Cheetah 0.8.4's drift_kick_drift bend body has no k1 term: it
/// would drop it silently); an error naming the element type otherwise.
pub fn check_drift_kick_drift(element: &Element) -> std::result::Result<(), String> {
    match element {
        Element::Drift(_) => Ok(()),
        Element::Quadrupole(q) if q.length > 0.0 => Ok(()),
        Element::TransverseDeflectingCavity(_) => Ok(()),
        Element::Quadrupole(_) => Err(
            "a quadrupole of length 0 has no drift_kick_drift map (Cheetah's strength k1·L/L is 0/0)"
                .into(),
        ),
        Element::Dipole(d) if d.length <= 0.0 => Err(format!(
            "a {} of length 0 has no drift_kick_drift map (its curvature angle/length is undefined)",
            element.type_name()
        )),
        Element::Dipole(d) if d.k1 != 0.0 => Err(format!(
            "a {} with k1 = {} has no drift_kick_drift map: Cheetah 0.8.4's drift_kick_drift bend \
             body ignores k1 (a combined-function bend tracks linear or second_order)",
            element.type_name(),
            d.k1
        )),
        Element::Dipole(_) => Ok(()),
        other => Err(format!(
            "a {} has no drift_kick_drift map here (implemented for drift, quadrupole, dipole, rbend and transverse deflecting cavity)",
            other.type_name()
        )),
    }
}

fn params(element: &Element) -> (Kind, Params<f64>, bool) {
    let zero = Params {
        length: 0.0,
        k1: 0.0,
        tilt: 0.0,
        dx: 0.0,
        dy: 0.0,
        angle: 0.0,
        e1: 0.0,
        e2: 0.0,
        fint: 0.0,
        fint_exit: 0.0,
        gap: 0.0,
    };
    match element {
        Element::Drift(d) => (
            Kind::Drift,
            Params {
                length: d.length,
                ..zero
            },
            false,
        ),
        Element::Quadrupole(q) => (
            Kind::Quadrupole,
            Params {
                length: q.length,
                k1: q.k1,
                tilt: q.tilt,
                dx: q.misalignment[0],
                dy: q.misalignment[1],
                ..zero
            },
            false,
        ),
        Element::Dipole(d) => (
            Kind::Dipole { rbend: d.rbend },
            Params {
                length: d.length,
                k1: d.k1,
                tilt: d.tilt,
                angle: d.angle,
                e1: d.e1,
                e2: d.e2,
                fint: d.fint,
                fint_exit: d.fint_exit.unwrap_or(d.fint),
                gap: d.gap,
                ..zero
            },
            d.fint_exit.is_none(),
        ),
        other => panic!("a {} has no drift_kick_drift map", other.type_name()),
    }
}

/// Keys of the element, in [`crate::beam::optics::Optics::keys`] order.
fn keys(element: &Element) -> &'static [Key] {
    element.optics().keys()
}

/// `p` as constants with tangent `v` added on `key`'s entry (`fint_follows`: fint_exit is fint).
fn add_tangent(d: &mut Params<Dual>, key: Key, v: f64, fint_follows: bool) {
    match key {
        Key::Length => d.length.d += v,
        Key::K1 => d.k1.d += v,
        Key::Tilt => d.tilt.d += v,
        Key::MisalignmentX => d.dx.d += v,
        Key::MisalignmentY => d.dy.d += v,
        Key::Angle => d.angle.d += v,
        Key::E1 => d.e1.d += v,
        Key::E2 => d.e2.d += v,
        Key::Fint => {
            d.fint.d += v;
            if fint_follows {
                d.fint_exit.d += v;
            }
        }
        Key::FintExit => d.fint_exit.d += v,
        Key::Gap => d.gap.d += v,
        other => panic!("drift_kick_drift has no key {}", other.name()),
    }
}

fn constants(p: &Params<f64>) -> Params<Dual> {
    let c = Dual::constant;
    Params {
        length: c(p.length),
        k1: c(p.k1),
        tilt: c(p.tilt),
        dx: c(p.dx),
        dy: c(p.dy),
        angle: c(p.angle),
        e1: c(p.e1),
        e2: c(p.e2),
        fint: c(p.fint),
        fint_exit: c(p.fint_exit),
        gap: c(p.gap),
    }
}

fn seeded(p: &Params<f64>, key: Option<Key>, fint_follows: bool) -> Params<Dual> {
    let mut d = constants(p);
    if let Some(key) = key {
        add_tangent(&mut d, key, 1.0, fint_follows);
    }
    d
}

/// √(1 + x) − 1 without cancellation (Bmad's `sqrt_one`).
fn sqrt_one<S: Scalar>(x: S) -> S {
    x / ((S::constant(1.0) + x).sqrt() + S::constant(1.0))
}

/// One particle through the element.
fn track_one<S: Scalar>(
    kind: Kind,
    p: &Params<S>,
    v: [S; 6],
    reference: &Reference,
    num_steps: usize,
) -> [S; 6] {
    let c = S::constant;
    let mc2 = reference.mass_ev;
    let p0c = reference.p0c();
    let [mut x, mut px, mut y, mut py, tau, delta] = v;
    let (mut z, pz) = cheetah_to_bmad(tau, delta, reference);

    if let Kind::Dipole { rbend } = kind {
        [x, px, y, py, z] = dipole(p, rbend, [x, px, y, py, z], pz, p0c, mc2);
    } else if kind == Kind::Drift {
        (x, y, z) = track_a_drift(p.length, x, px, y, py, z, pz, reference);
    } else {
        let (sn, cs) = p.tilt.sin_cos();
        let xi = x - p.dx;
        let yi = y - p.dy;
        x = xi * cs + yi * sn;
        y = -(xi * sn) + yi * cs;
        let (pxl, pyl) = (px, py);
        px = pxl * cs + pyl * sn;
        py = -(pxl * sn) + pyl * cs;
        let step = p.length.scale(1.0 / num_steps as f64);
        let b1 = p.k1 * p.length;
        for _ in 0..num_steps {
            let rel_p = c(1.0) + pz;
            let k1 = b1 / (p.length * rel_p);
            let (tx, dzx) = quadrupole_coefficients(-k1, step, rel_p);
            let (ty, dzy) = quadrupole_coefficients(k1, step, rel_p);
            z = z
                + dzx[0] * x * x
                + dzx[1] * x * px
                + dzx[2] * px * px
                + dzy[0] * y * y
                + dzy[1] * y * py
                + dzy[2] * py * py;
            let (x1, px1) = (tx[0] * x + tx[1] * px, tx[2] * x + tx[3] * px);
            let (y1, py1) = (ty[0] * y + ty[1] * py, ty[2] * y + ty[3] * py);
            x = x1;
            px = px1;
            y = y1;
            py = py1;
            z = z + low_energy_z_correction(pz, p0c, mc2, step);
        }
        let (xe, ye) = (x, y);
        x = xe * cs - ye * sn + p.dx;
        y = xe * sn + ye * cs + p.dy;
        let (pxe, pye) = (px, py);
        px = pxe * cs - pye * sn;
        py = pxe * sn + pye * cs;
    }

    let (tau, delta) = bmad_to_cheetah(z, pz, reference);
    [x, px, y, py, tau, delta]
}

/// Cheetah (τ, p) → Bmad (z, pz) (Bmad-X's `cheetah_to_bmad_z_pz`).
pub(super) fn cheetah_to_bmad<S: Scalar>(tau: S, delta: S, reference: &Reference) -> (S, S) {
    let c = S::constant;
    let mc2 = reference.mass_ev;
    let p0c = reference.p0c();
    let energy = c(reference.energy_ev) + delta.scale(p0c);
    let pmom = (energy * energy - c(mc2 * mc2)).sqrt();
    let beta = pmom / energy;
    let z = -(beta * tau);
    let pz = (pmom - c(p0c)) / c(p0c);
    (z, pz)
}

/// Bmad (z, pz) → Cheetah (τ, p) (Bmad-X's `bmad_to_cheetah_z_pz`; the reference energy it
/// returns is the incoming one).
pub(super) fn bmad_to_cheetah<S: Scalar>(z: S, pz: S, reference: &Reference) -> (S, S) {
    let c = S::constant;
    let mc2 = reference.mass_ev;
    let p0c = reference.p0c();
    let ref_energy = (p0c * p0c + mc2 * mc2).sqrt();
    let pmom = (c(1.0) + pz).scale(p0c);
    let energy = (pmom * pmom + c(mc2 * mc2)).sqrt();
    let beta = pmom / energy;
    let tau = -(z / beta);
    let delta = (energy - c(ref_energy)).scale(1.0 / p0c);
    (tau, delta)
}

/// Bmad's exact drift of length `l` (Bmad-X's `track_a_drift`): new (x, y, z).
#[allow(clippy::too_many_arguments)]
pub(super) fn track_a_drift<S: Scalar>(
    l: S,
    x: S,
    px: S,
    y: S,
    py: S,
    z: S,
    pz: S,
    reference: &Reference,
) -> (S, S, S) {
    let c = S::constant;
    let mc2 = reference.mass_ev;
    let p0c = reference.p0c();
    let big_p = c(1.0) + pz;
    let bpx = px / big_p;
    let bpy = py / big_p;
    let pxy2 = bpx * bpx + bpy * bpy;
    let pl = (c(1.0) - pxy2).sqrt();
    // z + L (β/β0 − 1/Pl) without the cancellation.
    let dz = l
        * (sqrt_one(
            (pz.scale(2.0) + pz * pz).scale(mc2 * mc2)
                / ((big_p * big_p).scale(p0c * p0c) + c(mc2 * mc2)),
        ) + sqrt_one(-pxy2) / pl);
    (x + l * bpx / pl, y + l * bpy / pl, z + dz)
}

/// Bmad-X's `calculate_quadrupole_coefficients(k1, L, rel_p)`: the 2×2 map (a11, a12, a21, a22)
/// and the z coefficients (c1, c2, c3) of one plane, with Cheetah's sign: argument −k1 focuses.
/// cos(√(−k) L) and sin(√(−k) L)/√(−k) are the Stumpff c0, L c1 of z = −k L².
fn quadrupole_coefficients<S: Scalar>(k: S, length: S, rel_p: S) -> ([S; 4], [S; 3]) {
    let cz = (-(k * length * length)).stumpff4();
    let cx = cz[0];
    let sx = length * cz[1];
    let a = [cx, sx / rel_p, k * sx * rel_p, cx];
    let c1 = k * (length - cx * sx).scale(0.25);
    let c2 = -(k * sx * sx / rel_p.scale(2.0));
    let c3 = -((cx * sx + length) / (rel_p * rel_p).scale(4.0));
    (a, [c1, c2, c3])
}

/// Bmad-X's `low_energy_z_correction`: z gained over `ds` because a particle of momentum
/// deviation pz travels at β ≠ β0 (series below 3e-7 of the energy, as Bmad).
fn low_energy_z_correction<S: Scalar>(pz: S, p0c: f64, mc2: f64, ds: S) -> S {
    let c = S::constant;
    let pm = (c(1.0) + pz).scale(p0c);
    let beta = pm / (pm * pm + c(mc2 * mc2)).sqrt();
    let e_tot = (p0c * p0c + mc2 * mc2).sqrt();
    let beta0 = p0c / e_tot;
    let b02 = beta0 * beta0;
    let m_e = mc2 / e_tot;
    let evaluation = mc2 * (beta0 * pz.value()) * (beta0 * pz.value());
    if evaluation < 3e-7 * e_tot {
        ds * pz
            * (c(1.0) - pz.scale(1.5 * b02) + (pz * pz).scale(b02 * (2.0 * b02 - m_e * m_e / 2.0)))
                .scale(m_e * m_e)
    } else {
        ds * (beta - c(beta0)).scale(1.0 / beta0)
    }
}

/// Tracks particles through a drift or quadrupole with `drift_kick_drift`, in place.
pub fn track_drift_kick_drift(
    element: &Element,
    reference: &Reference,
    num_steps: usize,
    particles: &mut [Particle],
) -> Result<()> {
    check_drift_kick_drift(element).map_err(Error::InvalidArgument)?;
    if let Element::TransverseDeflectingCavity(t) = element {
        track_deflecting_cavity(t, reference, particles);
        return Ok(());
    }
    let (kind, p, _) = params(element);
    particles.par_chunks_mut(CHUNK).for_each(|chunk| {
        for x in chunk {
            let v: [f64; 6] = std::array::from_fn(|k| x[k]);
            let out = track_one(kind, &p, v, reference, num_steps);
            x[..6].copy_from_slice(&out);
        }
    });
    Ok(())
}

/// Reverse rule: overwrites `bar` (cotangents of the exiting particles) with those of the
/// entering ones; returns the element keys' cotangents in [`crate::beam::optics::Optics::keys`]
/// order. Chunk sums are added in chunk order (bit-identical for any thread count).
pub fn track_drift_kick_drift_vjp(
    element: &Element,
    reference: &Reference,
    num_steps: usize,
    entering: &[Particle],
    bar: &mut [Particle],
) -> Vec<f64> {
    if let Element::TransverseDeflectingCavity(t) = element {
        return track_deflecting_cavity_vjp(t, reference, entering, bar);
    }
    let (kind, p, follows) = params(element);
    let keys = keys(element);
    let partial: Vec<Vec<f64>> = entering
        .par_chunks(CHUNK)
        .zip(bar.par_chunks_mut(CHUNK))
        .map(|(xs, bars)| {
            let mut key_bar = vec![0.0; keys.len()];
            let constant = constants(&p);
            for (x, b) in xs.iter().zip(bars.iter_mut()) {
                let input = |seed: Option<usize>| -> [Dual; 6] {
                    std::array::from_fn(|k| Dual {
                        v: x[k],
                        d: if seed == Some(k) { 1.0 } else { 0.0 },
                    })
                };
                let mut back = [0.0; 7];
                for (j, slot) in back.iter_mut().enumerate().take(6) {
                    let col = track_one(kind, &constant, input(Some(j)), reference, num_steps);
                    *slot = (0..6).map(|i| b[i] * col[i].d).sum();
                }
                for (slot, &key) in key_bar.iter_mut().zip(keys) {
                    let col = track_one(
                        kind,
                        &seeded(&p, Some(key), follows),
                        input(None),
                        reference,
                        num_steps,
                    );
                    *slot += (0..6).map(|i| b[i] * col[i].d).sum::<f64>();
                }
                // The affine coordinate does not enter this map.
                *b = back;
            }
            key_bar
        })
        .collect();
    let mut total = vec![0.0; keys.len()];
    for part in &partial {
        for (t, v) in total.iter_mut().zip(part) {
            *t += v;
        }
    }
    total
}

/// Forward rule: ẋ' from the particles' tangents (overwritten) and the keys' tangents `dots`.
pub fn track_drift_kick_drift_jvp(
    element: &Element,
    reference: &Reference,
    num_steps: usize,
    dots: &[(Key, f64)],
    entering: &[Particle],
    dot: &mut [Particle],
) {
    if let Element::TransverseDeflectingCavity(t) = element {
        return track_deflecting_cavity_jvp(t, reference, dots, entering, dot);
    }
    let (kind, p, follows) = params(element);
    let mut d = constants(&p);
    for &(key, v) in dots {
        add_tangent(&mut d, key, v, follows);
    }
    dot.par_chunks_mut(CHUNK)
        .zip(entering.par_chunks(CHUNK))
        .for_each(|(dots, xs)| {
            for (t, x) in dots.iter_mut().zip(xs) {
                let v: [Dual; 6] = std::array::from_fn(|k| Dual { v: x[k], d: t[k] });
                let out = track_one(kind, &d, v, reference, num_steps);
                for k in 0..6 {
                    t[k] = out[k].d;
                }
                t[6] = 0.0;
            }
        });
}
