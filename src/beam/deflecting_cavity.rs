//! Cheetah 0.8.4's `TransverseDeflectingCavity`: the element, its keys and its config. Cheetah
//! tracks it only on a `ParticleBeam`, with `drift_kick_drift` (Bmad-X), its one tracking method:
//! half an exact drift, an RF kick px += (−q V/P0c) sin φ with the energy change
//! −q V cos φ · k x that goes with it (Panofsky–Wenzel), half a drift, all in the frame of the
//! tilted, misaligned cavity. The particle map lives in
//! [`crate::beam::particles::deflecting_cavity`].
//!
//! **No moment map.** Cheetah 0.8.4 has no transfer map for it (its `_track_beam` asserts a
//! particle beam; `is_skippable` is false with a TODO for a drift-like map), so a moment
//! (parameter) beam cannot be tracked through it there, and here the moment plant refuses it
//! with a config error ([`MOMENT_BEAM_REFUSAL`]) rather than guess a linearisation. The
//! [`Optics`] first-order entries are therefore never evaluated: [`Lattice`] config reading,
//! [`crate::beam::BeamlinePlant::new`], the moment propagation and the particle tracker's
//! `linear`/`second_order` methods all refuse the element before a map is asked for.
//!
//! [`Lattice`]: crate::beam::Lattice
//!
//! Units as Cheetah: `voltage` in V (the physical voltage, the sign for an electron-like charge
//! as Cheetah documents), `phase` in turns (rad / 2π; unlike [`super::cavity`], whose phase is
//! in degrees), `frequency` in Hz. The reference energy is unchanged (Cheetah 0.8.4 returns the
//! incoming energy). `num_steps` is read and kept as Cheetah's key, but Cheetah 0.8.4's
//! `_track_drift_kick_drift` never reads it (one kick whatever its value), and neither does
//! diffmpc.

use super::optics::{key_table, read_length, read_misalignment, Key, Optics};
use super::species::Relativistic;
use super::Map7;
use crate::core::config::ConfigObject;
use crate::error::Result;

/// Why the moment beam refuses the element (config errors quote it).
pub const MOMENT_BEAM_REFUSAL: &str =
    "Cheetah 0.8.4 tracks a transverse deflecting cavity only for particle beams \
     (drift_kick_drift); it has no map for a moment (parameter) beam, and neither has diffmpc: \
     use a particle beam (\"beam\": {\"kind\": \"particles\", ...})";

/// At most this many `num_steps` (a config-sized count; Cheetah does not use it).
pub const MAX_NUM_STEPS: usize = 1_000_000;

#[derive(Debug, Clone, PartialEq)]
pub struct TransverseDeflectingCavity {
    /// m (≥ 0)
    pub length: f64,
    /// V
    pub voltage: f64,
    /// turns (rad / 2π)
    pub phase: f64,
    /// Hz
    pub frequency: f64,
    /// (dx, dy), m
    pub misalignment: [f64; 2],
    /// rad
    pub tilt: f64,
    /// Cheetah's `num_steps` (≥ 1, default 1): kept, not used (module doc).
    pub num_steps: usize,
}

impl TransverseDeflectingCavity {
    pub fn from_config(obj: &mut ConfigObject) -> Result<TransverseDeflectingCavity> {
        let length = read_length(obj)?;
        let voltage = obj.f64_or("voltage", 0.0)?;
        let phase = obj.f64_or("phase", 0.0)?;
        let frequency = obj.f64_or("frequency", 0.0)?;
        let misalignment = read_misalignment(obj)?;
        let tilt = obj.f64_or("tilt", 0.0)?;
        let num_steps = obj.usize_or("num_steps", 1)?;
        if num_steps == 0 || num_steps > MAX_NUM_STEPS {
            return Err(obj.error(
                "num_steps",
                format!("must be in 1..={MAX_NUM_STEPS}, got {num_steps}"),
            ));
        }
        Ok(TransverseDeflectingCavity {
            length,
            voltage,
            phase,
            frequency,
            misalignment,
            tilt,
            num_steps,
        })
    }
}

impl Optics for TransverseDeflectingCavity {
    key_table!("transverse_deflecting_cavity" {
        Length => length,
        Voltage => voltage,
        Phase => phase,
        Frequency => frequency,
        Tilt => tilt,
        MisalignmentX => misalignment[0],
        MisalignmentY => misalignment[1],
    });
    fn map(&self, _rel: &Relativistic) -> Map7 {
        unreachable!("{MOMENT_BEAM_REFUSAL}")
    }
    fn map_derivative(&self, _rel: &Relativistic, _key: Key) -> Map7 {
        unreachable!("{MOMENT_BEAM_REFUSAL}")
    }
    fn map_energy_derivative(&self, _rel: &Relativistic) -> Map7 {
        unreachable!("{MOMENT_BEAM_REFUSAL}")
    }
    fn couples_planes(&self, _variable: &[Key]) -> bool {
        // A tilted cavity mixes x and y; the kick's energy change couples x to p.
        true
    }
    fn validate(&self) -> std::result::Result<(), (Key, String)> {
        if self.length < 0.0 {
            return Err((Key::Length, format!("must be ≥ 0, got {}", self.length)));
        }
        Ok(())
    }
}
