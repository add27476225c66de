//! Tracking a particle beam through a [`Lattice`] (a fold over its elements, as Cheetah's
//! `Segment.track`), measurements at element exits, and the reverse sweep over particles.
//!
//! Each element is tracked with its [`TrackingMethod`]: `Linear` applies the element's own 7×7
//! map ([`crate::beam::optics::Optics::map`], the moment beam's map), `SecondOrder` Cheetah's
//! T tensor, `DriftKickDrift` Bmad-X. Defaults are Cheetah 0.8.4's: a sextupole tracks at second
//! order, a transverse deflecting cavity with drift_kick_drift (its only method), every other
//! element linearly. Markers, screens and BPMs are identities and are skipped.
//!
//! **Memory of the reverse sweep.** The particles entering every `checkpoint_every`-th element
//! are kept from the forward pass (⌈E/k⌉ copies of N×7 f64); the reverse sweep re-tracks one
//! segment of k elements at a time from its checkpoint (k + 1 copies) and runs backwards through
//! it. With the default k = ⌈√E⌉ that is about 2√E + 1 beam copies — for the 31 elements of the IPF
//! line and 10⁵ particles, 13 × 5.6 MB ≈ 73 MB instead of 31 × 5.6 MB ≈ 174 MB — for one extra
//! forward pass. k = 1 stores every entrance and recomputes nothing.

use super::aperture::apply_aperture;
use super::cavity::{track_cavity, track_cavity_jvp, track_cavity_vjp};
use super::drift_kick_drift::{
    check_drift_kick_drift, track_drift_kick_drift, track_drift_kick_drift_jvp,
    track_drift_kick_drift_vjp, Reference,
};
use super::linear::{track_linear, track_linear_jvp, track_linear_vjp};
use super::second_order::{
    second_order_tensor, second_order_tensor_derivative, supports_second_order, tensor_dot,
    track_second_order, track_second_order_jvp, track_second_order_vjp, Tensor7,
};
use super::space_charge::SpaceChargeKick;
use super::statistics::{moments_jvp, moments_of, moments_vjp_at, ParticleQuantity};
use super::{Particle, ParticleBeam};
use crate::beam::aperture::Aperture;
use crate::beam::cavity::{self, TrackCoefficients};
use crate::beam::element::Element;
use crate::beam::lattice::{Lattice, Path};
use crate::beam::optics::Key;
use crate::beam::species::Relativistic;
use crate::beam::{Map7, Vec7};
use crate::error::{Error, Result};

/// How an element moves particles (Cheetah's `tracking_method`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TrackingMethod {
    /// The first-order map (Cheetah's `"linear"`).
    Linear,
    /// Cheetah's `"second_order"` (drift, quadrupole, sextupole, dipole/rbend).
    SecondOrder,
    /// Cheetah's `"drift_kick_drift"` (Bmad-X; drift, quadrupole, dipole/rbend and transverse
    /// deflecting cavity here), with the quadrupole's `num_steps` (Cheetah's default 1; a drift, a
    /// dipole and a deflecting cavity ignore it, as Cheetah 0.8.4 does).
    DriftKickDrift { num_steps: usize },
}

impl TrackingMethod {
    /// Cheetah 0.8.4's default for an element.
    pub fn default_for(element: &Element) -> TrackingMethod {
        match element {
            Element::Sextupole(_) => TrackingMethod::SecondOrder,
            // Its only method in Cheetah 0.8.4 (it has no first-order map).
            Element::TransverseDeflectingCavity(t) => TrackingMethod::DriftKickDrift {
                num_steps: t.num_steps,
            },
            _ => TrackingMethod::Linear,
        }
    }
}

/// A measurement of a particle beam: `quantity` at the exit of element `element`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ParticleMeasurement {
    pub element: usize,
    pub quantity: ParticleQuantity,
}

