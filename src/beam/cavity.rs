//! Accelerating cavity, exactly as Cheetah 0.8.4's `Cavity` (CONVENTIONS §"Cavity"): a standing-
//! or traveling-wave first-order map R (`_cavity_rmatrix`), and, when the voltage is non-zero,
//! what `Cavity.track` does beyond R on a parameter (moment) beam or a particle beam:
//!
//! - the reference energy gains ΔE = −q V cos φ (q the charge in e, φ the phase in degrees
//!   converted to rad), so every element downstream sees E + ΔE;
//! - p is re-expressed for the new reference: p' = p E β0/(E1 β1) + V β0/(E1 β1)
//!   (cos(−τ β0 k + φ) − cos φ), k = 2π f / c (on the mean, or per particle);
//! - τ gains T566 p² + T556 τ p + T555 τ² (with T556 = T555 = 0 and T566 = 1.5 L/(γ² β³) unless
//!   ΔE > 0, Cheetah's branch);
//! - on a moment beam, cov[5][5] keeps its incoming value and cov[4][4] = cov[4][5] = cov[5][4] =
//!   T566 C55² + T556 C45 C55 + T555 C44² (Cheetah's own expressions, reproduced as they are).
//!
//! A cavity at zero voltage is "skippable" in Cheetah: only R acts (τ and p untouched beyond R,
//! the energy unchanged). The same here; the map is discontinuous in V at V = 0 (the T566 term).
//!
//! Every coefficient is one expression evaluated over a [`Jet`]: its gradient with respect to
//! the entrance energy, the four keys and the incoming τ/p moments is exact (the chain rule of
//! the expression that runs), and `map_derivative`, `map_energy_derivative` and the propagation's
//! reverse and forward rules ([`super::tracking`]) read it.

use super::jet::Jet;
use super::optics::{key_table, read_length, Key, Optics};
use super::species::Relativistic;
use super::Map7;
use crate::core::config::ConfigObject;
use crate::error::Result;

/// m/s (scipy.constants.speed_of_light, as Cheetah).
const SPEED_OF_LIGHT: f64 = 299_792_458.0;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CavityType {
    StandingWave,
    TravelingWave,
}

