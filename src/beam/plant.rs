//! The beamline as a static plant (paper §VI, SPEC §3): nx = 0 and y = h(u; θ), with u and θ any
//! element or beam keys and y any moments at read-out points. `step_vjp` and `step_jvp` are exact:
//! the propagation's reverse/forward sweeps ([`super::engine`]) composed with each element's map
//! derivative and the beam moments' derivative. `step_jvp_vjp` (the second-order rule the MPC's
//! excitation term uses) is exact too: forward-over-reverse through the moments
//! ([`super::second_order`]). A line with a cavity (the reference energy changes along it) runs
//! the full 7-D propagation with the energy carried instead ([`super::tracking`]), with its own
//! reverse and forward sweeps (and no exact second-order rule yet). So does a line whose entrance
//! energy is a path (`beam.energy_ev` an input or parameter): every cache of the fast planes
//! (frames, memos, record linearisations, the record batch) holds maps built at one energy, and
//! that propagation keeps none; the entrance energy's cotangent/tangent is the path's derivative.

use serde_json::Value;

use super::engine::Engine;
use super::lattice::{Lattice, Path};
use super::moments::{beam_moments, beam_moments_derivative, beam_moments_vjp, Beam, BeamKey};
use super::optics::Key;
use super::second_order::{hessian_vector, Chain, VariedMaps};
use super::tracking;
use super::{Map7, Vec7};
use crate::core::plant::{Dims, Plant};
use crate::error::{Error, Result};

/// Where a varied value comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Source {
    Input(usize),
    Parameter(usize),
}

impl Source {
    fn read(self, u: &[f64], theta: &[f64]) -> f64 {
        match self {
            Source::Input(i) => u[i],
            Source::Parameter(i) => theta[i],
        }
    }

    fn name(self) -> String {
        match self {
            Source::Input(i) => format!("u[{i}]"),
            Source::Parameter(i) => format!("theta[{i}]"),
        }
    }
}

/// An element with at least one varied key.
#[derive(Debug, Clone)]
struct Slot {
    element: usize,
    keys: Vec<(Key, Source)>,
}

/// How the runtime beam is checked when beam keys vary.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum BeamCheck {
    /// No correlation is set or varied: positive definite iff every sigma is non-zero; sigmas
    /// must stay > 0 as in the config.
    Sigmas,
    /// Correlations present: a Cholesky per call.
    Cholesky,
}

#[derive(Debug, Clone)]
enum Propagation {
    /// (x, px, p) and (y, py) planes.
    Planes(Engine<3, 2>),
    /// One (x, px, y, py, p) plane (tilted magnets or solenoids).
    Coupled(Engine<5, 0>),
    /// Full 7-D moments with the reference energy carried (a line with a cavity, or the
    /// entrance energy a path): no frames, memos or record linearisations; every call
    /// propagates.
    Energy,
}

/// Every use sits behind a check that the propagation is not [`Propagation::Energy`].
macro_rules! with_engine {
    ($prop:expr, $e:ident => $body:expr) => {
        match $prop {
            Propagation::Planes($e) => $body,
            Propagation::Coupled($e) => $body,
            Propagation::Energy => unreachable!("the energy-carrying propagation has no engine"),
        }
    };
}

/// The `"kind": "beamline"` plant.
#[derive(Debug, Clone)]
pub struct BeamlinePlant {
    lattice: Lattice,
    dims: Dims,
    nominal_input: Vec<f64>,
    nominal_theta: Vec<f64>,
    slots: Vec<Slot>,
    /// The source of every element key, slot by slot (the order of the engine's element keys).
    element_sources: Vec<Source>,
    beam_keys: Vec<(BeamKey, Source)>,
    /// The source of `beam.energy_ev`, when it is a path.
    energy: Option<Source>,
    beam_check: BeamCheck,
    propagation: Propagation,
    /// The propagation as the second-order rule walks it (fixed runs multiplied once).
    chain: Chain,
    /// Whether records seen again are linearised (see [`BeamlinePlant::set_record_linearisation`]).
    linearise: bool,
    /// Per element key: every one (a full VJP), or those read from θ (a θ-only VJP).
    every_pair: Vec<bool>,
    theta_pairs: Vec<bool>,
    /// The record linearisation the last call was served by, loaded with that call's beam, and
    /// that call's (u, θ): a VJP at the point just evaluated (every estimator iteration) skips
    /// the lookup and the beam checks. Cleared by anything that changes the engine's records.
    last_linearised: Option<usize>,
    last_call: Vec<f64>,
    /// The record batch ([`Plant::batch_prepare`]): whether one is prepared, the beam it was
    /// last evaluated for (θ's beam keys written into the config's beam) and that θ.
    batch_ready: bool,
    batch_beam: Beam,
    batch_theta: Option<Vec<f64>>,
    // Scratch, sized once.
    key: Vec<f64>,
    /// This call's element-key values; their bars on the linearised path.
    element_values: Vec<f64>,
    pair_bars: Vec<f64>,
    /// One slot's varied values; one slot's key bars.
    values: Vec<f64>,
    bars: Vec<f64>,
    r_dots: Vec<Option<Map7>>,
    derivatives: Vec<Map7>,
    unit: Vec<f64>,
}