impl ParticleMeasurement {
    /// `"ELEMENT.quantity"`, with the moment quantities and the emittances of
    /// [`super::statistics::PARTICLE_QUANTITIES`].
    pub fn parse(lattice: &Lattice, text: &str) -> Result<ParticleMeasurement> {
        let (owner, name) = text.split_once('.').ok_or_else(|| {
            Error::Config(format!(
                "particle measurement \"{text}\" is not ELEMENT.quantity"
            ))
        })?;
        let element = lattice.element_index(owner).ok_or_else(|| {
            Error::Config(format!(
                "particle measurement \"{text}\": no element named \"{owner}\""
            ))
        })?;
        let quantity = ParticleQuantity::from_name(name).ok_or_else(|| {
            Error::Config(format!(
                "particle measurement \"{text}\": unknown quantity \"{name}\""
            ))
        })?;
        Ok(ParticleMeasurement { element, quantity })
    }

    /// The lattice's own (moment) measurements, read on particles.
    pub fn from_lattice(lattice: &Lattice) -> Vec<ParticleMeasurement> {
        lattice
            .measurements
            .iter()
            .map(|m| ParticleMeasurement {
                element: m.element,
                quantity: ParticleQuantity::Moment(m.quantity),
            })
            .collect()
    }
}

/// Cotangents from [`ParticleTracker::measure_vjp`].
#[derive(Debug, Clone, PartialEq)]
pub struct ParticleGradient {
    /// One per requested path, in order.
    pub paths: Vec<f64>,
    /// One row per incoming particle. Column 6 is the cotangent of the constant affine coordinate
    /// (it collects the offset columns' share; it has no use as a gradient).
    pub particles: Vec<Particle>,
}

/// One element's action at the current key values.
enum Stage<'a> {
    Identity,
    /// An active aperture: coordinates unchanged, survival of those outside set to 0.
    Aperture(&'a Aperture),
    Linear(Box<Map7>),
    /// An active cavity (Cheetah's `Cavity.track` beyond R, [`super::cavity`]); an inactive
    /// one is `Linear` (only R acts, as Cheetah skips it).
    Cavity {
        r: Box<Map7>,
        coefficients: Box<TrackCoefficients<5>>,
    },
    SecondOrder(Box<Tensor7>),
    DriftKickDrift {
        element: &'a Element,
        reference: Reference,
        num_steps: usize,
    },
}

impl Stage<'_> {
    fn apply(&self, particles: &mut [Particle]) {
        match self {
            Stage::Identity | Stage::Aperture(_) => {}
            Stage::Linear(r) => track_linear(r, particles),
            Stage::Cavity { r, coefficients } => track_cavity(r, coefficients, particles),
            Stage::SecondOrder(t) => track_second_order(t, particles),
            Stage::DriftKickDrift {
                element,
                reference,
                num_steps,
            } => track_drift_kick_drift(element, reference, *num_steps, particles)
                .expect("checked by set_method"),
        }
    }
}

/// The tracking method of every element of a lattice, and the checkpoint interval of the reverse
/// sweep. The lattice itself (keys, energy, species) is passed to every call, so one tracker serves
/// a lattice whose keys change between calls.
#[derive(Debug, Clone, PartialEq)]
pub struct ParticleTracker {
    pub methods: Vec<TrackingMethod>,
    /// k of the module doc (≥ 1).
    pub checkpoint_every: usize,
    /// Space-charge kicks, each applied at the exit of the element with that index (Cheetah puts
    /// a `SpaceChargeKick` between elements; typically a drift is split around it), in order.
    /// Differentiated by [`SpaceChargeKick::apply_vjp`] / [`SpaceChargeKick::apply_jvp`]; the
    /// reverse sweep keeps, per re-tracked segment, one extra copy of the particles entering each
    /// kick of the segment.
    pub space_charge: Vec<(usize, SpaceChargeKick)>,
}

impl ParticleTracker {
    /// Cheetah's default methods, k = ⌈√E⌉.
    pub fn new(lattice: &Lattice) -> ParticleTracker {
        let e = lattice.elements.len();
        ParticleTracker {
            methods: lattice
                .elements
                .iter()
                .map(|e| TrackingMethod::default_for(&e.element))
                .collect(),
            checkpoint_every: ((e as f64).sqrt().ceil() as usize).max(1),
            space_charge: vec![],
        }
    }