impl CavityType {
    pub fn name(self) -> &'static str {
        match self {
            CavityType::StandingWave => "standing_wave",
            CavityType::TravelingWave => "traveling_wave",
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct Cavity {
    /// m (> 0)
    pub length: f64,
    /// V (the physical voltage; the energy gain on crest is −q V)
    pub voltage: f64,
    /// degrees (Cheetah's convention: on crest for an electron at 0°)
    pub phase: f64,
    /// Hz
    pub frequency: f64,
    pub cavity_type: CavityType,
}

/// The jet inputs shared by the map and the track corrections.
pub const ENERGY: usize = 0;
const LENGTH: usize = 1;
const VOLTAGE: usize = 2;
const PHASE: usize = 3;
const FREQUENCY: usize = 4;
/// Jet inputs of the track corrections beyond the five above: τ, p means and C44, C45, C55.
pub const MU_TAU: usize = 5;
pub const MU_P: usize = 6;
pub const COV_TAU_TAU: usize = 7;
pub const COV_TAU_P: usize = 8;
pub const COV_P_P: usize = 9;

/// The key of a jet input (1..=4).
fn jet_input(key: Key) -> usize {
    match key {
        Key::Length => LENGTH,
        Key::Voltage => VOLTAGE,
        Key::Phase => PHASE,
        Key::Frequency => FREQUENCY,
        other => unreachable!("a cavity has no key {}", other.name()),
    }
}

/// The eight distinct entries of R (r11 r12 r21 r22 in both transverse planes).
struct Entries<const N: usize> {
    r11: Jet<N>,
    r12: Jet<N>,
    r21: Jet<N>,
    r22: Jet<N>,
    r55: Jet<N>,
    r56: Jet<N>,
    r65: Jet<N>,
    r66: Jet<N>,
}

/// What `Cavity.track` adds to R on an active cavity, with gradients in the ten jet inputs.
#[derive(Debug, Clone, Copy)]
pub struct Corrections {
    /// The new mean p (replaces (R mu)[5]).
    pub mu_p: Jet<10>,
    /// Added to (R mu)[4].
    pub mu_tau_gain: Jet<10>,
    /// The new cov[4][4] = cov[4][5] = cov[5][4].
    pub cov_tau: Jet<10>,
    /// The outgoing reference energy, eV.
    pub energy_out: Jet<10>,
}

/// Second-order τ coefficients and the p re-expression of `Cavity.track` (per particle).
#[derive(Debug, Clone, Copy)]
pub struct TrackCoefficients<const N: usize> {
    pub t566: Jet<N>,
    pub t556: Jet<N>,
    pub t555: Jet<N>,
    /// p' = p · p_scale + p_offset · (cos(−τ · tau_phase + φ) − cos φ)
    pub p_scale: Jet<N>,
    pub p_offset: Jet<N>,
    pub tau_phase: Jet<N>,
    pub phi: Jet<N>,
    pub energy_out: Jet<N>,
}

impl Cavity {
    pub fn from_config(obj: &mut ConfigObject) -> Result<Cavity> {
        let cavity_type = match obj.str("cavity_type")? {
            None | Some("standing_wave") => CavityType::StandingWave,
            Some("traveling_wave") => CavityType::TravelingWave,
            Some(other) => {
                return Err(obj.error(
                    "cavity_type",
                    format!(
                        "unknown cavity type \"{other}\" (known: standing_wave, traveling_wave)"
                    ),
                ))
            }
        };
        Ok(Cavity {
            length: read_length(obj)?,
            voltage: obj.f64_or("voltage", 0.0)?,
            phase: obj.f64_or("phase", 0.0)?,
            frequency: obj.f64_or("frequency", 0.0)?,
            cavity_type,
        })
    }

    /// Whether `track` does more than R (Cheetah's `is_active`: voltage ≠ 0).
    pub fn is_active(&self) -> bool {
        self.voltage != 0.0
    }

    /// The five map inputs as jets with gradients in the first five of N slots.
    fn inputs<const N: usize>(&self, energy: f64) -> [Jet<N>; 5] {
        [
            Jet::variable(energy, ENERGY),
            Jet::variable(self.length, LENGTH),
            Jet::variable(self.voltage, VOLTAGE),
            Jet::variable(self.phase, PHASE),
            Jet::variable(self.frequency, FREQUENCY),
        ]
    }

    /// Cheetah's `_cavity_rmatrix`, entry by entry.
    fn entries<const N: usize>(&self, x: &[Jet<N>; 5], rel: &Relativistic) -> Entries<N> {
        let [energy, length, voltage, phase, frequency] = *x;
        let (q, m) = (rel.charge_e, rel.mass_ev);
        let phi = phase * (std::f64::consts::PI / 180.0);
        let effective_voltage = voltage * (-q);
        let delta_energy = effective_voltage * phi.cos();
        let ei = energy / m;
        let de = delta_energy / m;
        let ef = ei + de;
        let k = frequency * (2.0 * std::f64::consts::PI / SPEED_OF_LIGHT);
        match self.cavity_type {
            CavityType::StandingWave => {
                let ln = (delta_energy / energy).log1pdiv();
                let alpha = effective_voltage / energy * ln * 0.125f64.sqrt();
                let beta0 = (1.0 - ei.square().recip()).sqrt();
                let beta1 = (1.0 - ef.square().recip()).sqrt();
                let (sin_a, cos_a) = (alpha.sin(), alpha.cos());
                let cos_phi = phi.cos();
                let sqrt2 = std::f64::consts::SQRT_2;
                // Cheetah: 1 + k L β0 tan φ (γ0 γ1 (β0 β1 − 1) + 1)/(β1 γ1 dγ), 1 where dγ = 0.
                // Its numerator cancels to O(dγ²) (it is 0 at dγ = 0): with p = βγ,
                // (γ0γ1 − 1)² − p0²p1² = (γ0 − γ1)², so γ0γ1(β0β1 − 1) + 1 = −dγ²/(p0 p1 + γ0γ1 − 1)
                // exactly, and the quotient is −dγ/(p0 p1 + γ0γ1 − 1) with no cancellation. Cheetah's
                // float64 form loses up to ~1e-8 of this entry's derivatives (checked at 60 digits);
                // this form keeps the value to rounding and the derivatives exact.
                let r55 = if de.v != 0.0 {
                    let momenta = beta0 * ei * beta1 * ef + ei * ef - 1.0;
                    1.0 - k * length * beta0 * phi.tan() * de / (beta1 * ef * momenta)
                } else {
                    Jet::constant(1.0)
                };
                Entries {
                    r11: cos_a - cos_phi * sin_a * sqrt2,
                    r12: alpha.sinc() * ln * length,
                    r21: -(effective_voltage / ((energy + delta_energy) * length * sqrt2)
                        * (cos_phi.square() + 0.5)
                        * sin_a),
                    r22: ei / ef * (cos_a + cos_phi * sin_a * sqrt2),
                    r55,
                    r56: -length / (ef.square() * ei * beta1) * (ef + ei) / (beta1 + beta0),
                    r65: k * phi.sin() * effective_voltage / (beta1 * (energy + delta_energy)),
                    r66: ei / ef * beta0 / beta1,
                }
            }
            CavityType::TravelingWave => {
                // Rosenzweig and Serafini, Phys. Rev. E 49, 1599 (1994): exit fringe · body ·
                // entry fringe, multiplied out.
                let ep = de / length;
                let b12 = length * (de / ei).log1pdiv();
                let b22 = ei / ef;
                let entry = -ep / (ei * 2.0);
                let exit = ep / (ef * 2.0);
                let a11 = 1.0 + b12 * entry;
                let a21 = b22 * entry;
                let r22 = exit * b12 + b22;
                Entries {
                    r11: a11,
                    r12: b12,
                    r21: exit * a11 + a21,
                    r22,
                    r55: Jet::constant(1.0),
                    r56: Jet::constant(0.0),
                    r65: k * phi.sin() * effective_voltage / (energy + delta_energy),
                    r66: r22,
                }
            }
        }
    }

    /// R and its derivatives (d/dE, then d/d(length, voltage, phase, frequency)).
    fn map_jets(&self, rel: &Relativistic) -> (Map7, [Map7; 5]) {
        let e = self.entries::<5>(&self.inputs(rel.energy_ev), rel);
        let mut r = Map7::identity();
        let mut d = [Map7::zeros(); 5];
        let place = [
            ((0, 0), e.r11),
            ((0, 1), e.r12),
            ((1, 0), e.r21),
            ((1, 1), e.r22),
            ((2, 2), e.r11),
            ((2, 3), e.r12),
            ((3, 2), e.r21),
            ((3, 3), e.r22),
            ((4, 4), e.r55),
            ((4, 5), e.r56),
            ((5, 4), e.r65),
            ((5, 5), e.r66),
        ];
        for (at, jet) in place {
            r[at] = jet.v;
            for (k, dk) in d.iter_mut().enumerate() {
                dk[at] = jet.g[k];
            }
        }
        (r, d)
    }

    /// `Cavity.track`'s coefficients beyond R at entrance energy `rel`.
    pub fn track_coefficients<const N: usize>(
        &self,
        x: &[Jet<N>; 5],
        rel: &Relativistic,
    ) -> TrackCoefficients<N> {
        let [energy, length, voltage, phase, frequency] = *x;
        let (q, m) = (rel.charge_e, rel.mass_ev);
        let gamma0 = energy / m;
        let igamma2 = gamma0.square().recip();
        let beta0 = (1.0 - igamma2).sqrt();
        let phi = phase * (std::f64::consts::PI / 180.0);
        let delta_energy = voltage * phi.cos() * (-q);
        let k = frequency * (2.0 * std::f64::consts::PI / SPEED_OF_LIGHT);
        let energy_out = energy + delta_energy;
        let gamma1 = energy_out / m;
        let beta1 = (1.0 - gamma1.square().recip()).sqrt();
        let p_scale = energy * beta0 / (energy_out * beta1);
        let p_offset = voltage * beta0 / (energy_out * beta1);
        let (t566, t556, t555) = if delta_energy.v > 0.0 {
            // Cheetah's T566, T556, T555 divide differences that vanish with dγ = γ1 − γ0 by
            // powers of dγ (its numerators are O(dγ), O(dγ²), O(dγ³)), losing up to ~1e-6 in
            // float64 for 150 MeV electrons. With p = βγ the differences factor exactly:
            //   p0³ − p1³ = (γ0 − γ1)(γ0 + γ1)(p0² + p0p1 + p1²)/(p0 + p1),
            //   p1³ + β0(γ0 − γ1³) = (γ0 − γ1)² (γ0 + γ1)(p0γ1 + γ0p1 + p1γ1)/(γ0 (p0 + p1)(p0γ1 + γ0p1)),
            //   2γ0γ1³(β0β1³ − 1) + γ0² + 3γ1² − 2 = (γ0 − γ1)³ (p1(γ0 + γ1)/(p0 + p1) + γ1)/(p0p1 + γ0γ1 − 1),
            //   γ1γ0(β1β0 − 1) + 1 = −(γ0 − γ1)²/(p0p1 + γ0γ1 − 1),
            // so each coefficient is Cheetah's quotient with the powers of dγ cancelled: the same
            // numbers to Cheetah's rounding, exact derivatives (checked at 60 digits in tests).
            let dgamma = voltage / m;
            let (a, b) = (gamma0, gamma1);
            let (p0, p1) = (beta0 * gamma0, beta1 * gamma1);
            let p1_3 = p1.powi(3);
            let sum = p0 + p1;
            let cross = p0 * b + a * p1;
            let pair = p0 * p1 + a * b - 1.0;
            let t566 = length * (a + b) * (p0.square() + p0 * p1 + p1.square())
                / (beta0 * p1_3 * a * sum * 2.0);
            let t556 = beta0 * k * length * dgamma * phi.sin() * (a + b) * (cross + p1 * b)
                / (sum * cross * p1_3);
            let t555 = beta0.square() * k.square() * length * dgamma / 2.0
                * (dgamma * (p1 * (a + b) / sum + b) / (pair * p1_3) * phi.sin().square()
                    + (beta1 * gamma1 * pair).recip() * phi.cos());
            (t566, t556, t555)
        } else {
            (
                length * igamma2 / beta0.powi(3) * 1.5,
                Jet::constant(0.0),
                Jet::constant(0.0),
            )
        };
        TrackCoefficients {
            t566,
            t556,
            t555,
            p_scale,
            p_offset,
            tau_phase: beta0 * k,
            phi,
            energy_out,
        }
    }

    /// The moment-beam corrections at entrance energy `rel` for incoming τ/p moments.
    pub fn corrections(&self, rel: &Relativistic, mu: [f64; 2], cov: [f64; 3]) -> Corrections {
        let x = self.inputs::<10>(rel.energy_ev);
        let c = self.track_coefficients(&x, rel);
        let tau = Jet::variable(mu[0], MU_TAU);
        let p = Jet::variable(mu[1], MU_P);
        let c44 = Jet::variable(cov[0], COV_TAU_TAU);
        let c45 = Jet::variable(cov[1], COV_TAU_P);
        let c55 = Jet::variable(cov[2], COV_P_P);
        Corrections {
            mu_p: p * c.p_scale + c.p_offset * ((c.phi - tau * c.tau_phase).cos() - c.phi.cos()),
            mu_tau_gain: c.t566 * p.square() + c.t556 * tau * p + c.t555 * tau.square(),
            cov_tau: c.t566 * c55.square() + c.t556 * c45 * c55 + c.t555 * c44.square(),
            energy_out: c.energy_out,
        }
    }

    /// The plain-number coefficients for particle tracking, with their gradients in
    /// (E, length, voltage, phase, frequency).
    pub fn particle_coefficients(&self, rel: &Relativistic) -> TrackCoefficients<5> {
        self.track_coefficients(&self.inputs::<5>(rel.energy_ev), rel)
    }

    /// R's derivatives in the order (E, length, voltage, phase, frequency).
    pub fn map_and_derivatives(&self, rel: &Relativistic) -> (Map7, [Map7; 5]) {
        self.map_jets(rel)
    }
}

/// The jet input of a cavity key (for reading a gradient of the corrections).
pub fn key_input(key: Key) -> usize {
    jet_input(key)
}

impl Optics for Cavity {
    key_table!("cavity" {
        Length => length,
        Voltage => voltage,
        Phase => phase,
        Frequency => frequency,
    });
    fn map(&self, rel: &Relativistic) -> Map7 {
        self.map_jets(rel).0
    }
    fn map_derivative(&self, rel: &Relativistic, key: Key) -> Map7 {
        self.map_jets(rel).1[jet_input(key)]
    }
    fn map_energy_derivative(&self, rel: &Relativistic) -> Map7 {
        self.map_jets(rel).1[ENERGY]
    }
    fn couples_planes(&self, _variable: &[Key]) -> bool {
        false
    }
    fn changes_energy(&self) -> bool {
        true
    }
    fn validate(&self) -> std::result::Result<(), (Key, String)> {
        if self.length.is_nan() || self.length <= 0.0 {
            return Err((
                Key::Length,
                format!(
                    "a cavity needs a length > 0 m (its map divides by it), got {}",
                    self.length
                ),
            ));
        }
        Ok(())
    }
}
