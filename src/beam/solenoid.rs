//! Solenoid (CONVENTIONS §8), k = B0/(2Bρ) in 1/m. With c = cos kL, s = sin kL, s_k = sin(kL)/k
//! the transverse block couples x and y (Larmor rotation); R56 = L/(1 − γ²). Misalignment:
//! R = T(+d) R_body T(−d). s_k = L c1(k²L²) keeps the k → 0 limit (a drift) exact.

use super::body::{stumpff, stumpff_derivative};
use super::optics::{key_table, read_length, read_misalignment, Key, Optics};
use super::species::Relativistic;
use super::transform::{misaligned, misaligned_jvp, misaligned_offset_derivative};
use super::Map7;
use crate::core::config::ConfigObject;
use crate::error::Result;

#[derive(Debug, Clone, PartialEq)]
pub struct Solenoid {
    /// m
    pub length: f64,
    /// 1/m
    pub k: f64,
    /// (dx, dy), m
    pub misalignment: [f64; 2],
}

impl Solenoid {
    pub fn from_config(obj: &mut ConfigObject) -> Result<Solenoid> {
        Ok(Solenoid {
            length: read_length(obj)?,
            k: obj.f64_or("k", 0.0)?,
            misalignment: read_misalignment(obj)?,
        })
    }
}

/// The transverse block from (c, s, s_k, k) and R56; written once so that its tangent below is the
/// same expression under the product rule.
fn solenoid_block(c: f64, s: f64, sk: f64, k: f64, r56: f64) -> Map7 {
    let mut r = Map7::identity();
    let rows = [
        [c * c, c * sk, s * c, s * sk],
        [-k * s * c, c * c, -k * s * s, s * c],
        [-s * c, -s * sk, c * c, c * sk],
        [k * s * s, -s * c, -k * s * c, c * c],
    ];
    for (i, row) in rows.iter().enumerate() {
        for (j, v) in row.iter().enumerate() {
            r[(i, j)] = *v;
        }
    }
    r[(4, 5)] = r56;
    r
}

#[allow(clippy::too_many_arguments)]
fn solenoid_block_jvp(
    c: f64,
    s: f64,
    sk: f64,
    k: f64,
    dc: f64,
    ds: f64,
    dsk: f64,
    dk: f64,
    dr56: f64,
) -> Map7 {
    let mut r = Map7::zeros();
    let cc = 2.0 * c * dc;
    let ss = 2.0 * s * ds;
    let sc = s * dc + ds * c;
    let rows = [
        [cc, dc * sk + c * dsk, sc, ds * sk + s * dsk],
        [-(dk * s * c + k * sc), cc, -(dk * s * s + k * ss), sc],
        [-sc, -(ds * sk + s * dsk), cc, dc * sk + c * dsk],
        [dk * s * s + k * ss, -sc, -(dk * s * c + k * sc), cc],
    ];
    for (i, row) in rows.iter().enumerate() {
        for (j, v) in row.iter().enumerate() {
            r[(i, j)] = *v;
        }
    }
    r[(4, 5)] = dr56;
    r
}

fn body(s: &Solenoid, rel: &Relativistic) -> Map7 {
    let st = stumpff((s.k * s.length).powi(2));
    let c = st[0];
    let sk = s.length * st[1];
    solenoid_block(
        c,
        s.k * sk,
        sk,
        s.k,
        s.length / (1.0 - rel.gamma * rel.gamma),
    )
}

pub fn solenoid_map(s: &Solenoid, rel: &Relativistic) -> Map7 {
    let [dx, dy] = s.misalignment;
    misaligned(&body(s, rel), dx, dy)
}

pub fn solenoid_map_derivative(s: &Solenoid, rel: &Relativistic, key: Key) -> Map7 {
    let [dx, dy] = s.misalignment;
    match key {
        Key::Length | Key::K => {
            let (d_length, dk) = if key == Key::Length {
                (1.0, 0.0)
            } else {
                (0.0, 1.0)
            };
            let (k, l) = (s.k, s.length);
            let phase = k * l;
            let st = stumpff(phase * phase);
            let dst = stumpff_derivative(&st);
            let c = st[0];
            let sk = l * st[1];
            let sin = k * sk;
            let d_phase = dk * l + k * d_length;
            let dc = -sin * d_phase;
            let ds = c * d_phase;
            let dsk = d_length * st[1] + l * dst[1] * 2.0 * phase * d_phase;
            let d_body = solenoid_block_jvp(
                c,
                sin,
                sk,
                k,
                dc,
                ds,
                dsk,
                dk,
                d_length / (1.0 - rel.gamma * rel.gamma),
            );
            misaligned_jvp(&d_body, dx, dy)
        }
        Key::MisalignmentX | Key::MisalignmentY => {
            misaligned_offset_derivative(&body(s, rel), usize::from(key == Key::MisalignmentY))
        }
        other => unreachable!("a solenoid has no key {}", other.name()),
    }
}

impl Optics for Solenoid {
    key_table!("solenoid" {
        Length => length,
        K => k,
        MisalignmentX => misalignment[0],
        MisalignmentY => misalignment[1],
    });
    fn map(&self, rel: &Relativistic) -> Map7 {
        solenoid_map(self, rel)
    }
    fn map_derivative(&self, rel: &Relativistic, key: Key) -> Map7 {
        solenoid_map_derivative(self, rel, key)
    }
    fn map_energy_derivative(&self, rel: &Relativistic) -> Map7 {
        // Only R56 = L/(1 − γ²) reads the energy; the misalignment shifts do not touch τ's row.
        let g2 = rel.gamma * rel.gamma;
        let mut d_body = Map7::zeros();
        d_body[(4, 5)] =
            self.length * 2.0 * rel.gamma * rel.energy_tangent().gamma / ((1.0 - g2) * (1.0 - g2));
        let [dx, dy] = self.misalignment;
        misaligned_jvp(&d_body, dx, dy)
    }
    fn couples_planes(&self, variable: &[Key]) -> bool {
        self.k != 0.0 || variable.contains(&Key::K)
    }
}