impl BeamlinePlant {
    pub fn from_config(config: &Value) -> Result<BeamlinePlant> {
        BeamlinePlant::new(Lattice::from_config(config)?)
    }

    pub fn new(lattice: Lattice) -> Result<BeamlinePlant> {
        if lattice.particle_beam.is_some() {
            return Err(Error::InvalidArgument(
                "beamline: beam.kind is \"particles\": that is the particle plant (beam::particles::plant::ParticlePlant, or beam::plant_from_config)".into(),
            ));
        }
        lattice.check_moment_maps()?;
        let nominal_input: Vec<f64> = lattice.inputs.iter().map(|p| lattice.get(p)).collect();
        let nominal_theta: Vec<f64> = lattice.parameters.iter().map(|p| lattice.get(p)).collect();
        let sources = lattice
            .inputs
            .iter()
            .enumerate()
            .map(|(i, p)| (*p, Source::Input(i)))
            .chain(
                lattice
                    .parameters
                    .iter()
                    .enumerate()
                    .map(|(i, p)| (*p, Source::Parameter(i))),
            );
        let mut slots: Vec<Slot> = vec![];
        let mut slot_of = vec![None; lattice.elements.len()];
        let mut beam_keys = vec![];
        let mut energy = None;
        for (path, source) in sources {
            match path {
                Path::Element { index, key } => {
                    let slot = *slot_of[index].get_or_insert_with(|| {
                        slots.push(Slot {
                            element: index,
                            keys: vec![],
                        });
                        slots.len() - 1
                    });
                    slots[slot].keys.push((key, source));
                }
                Path::Beam(key) => beam_keys.push((key, source)),
                Path::Energy => energy = Some(source),
            }
        }
        let coupled = lattice.elements.iter().enumerate().any(|(e, named)| {
            let varied: Vec<Key> = slot_of[e]
                .map(|s| slots[s].keys.iter().map(|(k, _)| *k).collect())
                .unwrap_or_default();
            named.element.optics().couples_planes(&varied)
        });
        let n = slots.len();
        let slot_keys: Vec<usize> = slots.iter().map(|s| s.keys.len()).collect();
        let key_len = lattice.inputs.len() + lattice.parameters.len();
        let mut propagation = if lattice.changes_energy() || energy.is_some() {
            Propagation::Energy
        } else if coupled {
            Propagation::Coupled(Engine::new(
                &lattice,
                &slot_of,
                &slot_keys,
                key_len,
                [0, 1, 2, 3, 5],
                [],
            )?)
        } else {
            Propagation::Planes(Engine::new(
                &lattice,
                &slot_of,
                &slot_keys,
                key_len,
                [0, 1, 5],
                [2, 3],
            )?)
        };
        let beam_check = if lattice.beam.is_diagonal()
            && beam_keys
                .iter()
                .all(|(k, _)| !matches!(k, BeamKey::Cov(..)))
        {
            BeamCheck::Sigmas
        } else {
            BeamCheck::Cholesky
        };
        let (mu, cov) = beam_moments(&lattice.beam);
        if !matches!(propagation, Propagation::Energy) {
            with_engine!(&mut propagation, e => e.load_beam_everywhere(&mu, &cov));
        }
        let chain = Chain::new(&lattice, &slot_of);
        let pairs: usize = slots.iter().map(|s| s.keys.len()).sum();
        Ok(BeamlinePlant {
            dims: Dims {
                nx: 0,
                nu: lattice.inputs.len(),
                ny: lattice.measurements.len(),
                ntheta: lattice.parameters.len(),
            },
            nominal_input,
            nominal_theta,
            beam_check,
            key: Vec::with_capacity(key_len),
            linearise: lattice.record_linearisation,
            every_pair: vec![true; pairs],
            theta_pairs: slots
                .iter()
                .flat_map(|s| s.keys.iter())
                .map(|&(_, source)| matches!(source, Source::Parameter(_)))
                .collect(),
            last_linearised: None,
            last_call: Vec::with_capacity(key_len),
            batch_ready: false,
            batch_beam: lattice.beam.clone(),
            batch_theta: None,
            element_values: Vec::with_capacity(pairs),
            pair_bars: vec![0.0; pairs],
            element_sources: slots
                .iter()
                .flat_map(|s| s.keys.iter().map(|&(_, source)| source))
                .collect(),
            values: Vec::with_capacity(slot_keys.iter().copied().max().unwrap_or(0)),
            bars: vec![0.0; slot_keys.iter().copied().max().unwrap_or(0)],
            r_dots: vec![None; n],
            derivatives: vec![Map7::zeros(); pairs],
            unit: vec![0.0; lattice.measurements.len()],
            slots,
            beam_keys,
            energy,
            propagation,
            chain,
            lattice,
        })
    }

    /// The lattice at the values of the last propagated call (a call served by a record
    /// linearisation writes only the beam keys).
    pub fn lattice(&self) -> &Lattice {
        &self.lattice
    }

    /// Whether element-key values propagated a second time are kept as record linearisations
    /// (on by default). Off, every call runs the propagation, whose results do not depend on
    /// what was evaluated before, bit for bit; kept linearisations are dropped.
    pub fn set_record_linearisation(&mut self, on: bool) {
        self.linearise = on;
        self.last_linearised = None;
        if !on {
            self.batch_ready = false;
        }
        if !on && !self.carries_energy() {
            with_engine!(&mut self.propagation, e => e.drop_records());
        }
    }