    /// Sets element `name`'s method; an element without that method is an error naming it.
    pub fn set_method(
        &mut self,
        lattice: &Lattice,
        name: &str,
        method: TrackingMethod,
    ) -> Result<()> {
        let index = lattice.element_index(name).ok_or_else(|| {
            Error::InvalidArgument(format!("tracking method: no element named \"{name}\""))
        })?;
        let element = &lattice.elements[index].element;
        if let (TrackingMethod::Linear, Some(why)) = (method, element.moment_beam_refusal()) {
            return Err(Error::InvalidArgument(format!(
                "element {name}: no linear tracking ({why})"
            )));
        }
        if method == TrackingMethod::SecondOrder && !supports_second_order(element) {
            return Err(Error::InvalidArgument(format!(
                "element {name}: a {} has no second-order map (Cheetah 0.8.4 has one for drift, quadrupole, sextupole and dipole)",
                element.type_name()
            )));
        }
        if let TrackingMethod::DriftKickDrift { num_steps } = method {
            check_drift_kick_drift(element)
                .map_err(|why| Error::InvalidArgument(format!("element {name}: {why}")))?;
            if num_steps == 0 {
                return Err(Error::InvalidArgument(format!(
                    "element {name}: drift_kick_drift needs num_steps ≥ 1"
                )));
            }
        }
        self.methods[index] = method;
        Ok(())
    }

    fn check(&self, lattice: &Lattice, beam: &ParticleBeam) -> Result<()> {
        if self.methods.len() != lattice.elements.len() {
            return Err(Error::InvalidArgument(format!(
                "particle tracker has {} methods for a lattice of {} elements",
                self.methods.len(),
                lattice.elements.len()
            )));
        }
        for (e, method) in lattice.elements.iter().zip(&self.methods) {
            let ok = match method {
                TrackingMethod::Linear => match e.element.moment_beam_refusal() {
                    Some(why) => Err(format!("no linear tracking ({why})")),
                    None => Ok(()),
                },
                TrackingMethod::SecondOrder if supports_second_order(&e.element) => Ok(()),
                TrackingMethod::SecondOrder => Err(format!(
                    "a {} has no second-order map",
                    e.element.type_name()
                )),
                TrackingMethod::DriftKickDrift { num_steps: 0 } => {
                    Err("drift_kick_drift needs num_steps ≥ 1".into())
                }
                TrackingMethod::DriftKickDrift { .. } => check_drift_kick_drift(&e.element),
            };
            if let Err(why) = ok {
                return Err(Error::InvalidArgument(format!("element {}: {why}", e.name)));
            }
        }
        if self.checkpoint_every == 0 {
            return Err(Error::InvalidArgument(
                "particle tracker: checkpoint_every must be ≥ 1".into(),
            ));
        }
        beam.validate()
    }

    fn check_space_charge(&self, lattice: &Lattice) -> Result<()> {
        if let Some((index, _)) = self
            .space_charge
            .iter()
            .find(|(i, _)| *i >= lattice.elements.len())
        {
            return Err(Error::InvalidArgument(format!(
                "space-charge kick after element {index}: the lattice has {} elements",
                lattice.elements.len()
            )));
        }
        Ok(())
    }

    fn kicks_at(&self, element: usize) -> impl Iterator<Item = &SpaceChargeKick> {
        self.space_charge
            .iter()
            .filter(move |(at, _)| *at == element)
            .map(|(_, kick)| kick)
    }

    /// Applies the kicks at element `element`'s exit to `particles` (charges and survival of
    /// `beam`, reference energy `rel`, the element's exit energy); with `record`, the particles
    /// entering each kick are pushed to it first.
    #[allow(clippy::too_many_arguments)]
    fn apply_kicks(
        &self,
        lattice: &Lattice,
        rel: &Relativistic,
        element: usize,
        beam: &ParticleBeam,
        survival: &[f64],
        particles: &mut Vec<Particle>,
        mut record: Option<&mut Vec<Vec<Particle>>>,
    ) -> Result<()> {
        for kick in self.kicks_at(element) {
            if let Some(r) = record.as_deref_mut() {
                r.push(particles.clone());
            }
            let mut b = with_particles(beam, survival, std::mem::take(particles));
            let done = kick.apply(&mut b, rel, &lattice.species);
            *particles = b.particles;
            done?;
        }
        Ok(())
    }

