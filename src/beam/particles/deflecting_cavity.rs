//! Cheetah 0.8.4's `TransverseDeflectingCavity._track_drift_kick_drift` on particles (the
//! element: [`crate::beam::deflecting_cavity`]), operation for operation in Cheetah's order:
//!
//! - Cheetah (τ, p) → Bmad (z, pz); lab → cavity frame (subtract the misalignment, rotate by
//!   the tilt);
//! - half an exact drift (Bmad-X's `track_a_drift`);
//! - the kick, with V' = −q V / P0c, k = 2π f / c, the phase the particle sees
//!   φ = 2π (phase − f t), t = −z/(β c) (`particle_rf_time`):
//!   px += V' sin φ, E' = E + V' cos φ k x P0c (E = (1 + pz) P0c / β),
//!   pz' = (√(E'² − m²) − P0c)/P0c, z' = z β'/β;
//! - half a drift; cavity → lab frame; Bmad → Cheetah. The reference energy is unchanged.
//!
//! Written once, generic over [`Scalar`]: its Jacobian in the particle and in each key is that
//! function on dual numbers, exact to rounding, as [`super::drift_kick_drift`] does
//! (x̄ = Jᵀ x̄' by 6 dual passes, key̅ = Σₙ x̄'ₙ · ∂x'ₙ/∂key by one per key, per particle).

use rayon::prelude::*;

use super::drift_kick_drift::{bmad_to_cheetah, cheetah_to_bmad, track_a_drift, Reference};
use super::scalar::{Dual, Scalar};
use super::{Particle, CHUNK};
use crate::beam::deflecting_cavity::TransverseDeflectingCavity;
use crate::beam::optics::{Key, Optics};

/// m/s (scipy.constants.speed_of_light, as Cheetah).
const SPEED_OF_LIGHT: f64 = 299_792_458.0;

/// The keys as one scalar type, in [`Optics::keys`] order.
#[derive(Debug, Clone, Copy)]
struct Params<S> {
    length: S,
    voltage: S,
    phase: S,
    frequency: S,
    tilt: S,
    dx: S,
    dy: S,
}

impl Params<Dual> {
    /// The keys as constants, with tangents `dots` (pairs key, keẏ) added.
    fn with_tangents(t: &TransverseDeflectingCavity, dots: &[(Key, f64)]) -> Params<Dual> {
        let k = Dual::constant;
        let mut p = Params {
            length: k(t.length),
            voltage: k(t.voltage),
            phase: k(t.phase),
            frequency: k(t.frequency),
            tilt: k(t.tilt),
            dx: k(t.misalignment[0]),
            dy: k(t.misalignment[1]),
        };
        for &(key, v) in dots {
            let slot = match key {
                Key::Length => &mut p.length,
                Key::Voltage => &mut p.voltage,
                Key::Phase => &mut p.phase,
                Key::Frequency => &mut p.frequency,
                Key::Tilt => &mut p.tilt,
                Key::MisalignmentX => &mut p.dx,
                Key::MisalignmentY => &mut p.dy,
                other => unreachable!("a transverse deflecting cavity has no key {}", other.name()),
            };
            slot.d += v;
        }
        p
    }
}

fn params(t: &TransverseDeflectingCavity) -> Params<f64> {
    Params {
        length: t.length,
        voltage: t.voltage,
        phase: t.phase,
        frequency: t.frequency,
        tilt: t.tilt,
        dx: t.misalignment[0],
        dy: t.misalignment[1],
    }
}

/// β of a particle of momentum deviation pz (Bmad-X's expression in `particle_rf_time` and the
/// kick).
fn beta_of<S: Scalar>(pz: S, p0c: f64, mc2: f64) -> S {
    let pc = (S::constant(1.0) + pz).scale(p0c);
    pc / (pc * pc + S::constant(mc2 * mc2)).sqrt()
}