    /// How many record linearisations are kept (see [`super::records`]); for tests and
    /// benchmarks.
    pub fn linearised_records(&self) -> usize {
        if self.carries_energy() {
            return 0;
        }
        with_engine!(&self.propagation, e => e.records_kept())
    }

    /// `"Q1.k1"`, … in input order.
    pub fn input_names(&self) -> Vec<String> {
        self.lattice
            .inputs
            .iter()
            .map(|p| self.lattice.path_name(p))
            .collect()
    }

    pub fn parameter_names(&self) -> Vec<String> {
        self.lattice
            .parameters
            .iter()
            .map(|p| self.lattice.path_name(p))
            .collect()
    }

    /// Whether the propagation carries the reference energy (the line has a cavity, or
    /// `beam.energy_ev` is a path).
    pub fn carries_energy(&self) -> bool {
        matches!(self.propagation, Propagation::Energy)
    }

    /// Writes u and θ into the lattice, checks the varied elements and the beam, and runs the
    /// energy-carrying propagation up to the last read element.
    fn track_energy(&mut self, u: &[f64], theta: &[f64]) -> Result<tracking::Tracked> {
        for slot in &self.slots {
            let named = &mut self.lattice.elements[slot.element];
            let optics = named.element.optics_mut();
            for &(key, source) in &slot.keys {
                optics.set(key, source.read(u, theta));
            }
            if let Err((key, why)) = optics.validate() {
                return Err(Error::InvalidArgument(format!(
                    "beamline: {}.{}: {why}",
                    named.name,
                    key.name()
                )));
            }
        }
        for &(key, source) in &self.beam_keys {
            self.lattice.beam.set(key, source.read(u, theta));
        }
        self.check_beam()?;
        if let Some(source) = self.energy {
            self.lattice
                .set_energy(source.read(u, theta))
                .map_err(|e| Error::InvalidArgument(format!("{e} ({})", source.name())))?;
        }
        let count = 1 + self
            .lattice
            .measurements
            .iter()
            .map(|m| m.element)
            .max()
            .expect("a plant has measurements");
        let (mu, cov) = beam_moments(&self.lattice.beam);
        tracking::forward(&self.lattice, count, mu, cov)
    }

    /// [`Plant::step_vjp`] on the energy-carrying propagation.
    fn energy_vjp(
        &mut self,
        t: &tracking::Tracked,
        y_bar: &[f64],
        u_bar: &mut [f64],
        theta_bar: &mut [f64],
    ) -> Result<()> {
        u_bar.fill(0.0);
        theta_bar.fill(0.0);
        let n = self.lattice.elements.len();
        let mut keys = vec![vec![]; n];
        let mut bars = vec![vec![]; n];
        for slot in &self.slots {
            keys[slot.element] = slot.keys.iter().map(|&(k, _)| k).collect();
            bars[slot.element] = vec![0.0; slot.keys.len()];
        }
        let (mu_bar, cov_bar, energy_bar) =
            tracking::reverse_with_energy(&self.lattice, t, y_bar, &keys, &mut bars)?;
        let beam_bar = (mu_bar, cov_bar);
        if let Some(source) = self.energy {
            write(source, energy_bar, u_bar, theta_bar);
        }
        for slot in &self.slots {
            for (&(_, source), &bar) in slot.keys.iter().zip(&bars[slot.element]) {
                write(source, bar, u_bar, theta_bar);
            }
        }
        for &(key, source) in &self.beam_keys {
            let bar = beam_moments_vjp(&self.lattice.beam, &beam_bar.0, &beam_bar.1, key);
            write(source, bar, u_bar, theta_bar);
        }
        Ok(())
    }

    /// Whether the propagation runs as separate (x, px, p) and (y, py) planes.
    pub fn planes_decoupled(&self) -> bool {
        matches!(self.propagation, Propagation::Planes(_))
    }

    fn path_of(&self, source: Source) -> String {
        let path = match source {
            Source::Input(i) => &self.lattice.inputs[i],
            Source::Parameter(i) => &self.lattice.parameters[i],
        };
        self.lattice.path_name(path)
    }