    /// Each element's stage, built at the reference energy at its entrance (`rels[e]`, from
    /// [`reference_energies`]).
    fn stages<'a>(&self, lattice: &'a Lattice, rels: &[Relativistic]) -> Vec<Stage<'a>> {
        lattice
            .elements
            .iter()
            .zip(&self.methods)
            .zip(rels)
            .map(|((e, method), rel)| {
                if let Element::Aperture(a) = &e.element {
                    if a.is_active {
                        Stage::Aperture(a)
                    } else {
                        Stage::Identity
                    }
                } else if e.element.is_identity() {
                    Stage::Identity
                } else {
                    match (method, &e.element) {
                        (TrackingMethod::Linear, Element::Cavity(c)) if c.is_active() => {
                            Stage::Cavity {
                                r: Box::new(e.element.optics().map(rel)),
                                coefficients: Box::new(c.particle_coefficients(rel)),
                            }
                        }
                        (TrackingMethod::Linear, _) => {
                            Stage::Linear(Box::new(e.element.optics().map(rel)))
                        }
                        (TrackingMethod::SecondOrder, _) => {
                            Stage::SecondOrder(Box::new(second_order_tensor(&e.element, rel)))
                        }
                        (TrackingMethod::DriftKickDrift { num_steps }, _) => {
                            Stage::DriftKickDrift {
                                element: &e.element,
                                reference: Reference {
                                    energy_ev: rel.energy_ev,
                                    mass_ev: lattice.species.mass_ev,
                                    charge_e: lattice.species.charge_e,
                                },
                                num_steps: *num_steps,
                            }
                        }
                    }
                }
            })
            .collect()
    }

    /// Whether the reference energy at each element boundary (index e: entrance of element e,
    /// e + 1 its exit) moves with one of `paths` (a voltage or phase of an active cavity
    /// upstream), and an error naming the first stage or kick whose energy dependence has no
    /// derivative here: second-order and drift_kick_drift maps and space-charge kicks are
    /// differentiated at a fixed energy only.
    fn energy_live(
        &self,
        lattice: &Lattice,
        rels: &[Relativistic],
        stages: &[Stage],
        paths: &[Path],
    ) -> Result<Vec<bool>> {
        let mut live = Vec::with_capacity(stages.len() + 1);
        live.push(false);
        for (e, stage) in stages.iter().enumerate() {
            let here = live[e];
            let name = &lattice.elements[e].name;
            if here {
                let method = match stage {
                    Stage::SecondOrder(_) => Some("second_order"),
                    Stage::DriftKickDrift { .. } => Some("drift_kick_drift"),
                    _ => None,
                };
                if let Some(method) = method {
                    return Err(Error::Unsupported(format!(
                        "element {name}: its {method} map has no derivative in the reference \
                         energy, which a requested cavity key upstream changes (track it linearly, \
                         or differentiate that cavity's voltage and phase through the moment plant)"
                    )));
                }
            }
            let moves = match (&lattice.elements[e].element, stage) {
                (Element::Cavity(c), Stage::Cavity { .. }) => {
                    let g = c.particle_coefficients(&rels[e]).energy_out.g;
                    paths.iter().any(|p| match *p {
                        Path::Element { index, key } if index == e => {
                            g[cavity::key_input(key)] != 0.0
                        }
                        _ => false,
                    })
                }
                _ => false,
            };
            let next = here || moves;
            if next && self.kicks_at(e).next().is_some() {
                return Err(Error::Unsupported(format!(
                    "space-charge kick after element {name}: it has no derivative in the reference \
                     energy, which a requested cavity key upstream changes"
                )));
            }
            live.push(next);
        }
        Ok(live)
    }

    /// Tracks `beam` through every element; `observe(index, particles)` sees the particles at the
    /// exit of each element. Returns the outgoing beam.
    pub fn track(
        &self,
        lattice: &Lattice,
        beam: &ParticleBeam,
        mut observe: impl FnMut(usize, &[Particle]),
    ) -> Result<ParticleBeam> {
        self.track_observing(lattice, beam, |i, particles, _| observe(i, particles))
    }

    /// [`ParticleTracker::track`], `observe` also seeing the survival probabilities.
    pub fn track_observing(
        &self,
        lattice: &Lattice,
        beam: &ParticleBeam,
        mut observe: impl FnMut(usize, &[Particle], &[f64]),
    ) -> Result<ParticleBeam> {
        self.check(lattice, beam)?;
        self.check_space_charge(lattice)?;
        let rels = reference_energies(lattice)?;
        let mut out = beam.clone();
        for (i, stage) in self.stages(lattice, &rels).iter().enumerate() {
            stage.apply(&mut out.particles);
            lose(stage, lattice, i, &out.particles, &mut out.survival)?;
            for kick in self.kicks_at(i) {
                kick.apply(&mut out, &rels[i + 1], &lattice.species)?;
            }
            observe(i, &out.particles, &out.survival);
        }
        Ok(out)
    }

    /// The measurements at the current keys.
    pub fn measure(
        &self,
        lattice: &Lattice,
        beam: &ParticleBeam,
        measurements: &[ParticleMeasurement],
    ) -> Result<Vec<f64>> {
        let mut y = vec![0.0; measurements.len()];
        // The reference energy at each exit (normalized emittances read it).
        let rels = reference_energies(lattice)?;
        self.track_observing(lattice, beam, |i, particles, survival| {
            let mut at = measurements
                .iter()
                .enumerate()
                .filter(|(_, m)| m.element == i)
                .peekable();
            if at.peek().is_some() {
                let (mu, cov) = moments_of(particles, survival);
                for (k, m) in at {
                    y[k] = m.quantity.evaluate(&mu, &cov, &rels[i + 1]);
                }
            }
        })?;
        Ok(y)
    }

    /// Reverse mode of [`ParticleTracker::measure`]: ȳ ↦ (path̄ for each of `paths`, x̄ of every
    /// incoming particle). `paths` must be element keys (`beam.KEY` has no meaning here: the
    /// incoming particles are the beam, and their cotangents are returned instead).
    pub fn measure_vjp(
        &self,
        lattice: &Lattice,
        beam: &ParticleBeam,
        measurements: &[ParticleMeasurement],
        y_bar: &[f64],
        paths: &[Path],
    ) -> Result<ParticleGradient> {
        self.check(lattice, beam)?;
        self.check_space_charge(lattice)?;
        if y_bar.len() != measurements.len() {
            return Err(Error::InvalidArgument(format!(
                "particle measure_vjp: ȳ has {} values, expected {} (one per measurement)",
                y_bar.len(),
                measurements.len()
            )));
        }
        for path in paths {
            if let Path::Beam(key) = path {
                return Err(Error::InvalidArgument(format!(
                    "particle tracking: beam.{} is not differentiable here (the incoming particles are the beam; use their cotangents)",
                    key.name()
                )));
            }
        }
        let rels = reference_energies(lattice)?;
        let stages = self.stages(lattice, &rels);
        let live = self.energy_live(lattice, &rels, &stages, paths)?;
        let n_elements = stages.len();
        let k = self.checkpoint_every;

        // Forward: the particles entering elements 0, k, 2k, …, and the survival probabilities
        // after each aperture (`levels[level_at[e]]` holds at element e's exit; the derivative
        // treats them as fixed, see `super::aperture`).
        let mut checkpoints: Vec<Vec<Particle>> = Vec::with_capacity(n_elements.div_ceil(k));
        let mut levels: Vec<Vec<f64>> = vec![beam.survival.clone()];
        let mut level_at: Vec<usize> = Vec::with_capacity(n_elements);
        let mut current = beam.particles.clone();
        for (i, stage) in stages.iter().enumerate() {
            if i % k == 0 {
                checkpoints.push(current.clone());
            }
            if let Stage::Aperture(_) = stage {
                let mut survival = levels.last().expect("the beam's").clone();
                lose(stage, lattice, i, &current, &mut survival)?;
                levels.push(survival);
            }
            level_at.push(levels.len() - 1);
            if i + 1 < n_elements {
                stage.apply(&mut current);
                self.apply_kicks(
                    lattice,
                    &rels[i + 1],
                    i,
                    beam,
                    &levels[level_at[i]],
                    &mut current,
                    None,
                )?;
            }
        }
        drop(current);

        let mut bar = vec![[0.0; 7]; beam.len()];
        let mut path_bar = vec![0.0; paths.len()];
        // The cotangent of the reference energy at the current boundary (only read where it
        // moves with a path: `live`).
        let mut energy_bar = 0.0;
        // Allocated once per call and refilled per segment (fresh allocations of this size are
        // page faults on every call).
        let mut segment: Vec<Vec<Particle>> = vec![Vec::new(); k.min(n_elements) + 1];
        // The particles entering each space-charge kick of the segment, per element.
        let mut kick_inputs: Vec<Vec<Vec<Particle>>> = vec![Vec::new(); k.min(n_elements)];
        for (s, checkpoint) in checkpoints.iter().enumerate().rev() {
            let start = s * k;
            let end = (start + k).min(n_elements);
            // segment[j] = particles entering element start + j; segment[end − start] = leaving
            // element end − 1.
            segment[0].clear();
            segment[0].extend_from_slice(checkpoint);
            for (j, stage) in stages[start..end].iter().enumerate() {
                let (done, rest) = segment.split_at_mut(j + 1);
                let next = &mut rest[0];
                next.clear();
                next.extend_from_slice(&done[j]);
                stage.apply(next);
                kick_inputs[j].clear();
                self.apply_kicks(
                    lattice,
                    &rels[start + j + 1],
                    start + j,
                    beam,
                    &levels[level_at[start + j]],
                    next,
                    Some(&mut kick_inputs[j]),
                )?;
            }
            for e in (start..end).rev() {
                let exiting = &segment[e - start + 1];
                let survival = &levels[level_at[e]];
                let mut mu_bar = Vec7::zeros();
                let mut cov_bar = Map7::zeros();
                let mut any = false;
                let mut moments = None;
                for (m, yb) in measurements.iter().zip(y_bar) {
                    if m.element == e && *yb != 0.0 {
                        let (mu, cov) =
                            *moments.get_or_insert_with(|| moments_of(exiting, survival));
                        m.quantity.evaluate_vjp(
                            &mu,
                            &cov,
                            &rels[e + 1],
                            *yb,
                            &mut mu_bar,
                            &mut cov_bar,
                        );
                        if live[e + 1] {
                            energy_bar += yb * m.quantity.energy_partial(&mu, &cov, &rels[e + 1]);
                        }
                        any = true;
                    }
                }
                if let (true, Some((mu, _))) = (any, moments) {
                    moments_vjp_at(exiting, survival, &mu, &mu_bar, &cov_bar, &mut bar);
                }
                let kicks: Vec<&SpaceChargeKick> = self.kicks_at(e).collect();
                for (kick, entering) in kicks
                    .into_iter()
                    .zip(kick_inputs[e - start].drain(..))
                    .rev()
                {
                    let b = with_particles(beam, survival, entering);
                    kick.apply_vjp(&b, &rels[e + 1], &lattice.species, &mut bar)?;
                }
                let entering = &segment[e - start];
                let element = &lattice.elements[e].element;
                let rel = &rels[e];
                match &stages[e] {
                    Stage::Identity | Stage::Aperture(_) => {}
                    Stage::Linear(r) => {
                        let r_bar = track_linear_vjp(r, entering, &mut bar);
                        for (slot, path) in path_bar.iter_mut().zip(paths) {
                            if let Path::Element { index, key } = *path {
                                if index == e {
                                    *slot += element.optics().map_vjp(rel, &r_bar, key);
                                }
                            }
                        }
                        if live[e] {
                            energy_bar += r_bar.dot(&element.optics().map_energy_derivative(rel));
                        }
                    }
                    Stage::Cavity { r, coefficients } => {
                        let (r_bar, mut input_bar) =
                            track_cavity_vjp(r, coefficients, entering, &mut bar);
                        // E1 = E + ΔE(V, φ): the exit energy's cotangent goes to its inputs.
                        for (slot, g) in input_bar.iter_mut().zip(coefficients.energy_out.g) {
                            *slot += energy_bar * g;
                        }
                        for (slot, path) in path_bar.iter_mut().zip(paths) {
                            if let Path::Element { index, key } = *path {
                                if index == e {
                                    *slot += element.optics().map_vjp(rel, &r_bar, key)
                                        + input_bar[cavity::key_input(key)];
                                }
                            }
                        }
                        energy_bar = input_bar[cavity::ENERGY];
                        if live[e] {
                            energy_bar += r_bar.dot(&element.optics().map_energy_derivative(rel));
                        }
                    }
                    Stage::SecondOrder(t) => {
                        let t_bar = track_second_order_vjp(t, entering, &mut bar);
                        for (slot, path) in path_bar.iter_mut().zip(paths) {
                            if let Path::Element { index, key } = *path {
                                if index == e {
                                    let dt = second_order_tensor_derivative(element, rel, key);
                                    *slot += tensor_dot(&t_bar, &dt);
                                }
                            }
                        }
                    }
                    Stage::DriftKickDrift {
                        reference,
                        num_steps,
                        ..
                    } => {
                        let key_bar = track_drift_kick_drift_vjp(
                            element, reference, *num_steps, entering, &mut bar,
                        );
                        let keys = element.optics().keys();
                        for (slot, path) in path_bar.iter_mut().zip(paths) {
                            if let Path::Element { index, key } = *path {
                                if index == e {
                                    let at = keys.iter().position(|k| *k == key).expect("a key");
                                    *slot += key_bar[at];
                                }
                            }
                        }
                    }
                }
            }
        }
        Ok(ParticleGradient {
            paths: path_bar,
            particles: bar,
        })
    }

    /// Forward mode of [`ParticleTracker::measure`]: ẏ along key tangents `path_dots` (one per
    /// path of `paths`, element keys only) and particle tangents `particle_dots` (one row per
    /// incoming particle).
    pub fn measure_jvp(
        &self,
        lattice: &Lattice,
        beam: &ParticleBeam,
        measurements: &[ParticleMeasurement],
        paths: &[Path],
        path_dots: &[f64],
        particle_dots: &[Particle],
    ) -> Result<Vec<f64>> {
        self.check(lattice, beam)?;
        self.check_space_charge(lattice)?;
        if path_dots.len() != paths.len() || particle_dots.len() != beam.len() {
            return Err(Error::InvalidArgument(format!(
                "particle measure_jvp: {} key tangents for {} paths, {} particle tangents for {} particles",
                path_dots.len(),
                paths.len(),
                particle_dots.len(),
                beam.len()
            )));
        }
        let mut x = beam.particles.clone();
        let mut survival = beam.survival.clone();
        let mut dot = particle_dots.to_vec();
        let mut y_dot = vec![0.0; measurements.len()];
        let rels = reference_energies(lattice)?;
        let stages = self.stages(lattice, &rels);
        self.energy_live(lattice, &rels, &stages, paths)?;
        // The tangent of the reference energy at the current boundary.
        let mut energy_dot = 0.0;
        for (e, stage) in stages.iter().enumerate() {
            let element = &lattice.elements[e].element;
            let rel = &rels[e];
            let dots: Vec<(Key, f64)> = paths
                .iter()
                .zip(path_dots)
                .filter_map(|(p, &d)| match *p {
                    Path::Element { index, key } if index == e => Some((key, d)),
                    Path::Beam(_) | Path::Energy => None,
                    _ => None,
                })
                .collect();
            match stage {
                Stage::Identity | Stage::Aperture(_) => {}
                Stage::Linear(r) => {
                    let mut r_dot = element.optics().map_jvp(rel, &dots);
                    if energy_dot != 0.0 {
                        r_dot += element.optics().map_energy_derivative(rel) * energy_dot;
                    }
                    track_linear_jvp(r, &r_dot, &x, &mut dot);
                }
                Stage::Cavity { r, coefficients } => {
                    let mut r_dot = element.optics().map_jvp(rel, &dots);
                    if energy_dot != 0.0 {
                        r_dot += element.optics().map_energy_derivative(rel) * energy_dot;
                    }
                    let mut input_dot = [0.0; 5];
                    input_dot[cavity::ENERGY] = energy_dot;
                    for &(key, d) in &dots {
                        input_dot[cavity::key_input(key)] += d;
                    }
                    track_cavity_jvp(r, &r_dot, coefficients, &input_dot, &x, &mut dot);
                    energy_dot = coefficients
                        .energy_out
                        .g
                        .iter()
                        .zip(&input_dot)
                        .map(|(g, d)| g * d)
                        .sum();
                }
                Stage::SecondOrder(t) => {
                    let mut t_dot: Tensor7 = [[[0.0; 7]; 7]; 7];
                    for &(key, d) in &dots {
                        let dt = second_order_tensor_derivative(element, rel, key);
                        for i in 0..7 {
                            for j in 0..7 {
                                for k in 0..7 {
                                    t_dot[i][j][k] += d * dt[i][j][k];
                                }
                            }
                        }
                    }
                    track_second_order_jvp(t, &t_dot, &x, &mut dot);
                }
                Stage::DriftKickDrift {
                    reference,
                    num_steps,
                    ..
                } => {
                    track_drift_kick_drift_jvp(element, reference, *num_steps, &dots, &x, &mut dot)
                }
            }
            stage.apply(&mut x);
            lose(stage, lattice, e, &x, &mut survival)?;
            for kick in self.kicks_at(e) {
                let mut b = with_particles(beam, &survival, std::mem::take(&mut x));
                kick.apply_jvp(&b, &rels[e + 1], &lattice.species, &mut dot)?;
                kick.apply(&mut b, &rels[e + 1], &lattice.species)?;
                x = b.particles;
            }
            if measurements.iter().any(|m| m.element == e) {
                let (mu, cov) = moments_of(&x, &survival);
                let (mu_dot, cov_dot) = moments_jvp(&x, &survival, &mu, &dot);
                for (slot, m) in y_dot.iter_mut().zip(measurements) {
                    if m.element == e {
                        let exit = &rels[e + 1];
                        *slot = m.quantity.evaluate_jvp(&mu, &cov, exit, &mu_dot, &cov_dot)
                            + m.quantity.energy_partial(&mu, &cov, exit) * energy_dot;
                    }
                }
            }
        }
        Ok(y_dot)
    }
}