/// One particle through the cavity.
fn track_one<S: Scalar>(p: &Params<S>, v: [S; 6], reference: &Reference) -> [S; 6] {
    let c = S::constant;
    let mc2 = reference.mass_ev;
    let p0c = reference.p0c();
    let [x, px, y, py, tau, delta] = v;
    let (z, pz) = cheetah_to_bmad(tau, delta, reference);

    // Lab → cavity frame (Bmad-X's `offset_particle_set`).
    let (sn, cs) = p.tilt.sin_cos();
    let xi = x - p.dx;
    let yi = y - p.dy;
    let x = xi * cs + yi * sn;
    let y = -(xi * sn) + yi * cs;
    let (pxl, pyl) = (px, py);
    let px = pxl * cs + pyl * sn;
    let py = -(pxl * sn) + pyl * cs;

    let half = p.length.scale(0.5);
    let (x, y, z) = track_a_drift(half, x, px, y, py, z, pz, reference);

    // The kick. Cheetah's factors in its order: (V · −1 · q)/P0c, (2π f)/c, 2π (phase − t f).
    let voltage = p.voltage.scale(-reference.charge_e) / c(p0c);
    let k_rf = p.frequency.scale(2.0 * std::f64::consts::PI) / c(SPEED_OF_LIGHT);
    let beta_old = beta_of(pz, p0c, mc2);
    let time = -(z / beta_old.scale(SPEED_OF_LIGHT));
    let phase = (p.phase - time * p.frequency).scale(2.0 * std::f64::consts::PI);
    let (sin_phase, cos_phase) = phase.sin_cos();
    let px = px + voltage * sin_phase;
    let e_old = (c(1.0) + pz).scale(p0c) / beta_old;
    let e_new = e_old + (voltage * cos_phase * k_rf * x).scale(p0c);
    let pc = (e_new * e_new - c(mc2 * mc2)).sqrt();
    let beta = pc / e_new;
    let pz = (pc - c(p0c)) / c(p0c);
    let z = z * beta / beta_old;

    let (x, y, z) = track_a_drift(half, x, px, y, py, z, pz, reference);

    // Cavity → lab frame (`offset_particle_unset`).
    let (xe, ye) = (x, y);
    let x = xe * cs - ye * sn + p.dx;
    let y = xe * sn + ye * cs + p.dy;
    let (pxe, pye) = (px, py);
    let px = pxe * cs - pye * sn;
    let py = pxe * sn + pye * cs;

    let (tau, delta) = bmad_to_cheetah(z, pz, reference);
    [x, px, y, py, tau, delta]
}

/// Tracks particles through the cavity, in place.
pub fn track_deflecting_cavity(
    cavity: &TransverseDeflectingCavity,
    reference: &Reference,
    particles: &mut [Particle],
) {
    let p = params(cavity);
    particles.par_chunks_mut(CHUNK).for_each(|chunk| {
        for x in chunk {
            let v: [f64; 6] = std::array::from_fn(|k| x[k]);
            let out = track_one(&p, v, reference);
            x[..6].copy_from_slice(&out);
        }
    });
}

/// Reverse rule: overwrites `bar` (cotangents of the exiting particles) with those of the
/// entering ones; returns the keys' cotangents in [`Optics::keys`] order. Chunk sums are added
/// in chunk order (bit-identical for any thread count).
pub fn track_deflecting_cavity_vjp(
    cavity: &TransverseDeflectingCavity,
    reference: &Reference,
    entering: &[Particle],
    bar: &mut [Particle],
) -> Vec<f64> {
    let keys = cavity.keys();
    let constant = Params::with_tangents(cavity, &[]);
    let seeded: Vec<Params<Dual>> = keys
        .iter()
        .map(|&k| Params::with_tangents(cavity, &[(k, 1.0)]))
        .collect();
    let partial: Vec<Vec<f64>> = entering
        .par_chunks(CHUNK)
        .zip(bar.par_chunks_mut(CHUNK))
        .map(|(xs, bars)| {
            let mut key_bar = vec![0.0; keys.len()];
            for (x, b) in xs.iter().zip(bars.iter_mut()) {
                let input = |seed: Option<usize>| -> [Dual; 6] {
                    std::array::from_fn(|k| Dual {
                        v: x[k],
                        d: if seed == Some(k) { 1.0 } else { 0.0 },
                    })
                };
                let mut back = [0.0; 7];
                for (j, slot) in back.iter_mut().enumerate().take(6) {
                    let col = track_one(&constant, input(Some(j)), reference);
                    *slot = (0..6).map(|i| b[i] * col[i].d).sum();
                }
                for (slot, p) in key_bar.iter_mut().zip(&seeded) {
                    let col = track_one(p, input(None), reference);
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
pub fn track_deflecting_cavity_jvp(
    cavity: &TransverseDeflectingCavity,
    reference: &Reference,
    dots: &[(Key, f64)],
    entering: &[Particle],
    dot: &mut [Particle],
) {
    let p = Params::with_tangents(cavity, dots);
    dot.par_chunks_mut(CHUNK)
        .zip(entering.par_chunks(CHUNK))
        .for_each(|(dots, xs)| {
            for (t, x) in dots.iter_mut().zip(xs) {
                let v: [Dual; 6] = std::array::from_fn(|k| Dual { v: x[k], d: t[k] });
                let out = track_one(&p, v, reference);
                for k in 0..6 {
                    t[k] = out[k].d;
                }
                t[6] = 0.0;
            }
        });
}