    /// The record linearisation holding this call's element-key values, with this call's beam
    /// written, checked and loaded into it; `None` when no linearisation holds them (then
    /// [`BeamlinePlant::prepare`] runs the propagation). The elements themselves are not written:
    /// nothing on this path reads them.
    fn linearised(&mut self, u: &[f64], theta: &[f64]) -> Result<Option<usize>> {
        if self.carries_energy() {
            return Ok(None);
        }
        if let Some(record) = self.last_linearised {
            let same =
                |a: &[f64], b: &[f64]| a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits());
            let (last_u, last_theta) = self.last_call.split_at(u.len());
            if same(last_u, u) && same(last_theta, theta) {
                return Ok(Some(record));
            }
        }
        self.last_linearised = None;
        self.element_values.clear();
        self.element_values
            .extend(self.element_sources.iter().map(|s| s.read(u, theta)));
        let Some(record) = with_engine!(&self.propagation, e => e.record(&self.element_values))
        else {
            return Ok(None);
        };
        for &(key, source) in &self.beam_keys {
            self.lattice.beam.set(key, source.read(u, theta));
        }
        self.check_beam()?;
        let (mu, cov) = beam_moments(&self.lattice.beam);
        with_engine!(&mut self.propagation, e => e.load_record_beam(&mu, &cov));
        self.last_linearised = Some(record);
        self.last_call.clear();
        self.last_call.extend_from_slice(u);
        self.last_call.extend_from_slice(theta);
        Ok(Some(record))
    }

    /// Screen misalignments off the centroid readings (constants: no derivative changes).
    fn subtract_offsets(&self, y: &mut [f64]) {
        for (out, m) in y.iter_mut().zip(&self.lattice.measurements) {
            if m.offset != 0.0 {
                *out -= m.offset;
            }
        }
    }

    /// The runtime beam's sizes and covariance, when beam keys vary.
    fn check_beam(&self) -> Result<()> {
        self.check_beam_of(&self.lattice.beam)
    }

    /// [`BeamlinePlant::check_beam`] of a beam held elsewhere (the record batch's).
    fn check_beam_of(&self, beam: &Beam) -> Result<()> {
        if self.beam_keys.is_empty() {
            return Ok(());
        }
        for &(key, source) in &self.beam_keys {
            let value = beam.get(key);
            if matches!(key, BeamKey::Sigma(_)) && (value.is_nan() || value <= 0.0) {
                return Err(Error::InvalidArgument(format!(
                    "beamline: {} ({}) = {value}: a beam size must be > 0",
                    source.name(),
                    self.path_of(source)
                )));
            }
        }
        if self.beam_check == BeamCheck::Cholesky {
            beam.check_positive_definite()
                .map_err(|why| Error::InvalidArgument(format!("beamline: beam: {why}")))?;
        }
        Ok(())
    }

    /// Writes u and θ into the varied elements and the beam and returns the frame holding the
    /// forward pass at (u, θ): a kept one, or a new one (maps rebuilt, propagation run). A new
    /// one whose element-key values were propagated before (with another beam) is also kept as
    /// a record linearisation.
    fn prepare(&mut self, u: &[f64], theta: &[f64]) -> Result<usize> {
        // It writes the beam and may replace kept linearisations.
        self.last_linearised = None;
        // The element and beam values are written even on a hit: the derivatives read them.
        for slot in &self.slots {
            let optics = self.lattice.elements[slot.element].element.optics_mut();
            for &(key, source) in &slot.keys {
                optics.set(key, source.read(u, theta));
            }
        }
        for &(key, source) in &self.beam_keys {
            self.lattice.beam.set(key, source.read(u, theta));
        }
        self.key.clear();
        self.key.extend_from_slice(u);
        self.key.extend_from_slice(theta);
        if let Some(frame) = with_engine!(&self.propagation, e => e.find(&self.key)) {
            return Ok(frame);
        }
        let frame = with_engine!(&mut self.propagation, e => e.claim());
        for (s, slot) in self.slots.iter().enumerate() {
            let named = &self.lattice.elements[slot.element];
            let optics = named.element.optics();
            if let Err((key, why)) = optics.validate() {
                return Err(Error::InvalidArgument(format!(
                    "beamline: {}.{}: {why}",
                    named.name,
                    key.name()
                )));
            }
            self.values.clear();
            self.values
                .extend(slot.keys.iter().map(|&(_, source)| source.read(u, theta)));
            let rel = &self.lattice.rel;
            with_engine!(&mut self.propagation, e => {
                e.load_variable_memo(frame, s, &self.values, || optics.map(rel));
            });
        }
        if !self.beam_keys.is_empty() {
            self.check_beam()?;
            let (mu, cov) = beam_moments(&self.lattice.beam);
            with_engine!(&mut self.propagation, e => e.load_beam(frame, &mu, &cov));
        }
        with_engine!(&mut self.propagation, e => {
            e.forward(frame);
            e.commit(frame, &self.key);
        });
        self.element_values.clear();
        self.element_values
            .extend(self.element_sources.iter().map(|s| s.read(u, theta)));
        if self.linearise
            && with_engine!(&mut self.propagation, e => e.sighted(&self.element_values))
        {
            self.fill_derivatives();
            with_engine!(&mut self.propagation, e => {
                e.linearise(frame, &self.element_values, &self.derivatives)
            });
        }
        Ok(frame)
    }

    /// `self.derivatives[k]` = dR/d(element key k) at the elements' current values.
    fn fill_derivatives(&mut self) {
        let rel = self.lattice.rel;
        let mut pair = 0;
        for slot in &self.slots {
            let optics = self.lattice.elements[slot.element].element.optics();
            for &(key, _) in &slot.keys {
                self.derivatives[pair] = optics.map_derivative(&rel, key);
                pair += 1;
            }
        }
    }

    /// One reverse sweep of `frame` from ȳ; uses `self.derivatives` when `precomputed`, else
    /// evaluates each map derivative on the fly.
    fn reverse(
        &mut self,
        frame: usize,
        y_bar: &[f64],
        u_bar: &mut [f64],
        theta_bar: &mut [f64],
        precomputed: bool,
    ) -> Result<()> {
        u_bar.fill(0.0);
        theta_bar.fill(0.0);
        let beam_bar = with_engine!(&mut self.propagation, e => e.backward(frame, y_bar))?;
        let rel = self.lattice.rel;
        let mut pair = 0;
        for (s, slot) in self.slots.iter().enumerate() {
            let optics = self.lattice.elements[slot.element].element.optics();
            let n = slot.keys.len();
            if precomputed {
                for (k, &(_, source)) in slot.keys.iter().enumerate() {
                    let d = &self.derivatives[pair + k];
                    let bar = with_engine!(&self.propagation, e => e.slot_vjp(s, d));
                    write(source, bar, u_bar, theta_bar);
                }
            } else {
                // The element's values are those of this call (written by `prepare`).
                self.values.clear();
                self.values
                    .extend(slot.keys.iter().map(|&(key, _)| optics.get(key)));
                let keys = &slot.keys;
                with_engine!(&mut self.propagation, e => e.slot_vjp_memo(
                    frame,
                    s,
                    &self.values,
                    |k| optics.map_derivative(&rel, keys[k].0),
                    &mut self.bars[..n],
                ));
                for (k, &(_, source)) in slot.keys.iter().enumerate() {
                    write(source, self.bars[k], u_bar, theta_bar);
                }
            }
            pair += n;
        }
        for &(key, source) in &self.beam_keys {
            let bar = beam_moments_vjp(&self.lattice.beam, &beam_bar.0, &beam_bar.1, key);
            write(source, bar, u_bar, theta_bar);
        }
        Ok(())
    }

    /// [`Plant::step_vjp`]; with `theta_only`, a record linearisation skips the sensitivities
    /// of the element keys that are inputs (ū is then left at zero).
    fn vjp(
        &mut self,
        u: &[f64],
        theta: &[f64],
        y_bar: &[f64],
        theta_only: bool,
        u_bar: &mut [f64],
        theta_bar: &mut [f64],
    ) -> Result<()> {
        if let Some(record) = self.linearised(u, theta)? {
            u_bar.fill(0.0);
            theta_bar.fill(0.0);
            let wanted = if theta_only {
                &self.theta_pairs
            } else {
                &self.every_pair
            };
            let mut beam_bar = (Vec7::zeros(), Map7::zeros());
            with_engine!(&self.propagation, e => {
                e.record_vjp(record, y_bar, wanted, &mut self.pair_bars, &mut beam_bar)
            })?;
            for (&source, &bar) in self.element_sources.iter().zip(&self.pair_bars) {
                write(source, bar, u_bar, theta_bar);
            }
            for &(key, source) in &self.beam_keys {
                let bar = beam_moments_vjp(&self.lattice.beam, &beam_bar.0, &beam_bar.1, key);
                write(source, bar, u_bar, theta_bar);
            }
            return Ok(());
        }
        if self.carries_energy() {
            let t = self.track_energy(u, theta)?;
            return self.energy_vjp(&t, y_bar, u_bar, theta_bar);
        }
        let frame = self.prepare(u, theta)?;
        self.reverse(frame, y_bar, u_bar, theta_bar, false)
    }

    /// Whether a record batch can serve these parameters: θ only beam keys (then every map of a
    /// record is fixed by its u), and no beam key an input (then the incoming beam is one for
    /// every record). Off when record linearisations are (their promise: every call propagates).
    fn batchable(&self) -> bool {
        // A line with a cavity has no engine (and no record linearisations) to batch.
        !self.carries_energy()
            && self.linearise
            && self
                .element_sources
                .iter()
                .all(|s| matches!(s, Source::Input(_)))
            && self
                .beam_keys
                .iter()
                .all(|(_, s)| matches!(s, Source::Parameter(_)))
    }

    /// [`Plant::batch_prepare`]: each record's linearisation, from the engine's cache or built
    /// now (one propagation at (u, θ)), copied into the batch.
    fn prepare_batch(&mut self, inputs: &[&[f64]], theta: &[f64]) -> Result<bool> {
        self.batch_ready = false;
        self.batch_theta = None;
        if !self.batchable() {
            return Ok(false);
        }
        with_engine!(&mut self.propagation, e => e.batch_clear());
        let ny = self.dims.ny;
        let mut values = Vec::with_capacity(self.element_sources.len());
        for u in inputs {
            values.clear();
            values.extend(self.element_sources.iter().map(|s| s.read(u, theta)));
            let found = with_engine!(&self.propagation, e => e.record(&values));
            let record = match found {
                Some(record) => record,
                None => {
                    // `prepare` writes this record's values into the elements, which
                    // `fill_derivatives` reads.
                    let frame = self.prepare(u, theta)?;
                    match with_engine!(&self.propagation, e => e.record(&values)) {
                        Some(record) => record,
                        None => {
                            self.fill_derivatives();
                            with_engine!(&mut self.propagation, e => {
                                e.linearise(frame, &values, &self.derivatives);
                                e.record(&values).expect("a record just linearised")
                            })
                        }
                    }
                }
            };
            with_engine!(&mut self.propagation, e => e.batch_push(record, ny));
        }
        self.batch_ready = true;
        Ok(true)
    }

    /// [`BeamlinePlant::batch_beam_at`], and the batch's outputs evaluated there (the reverse
    /// rules read their sizes).
    fn batch_evaluated_at(&mut self, theta: &[f64]) -> Result<()> {
        self.batch_beam_at(theta)?;
        if !with_engine!(&self.propagation, e => e.batch_evaluated()) {
            let n = with_engine!(&self.propagation, e => e.batch_len());
            let mut y = vec![0.0; n * self.dims.ny];
            with_engine!(&mut self.propagation, e => e.batch_outputs(&mut y));
        }
        Ok(())
    }

    /// Writes θ's beam keys into the batch's beam, checks it and loads it (once per θ: the
    /// forward and the VJP of one iteration share it).
    fn batch_beam_at(&mut self, theta: &[f64]) -> Result<()> {
        if !self.batch_ready {
            return Err(Error::InvalidArgument(
                "beamline: no record batch is prepared (batch_prepare first)".into(),
            ));
        }
        let same = self.batch_theta.as_ref().is_some_and(|last| {
            last.iter()
                .zip(theta)
                .all(|(a, b)| a.to_bits() == b.to_bits())
        });
        if same {
            return Ok(());
        }
        self.batch_theta = None;
        for &(key, source) in &self.beam_keys {
            self.batch_beam.set(key, source.read(&[], theta));
        }
        self.check_beam_of(&self.batch_beam)?;
        let (mu, cov) = beam_moments(&self.batch_beam);
        with_engine!(&mut self.propagation, e => e.batch_load_beam(&mu, &cov));
        self.batch_theta = Some(theta.to_vec());
        Ok(())
    }

    /// The Jacobians dy/du (ny × nu) and dy/dθ (ny × ntheta), row-major: one forward pass, the
    /// element derivatives once, then one reverse sweep per measurement.
    pub fn jacobian(
        &mut self,
        u: &[f64],
        theta: &[f64],
        j_u: &mut [f64],
        j_theta: &mut [f64],
    ) -> Result<()> {
        let Dims { nu, ny, ntheta, .. } = self.dims;
        if self.carries_energy() {
            let t = self.track_energy(u, theta)?;
            let mut unit = vec![0.0; ny];
            for i in 0..ny {
                unit.fill(0.0);
                unit[i] = 1.0;
                self.energy_vjp(
                    &t,
                    &unit,
                    &mut j_u[i * nu..(i + 1) * nu],
                    &mut j_theta[i * ntheta..(i + 1) * ntheta],
                )?;
            }
            return Ok(());
        }
        let frame = self.prepare(u, theta)?;
        self.fill_derivatives();
        let mut unit = std::mem::take(&mut self.unit);
        for i in 0..ny {
            unit.fill(0.0);
            unit[i] = 1.0;
            let result = self.reverse(
                frame,
                &unit,
                &mut j_u[i * nu..(i + 1) * nu],
                &mut j_theta[i * ntheta..(i + 1) * ntheta],
                true,
            );
            if result.is_err() {
                self.unit = unit;
                return result;
            }
        }
        self.unit = unit;
        Ok(())
    }
}