/// `beam`'s charges with other particles and survival probabilities.
fn with_particles(beam: &ParticleBeam, survival: &[f64], particles: Vec<Particle>) -> ParticleBeam {
    ParticleBeam {
        particles,
        charges_c: beam.charges_c.clone(),
        survival: survival.to_vec(),
    }
}

/// An aperture stage's particle loss on `survival` (element `e`); nothing for other stages.
fn lose(
    stage: &Stage,
    lattice: &Lattice,
    e: usize,
    particles: &[Particle],
    survival: &mut [f64],
) -> Result<()> {
    if let Stage::Aperture(aperture) = stage {
        apply_aperture(aperture, particles, survival).map_err(|why| {
            Error::InvalidArgument(format!("element {}: {why}", lattice.elements[e].name))
        })?;
    }
    Ok(())
}

/// The reference energy at every element boundary: index e is the entrance of element e, e + 1
/// its exit. Only an active cavity changes it (to E + ΔE, Cheetah's `outgoing_energy`); an energy
/// not above the rest energy is an error naming the cavity.
pub fn reference_energies(lattice: &Lattice) -> Result<Vec<Relativistic>> {
    let mut rels = Vec::with_capacity(lattice.elements.len() + 1);
    rels.push(lattice.rel);
    for named in &lattice.elements {
        let rel = *rels.last().expect("the line's");
        let next = match &named.element {
            Element::Cavity(c) if c.is_active() => {
                let energy = c.particle_coefficients(&rel).energy_out.v;
                Relativistic::new(energy, &rel.species()).map_err(|_| {
                    Error::InvalidArgument(format!(
                        "cavity {} takes the reference energy from {} eV to {energy} eV, not above \
                         the rest energy {} eV",
                        named.name, rel.energy_ev, rel.mass_ev
                    ))
                })?
            }
            _ => rel,
        };
        rels.push(next);
    }
    Ok(rels)
}