impl BeamlinePlant {
    /// [`Plant::step_jvp_vjp`]: ∇_(u,θ) ⟨c, ∂h·t⟩, hand-derived (see [`super::second_order`]).
    /// Exact wherever the tangent moves only beam keys and element keys whose maps have a second
    /// derivative (quadrupole k1, drift and corrector keys); another element key moved by the
    /// tangent is `Unsupported` (the excitation term then falls back to differences of VJPs).
    /// It writes (u, θ) into the lattice as a propagated call does, and leaves the engine's
    /// frames and record linearisations alone.
    #[allow(clippy::too_many_arguments)]
    fn second_order_rule(
        &mut self,
        u: &[f64],
        theta: &[f64],
        u_dot: &[f64],
        theta_dot: &[f64],
        c: &[f64],
        u_bar: &mut [f64],
        theta_bar: &mut [f64],
    ) -> Result<()> {
        if matches!(self.propagation, Propagation::Energy) {
            // The rule multiplies fixed-energy maps; a cavity's energy change, or a varied
            // entrance energy, is not in it.
            return Err(Error::Unsupported(
                "beamline: the exact second-order rule of a line whose energy changes (a cavity) \
                 or is a path (beam.energy_ev) is not derived"
                    .into(),
            ));
        }
        // A record linearisation's cache hit reads the lattice's beam: it must be reloaded.
        self.last_linearised = None;
        for slot in &self.slots {
            let optics = self.lattice.elements[slot.element].element.optics_mut();
            for &(key, source) in &slot.keys {
                optics.set(key, source.read(u, theta));
            }
        }
        for &(key, source) in &self.beam_keys {
            self.lattice.beam.set(key, source.read(u, theta));
        }
        self.check_beam()?;
        let rel = self.lattice.rel;
        let mut varied = Vec::with_capacity(self.slots.len());
        for slot in &self.slots {
            let named = &self.lattice.elements[slot.element];
            let optics = named.element.optics();
            if let Err((key, why)) = optics.validate() {
                return Err(Error::InvalidArgument(format!(
                    "beamline: {}.{}: {why}",
                    named.name,
                    key.name()
                )));
            }
            let derivatives: Vec<Map7> = slot
                .keys
                .iter()
                .map(|&(key, _)| optics.map_derivative(&rel, key))
                .collect();
            let dots: Vec<(usize, Key, f64)> = slot
                .keys
                .iter()
                .enumerate()
                .map(|(k, &(key, source))| (k, key, source.read(u_dot, theta_dot)))
                .filter(|&(_, _, dot)| dot != 0.0)
                .collect();
            let tangent = if dots.is_empty() {
                None
            } else {
                let r_dot = dots.iter().fold(Map7::zeros(), |acc, &(k, _, dot)| {
                    acc + derivatives[k] * dot
                });
                let mut second = Vec::with_capacity(slot.keys.len());
                for &(a, _) in &slot.keys {
                    let mut acc = Map7::zeros();
                    for &(_, b, dot) in &dots {
                        let Some(d2) = optics.map_second_derivative(&rel, a, b) else {
                            return Err(Error::Unsupported(format!(
                                "beamline: {}: no second derivative of its map with respect to ({}, {}) \
                                 (step_jvp_vjp along that key)",
                                named.name,
                                a.name(),
                                b.name()
                            )));
                        };
                        acc += d2 * dot;
                    }
                    second.push(acc);
                }
                Some((r_dot, second))
            };
            varied.push(VariedMaps {
                map: optics.map(&rel),
                derivatives,
                tangent,
            });
        }
        let beam = beam_moments(&self.lattice.beam);
        let mut beam_dot = (Vec7::zeros(), Map7::zeros());
        for &(key, source) in &self.beam_keys {
            let dot = source.read(u_dot, theta_dot);
            if dot != 0.0 {
                let (mu, cov) = beam_moments_derivative(&self.lattice.beam, key);
                beam_dot.0 += mu * dot;
                beam_dot.1 += cov * dot;
            }
        }
        let result = hessian_vector(&self.chain, &self.lattice, &varied, beam, beam_dot, c);
        u_bar.fill(0.0);
        theta_bar.fill(0.0);
        for (slot, bars) in self.slots.iter().zip(&result.key_bar_dots) {
            for (&(_, source), &bar) in slot.keys.iter().zip(bars) {
                write(source, bar, u_bar, theta_bar);
            }
        }
        // The tangent of `beam_moments_vjp`.
        let ((_, cov_bar), (mu_bar_dot, cov_bar_dot)) = (result.beam_bar, result.beam_bar_dot);
        for &(key, source) in &self.beam_keys {
            let bar = match key {
                BeamKey::Mu(i) => mu_bar_dot[i],
                BeamKey::Sigma(i) => {
                    let sigma_dot = source.read(u_dot, theta_dot);
                    2.0 * sigma_dot * cov_bar[(i, i)]
                        + 2.0 * self.lattice.beam.sigma[i] * cov_bar_dot[(i, i)]
                }
                BeamKey::Cov(i, j) => cov_bar_dot[(i, j)] + cov_bar_dot[(j, i)],
            };
            write(source, bar, u_bar, theta_bar);
        }
        Ok(())
    }
}

fn write(source: Source, value: f64, u_bar: &mut [f64], theta_bar: &mut [f64]) {
    match source {
        Source::Input(i) => u_bar[i] = value,
        Source::Parameter(i) => theta_bar[i] = value,
    }
}

impl Plant for BeamlinePlant {
    fn kind(&self) -> &'static str {
        "beamline"
    }

    fn dims(&self) -> Dims {
        self.dims
    }

    fn nominal_input(&self) -> Vec<f64> {
        self.nominal_input.clone()
    }

    fn nominal_theta(&self) -> Vec<f64> {
        self.nominal_theta.clone()
    }

    fn initial_state(&mut self) -> Result<Vec<f64>> {
        Ok(vec![])
    }

    fn step(
        &mut self,
        _x: &[f64],
        u: &[f64],
        theta: &[f64],
        _x_next: &mut [f64],
        y: &mut [f64],
    ) -> Result<()> {
        if let Some(record) = self.linearised(u, theta)? {
            with_engine!(&self.propagation, e => e.record_outputs(record, y));
            self.subtract_offsets(y);
            return Ok(());
        }
        if self.carries_energy() {
            let t = self.track_energy(u, theta)?;
            tracking::measure(&self.lattice.measurements, &t, y);
            return Ok(());
        }
        let frame = self.prepare(u, theta)?;
        with_engine!(&self.propagation, e => e.outputs(frame, y));
        self.subtract_offsets(y);
        Ok(())
    }

    fn step_vjp(
        &mut self,
        _x: &[f64],
        u: &[f64],
        theta: &[f64],
        _x_next_bar: &[f64],
        y_bar: &[f64],
        _x_bar: &mut [f64],
        u_bar: &mut [f64],
        theta_bar: &mut [f64],
    ) -> Result<()> {
        self.vjp(u, theta, y_bar, false, u_bar, theta_bar)
    }

    fn step_vjp_theta(
        &mut self,
        _x: &[f64],
        u: &[f64],
        theta: &[f64],
        _x_next_bar: &[f64],
        y_bar: &[f64],
        _x_bar: &mut [f64],
        u_bar: &mut [f64],
        theta_bar: &mut [f64],
    ) -> Result<()> {
        self.vjp(u, theta, y_bar, true, u_bar, theta_bar)
    }

    fn batch_prepare(
        &mut self,
        _x_starts: &[&[f64]],
        inputs: &[&[f64]],
        theta: &[f64],
    ) -> Result<bool> {
        self.prepare_batch(inputs, theta)
    }

    fn batch_outputs(&mut self, theta: &[f64], y: &mut [f64]) -> Result<()> {
        self.batch_beam_at(theta)?;
        with_engine!(&mut self.propagation, e => e.batch_outputs(y));
        for y in y.chunks_exact_mut(self.dims.ny) {
            self.subtract_offsets(y);
        }
        Ok(())
    }

    fn batch_vjp_theta(
        &mut self,
        theta: &[f64],
        y_bar: &[f64],
        theta_bar: &mut [f64],
    ) -> Result<()> {
        self.batch_evaluated_at(theta)?;
        let (mu_bar, cov_bar) = with_engine!(&self.propagation, e => e.batch_vjp(y_bar))?;
        // θ is beam keys only (`batchable`).
        theta_bar.fill(0.0);
        for &(key, source) in &self.beam_keys {
            let bar = beam_moments_vjp(&self.batch_beam, &mu_bar, &cov_bar, key);
            write(source, bar, &mut [], theta_bar);
        }
        Ok(())
    }

    fn batch_jacobian_theta(&mut self, theta: &[f64], jacobian: &mut [f64]) -> Result<()> {
        self.batch_evaluated_at(theta)?;
        let ntheta = self.dims.ntheta;
        jacobian.fill(0.0);
        let (beam, keys) = (&self.batch_beam, &self.beam_keys);
        with_engine!(&self.propagation, e => e.batch_jacobian(|at, mu_bar, cov_bar| {
            let row = &mut jacobian[at * ntheta..(at + 1) * ntheta];
            for &(key, source) in keys {
                write(source, beam_moments_vjp(beam, mu_bar, cov_bar, key), &mut [], row);
            }
        }))
    }

    fn step_jvp(
        &mut self,
        _x: &[f64],
        u: &[f64],
        theta: &[f64],
        _x_dot: &[f64],
        u_dot: &[f64],
        theta_dot: &[f64],
        _x_next_dot: &mut [f64],
        y_dot: &mut [f64],
    ) -> Result<()> {
        if self.carries_energy() {
            let t = self.track_energy(u, theta)?;
            let mut dots = vec![vec![]; self.lattice.elements.len()];
            for slot in &self.slots {
                dots[slot.element] = slot
                    .keys
                    .iter()
                    .map(|&(key, source)| (key, source.read(u_dot, theta_dot)))
                    .collect();
            }
            let mut beam_dot = (Vec7::zeros(), Map7::zeros());
            for &(key, source) in &self.beam_keys {
                let (mu, cov) = beam_moments_derivative(&self.lattice.beam, key);
                let dot = source.read(u_dot, theta_dot);
                beam_dot.0 += mu * dot;
                beam_dot.1 += cov * dot;
            }
            let energy_dot = self.energy.map_or(0.0, |s| s.read(u_dot, theta_dot));
            tracking::tangent_with_energy(&self.lattice, &t, &dots, &beam_dot, energy_dot, y_dot);
            return Ok(());
        }
        let frame = self.prepare(u, theta)?;
        let rel = self.lattice.rel;
        for (s, slot) in self.slots.iter().enumerate() {
            let optics = self.lattice.elements[slot.element].element.optics();
            let mut r_dot: Option<Map7> = None;
            for &(key, source) in &slot.keys {
                let dot = source.read(u_dot, theta_dot);
                if dot != 0.0 {
                    let d = optics.map_derivative(&rel, key) * dot;
                    r_dot = Some(r_dot.map_or(d, |acc| acc + d));
                }
            }
            self.r_dots[s] = r_dot;
        }
        let mut beam_dot = (Vec7::zeros(), Map7::zeros());
        for &(key, source) in &self.beam_keys {
            let dot = source.read(u_dot, theta_dot);
            if dot != 0.0 {
                let (mu, cov) = beam_moments_derivative(&self.lattice.beam, key);
                beam_dot.0 += mu * dot;
                beam_dot.1 += cov * dot;
            }
        }
        with_engine!(&mut self.propagation, e => e.tangent(frame, &self.r_dots, &beam_dot, y_dot));
        Ok(())
    }

    fn step_jvp_vjp(
        &mut self,
        _x: &[f64],
        u: &[f64],
        theta: &[f64],
        _x_dot: &[f64],
        u_dot: &[f64],
        theta_dot: &[f64],
        _x_next_dot_bar: &[f64],
        y_dot_bar: &[f64],
        _x_bar: &mut [f64],
        u_bar: &mut [f64],
        theta_bar: &mut [f64],
    ) -> Result<()> {
        self.second_order_rule(u, theta, u_dot, theta_dot, y_dot_bar, u_bar, theta_bar)
    }

    fn clone_box(&self) -> Box<dyn Plant> {
        Box::new(self.clone())
    }

    fn state_layout(&self) -> String {
        "no state: a static plant, y = h(u; theta)".into()
    }
}
