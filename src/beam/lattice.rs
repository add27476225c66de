//! The lattice read from a `"kind": "beamline"` config (SPEC §3): species and energy, the incoming
//! beam, the ordered elements, and the three lists of paths that make it a plant — `inputs` (u),
//! `parameters` (θ), both `ELEMENT.key` or `beam.key`, and `measurements` (y), `ELEMENT.quantity`
//! read at the exit of that element.
//!
//! [`Lattice::track`] is the plain reference propagation, element by element on full 7×7 moments
//! (mu' = R mu, cov' = R cov Rᵀ, the reference energy carried through cavities:
//! [`super::tracking`]): what Cheetah does, and the oracle the fast plant is tested against.

use std::collections::HashMap;

use serde_json::Value;

use super::element::{unknown_key_message, Element};
use super::import;
use super::marker::{Marker, MarkerKind};
use super::moments::{beam_moments, Beam, BeamKey};
use super::optics::Key;
use super::particles::config::{space_charge_kick_from_config, ParticleBeamConfig};
use super::species::{Relativistic, Species};
use super::tracking::{self, Tracked};
use super::{Map7, Vec7};
use crate::core::config::ConfigObject;
use crate::error::{Error, Result};

#[derive(Debug, Clone, PartialEq)]
pub struct NamedElement {
    pub name: String,
    pub element: Element,
}

/// What an input or parameter path names.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Path {
    Element {
        index: usize,
        key: Key,
    },
    Beam(BeamKey),
    /// `beam.energy_ev`: the reference (total) energy at the entrance of the line, eV. A moment
    /// beam's plant then carries the energy element to element ([`super::tracking`]).
    Energy,
}

/// The path of the entrance reference energy.
pub const ENERGY_PATH: &str = "beam.energy_ev";

/// Why a particle beam refuses [`ENERGY_PATH`].
pub const PARTICLE_ENERGY_REFUSAL: &str =
    "beam.energy_ev is a path of the moment beam only (the particle \
     tracker builds its maps and kicks at the configured energy and has no derivative with respect \
     to the entrance energy; give energy_ev as a constant, or use beam.kind \"moments\")";

/// A measured quantity of the beam moments (phase-space indices x 0, px 1, y 2, py 3).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Quantity {
    /// sqrt(cov[i][i])
    Sigma(usize),
    /// mu[i]
    Mu(usize),
    /// cov[i][j]
    Cov(usize, usize),
}

/// The quantities a measurement may name.
pub const QUANTITIES: [(&str, Quantity); 10] = [
    ("sigma_x", Quantity::Sigma(0)),
    ("sigma_px", Quantity::Sigma(1)),
    ("sigma_y", Quantity::Sigma(2)),
    ("sigma_py", Quantity::Sigma(3)),
    ("mu_x", Quantity::Mu(0)),
    ("mu_px", Quantity::Mu(1)),
    ("mu_y", Quantity::Mu(2)),
    ("mu_py", Quantity::Mu(3)),
    ("cov_x_px", Quantity::Cov(0, 1)),
    ("cov_y_py", Quantity::Cov(2, 3)),
];

impl Quantity {
    pub fn evaluate(self, mu: &Vec7, cov: &Map7) -> f64 {
        match self {
            Quantity::Sigma(i) => cov[(i, i)].sqrt(),
            Quantity::Mu(i) => mu[i],
            Quantity::Cov(i, j) => cov[(i, j)],
        }
    }
}

/// A measurement: `quantity` read at the exit of element `element`, less `offset` (a screen's
/// misalignment for its centroid readings, as Cheetah's `Screen`; zero otherwise).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Measurement {
    pub element: usize,
    pub quantity: Quantity,
    pub offset: f64,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Lattice {
    pub species: Species,
    pub rel: Relativistic,
    pub beam: Beam,
    pub elements: Vec<NamedElement>,
    pub inputs: Vec<Path>,
    pub parameters: Vec<Path>,
    pub measurements: Vec<Measurement>,
    /// Config key `record_linearisation` (default true): whether the plant serves records seen
    /// again from their linearisation ([`super::BeamlinePlant::set_record_linearisation`]).
    /// Off, results do not depend on what was evaluated before, so a controller restored from a
    /// snapshot into a fresh process continues bit for bit.
    pub record_linearisation: bool,
    /// `beam.kind = "particles"`: the plant tracks N particles drawn from the beam's Gaussian
    /// ([`super::particles::plant`]); `None` for the moment beam.
    pub particle_beam: Option<ParticleBeamConfig>,
}

impl Lattice {
    pub fn from_config(config: &Value) -> Result<Lattice> {
        let mut top = ConfigObject::new("", config)?;
        let kind = top.required_str("kind")?;
        if kind != "beamline" {
            return Err(top.error("kind", format!("expected \"beamline\", got \"{kind}\"")));
        }
        top.str("description")?;
        let species = Species::from_config(&mut top)?;
        let rel = Relativistic::from_config(&mut top, &species)?;
        let mut beam_obj = top
            .object("beam")?
            .ok_or_else(|| top.error("beam", "required key is missing"))?;
        let mut particle_beam = ParticleBeamConfig::from_beam_config(&mut beam_obj)?;
        let beam = Beam::from_config(&mut beam_obj)?;
        beam_obj.finish()?;

        let items: Vec<(Value, String)> = match (top.has("elements"), top.has("lattice")) {
            (true, true) => {
                return Err(top.error(
                    "lattice",
                    "give either \"elements\" or \"lattice\" (an imported file), not both",
                ))
            }
            (false, true) => {
                let mut obj = top.object("lattice")?.expect("present");
                let imported = import::read(&mut obj)?;
                obj.finish()?;
                imported
                    .into_iter()
                    .map(|i| (i.config, format!("lattice: {}", i.origin)))
                    .collect()
            }
            _ => match top.required_value("elements")? {
                Value::Array(items) => items
                    .iter()
                    .enumerate()
                    .map(|(i, item)| {
                        let name = item.get("name").and_then(Value::as_str).unwrap_or("?");
                        (item.clone(), format!("elements[{i}] ({name})"))
                    })
                    .collect(),
                other => {
                    return Err(top.error("elements", format!("expected an array, got {other}")))
                }
            },
        };
        let mut elements = Vec::with_capacity(items.len());
        let mut by_name: HashMap<String, usize> = HashMap::new();
        for (i, (item, at)) in items.iter().enumerate() {
            let mut probe = ConfigObject::new(at, item)?;
            let name = probe.required_str("name")?.to_string();
            let type_name = probe.required_str("type")?;
            let at = at.as_str();
            if name.is_empty() || name.contains('.') || name == "beam" {
                return Err(Error::Config(format!(
                    "{at}.name: element names must be non-empty, contain no '.', and not be \"beam\" (paths are NAME.key)"
                )));
            }
            if let Some(&first) = by_name.get(&name) {
                return Err(Error::Config(format!(
                    "{at}.name: duplicate element name \"{name}\" (also {})",
                    items[first].1
                )));
            }
            let mut obj = ConfigObject::new(at, item)?;
            obj.required_str("name")?;
            obj.required_str("type")?;
            let element = match (&mut particle_beam, type_name) {
                // A particle beam's space-charge kick: a read-out point in the line, the kick
                // at its exit (on a moment beam Element::from_config refuses it with the reason).
                (Some(particles), "space_charge_kick") => {
                    let kick = space_charge_kick_from_config(&mut obj)?;
                    particles.space_charge.push((i, kick));
                    Element::Marker(Marker::new(MarkerKind::SpaceChargeKick))
                }
                _ => Element::from_config(type_name, &mut obj)?,
            };
            obj.finish()?;
            if let (None, Some(why)) = (&particle_beam, element.moment_beam_refusal()) {
                return Err(Error::Config(format!(
                    "{at}.type: \"{type_name}\" on a moment beam: {why}"
                )));
            }
            by_name.insert(name.clone(), i);
            elements.push(NamedElement { name, element });
        }
        if elements.is_empty() {
            return Err(top.error("elements", "a lattice needs at least one element"));
        }

        let mut lattice = Lattice {
            species,
            rel,
            beam,
            elements,
            inputs: vec![],
            parameters: vec![],
            measurements: vec![],
            record_linearisation: true,
            particle_beam,
        };
        let mut seen: HashMap<Path, String> = HashMap::new();
        for list in ["inputs", "parameters"] {
            let list: &'static str = list;
            let texts = top.str_array(list)?.unwrap_or_default();
            let mut paths = Vec::with_capacity(texts.len());
            for (i, text) in texts.iter().enumerate() {
                let at = format!("{list}[{i}]");
                let path = lattice.parse_path(&at, text, &by_name)?;
                if path == Path::Energy && lattice.particle_beam.is_some() {
                    return Err(Error::Config(format!("{at}: {PARTICLE_ENERGY_REFUSAL}")));
                }
                if let Some(other) = seen.insert(path, at.clone()) {
                    return Err(Error::Config(format!(
                        "{at}: \"{text}\" is already {other} (each path may appear once)"
                    )));
                }
                paths.push(path);
            }
            if list == "inputs" {
                lattice.inputs = paths;
            } else {
                lattice.parameters = paths;
            }
        }
        if lattice.inputs.is_empty() {
            return Err(top.error("inputs", "a plant needs at least one input path"));
        }
        let texts = top.str_array("measurements")?.unwrap_or_default();
        for (i, text) in texts.iter().enumerate() {
            let at = format!("measurements[{i}]");
            lattice
                .measurements
                .push(parse_measurement(&at, text, &by_name, &lattice.elements)?);
        }
        if lattice.measurements.is_empty() {
            return Err(top.error("measurements", "a plant needs at least one measurement"));
        }
        lattice.record_linearisation = top.bool_or("record_linearisation", true)?;
        top.finish()?;

        // A varied fint_exit on a dipole that did not give one starts from fint and is independent
        // of it from then on.
        for path in lattice
            .inputs
            .clone()
            .iter()
            .chain(lattice.parameters.clone().iter())
        {
            if let Path::Element {
                index,
                key: Key::FintExit,
            } = *path
            {
                let optics = lattice.elements[index].element.optics_mut();
                let value = optics.get(Key::FintExit);
                optics.set(Key::FintExit, value);
            }
        }
        Ok(lattice)
    }

    fn parse_path(&self, at: &str, text: &str, by_name: &HashMap<String, usize>) -> Result<Path> {
        let (owner, key) = text.split_once('.').ok_or_else(|| {
            Error::Config(format!(
                "{at}: \"{text}\" is not a path ELEMENT.key or beam.key"
            ))
        })?;
        if owner == "beam" && key == "energy_ev" {
            return Ok(Path::Energy);
        }
        if owner == "beam" && key == "kinetic_energy_ev" {
            // One path per quantity: the total energy's derivative is the kinetic energy's
            // (E = T + mc², mc² constant), so a second spelling would only duplicate it.
            return Err(Error::Config(format!(
                "{at}: \"{text}\": the kinetic energy is not a path; vary the total energy \"{ENERGY_PATH}\" (E = T + mc², the same derivative)"
            )));
        }
        if owner == "beam" {
            return BeamKey::from_name(key).map(Path::Beam).ok_or_else(|| {
                let known: Vec<String> = BeamKey::all().iter().map(|k| k.name()).collect();
                Error::Config(format!(
                    "{at}: \"{text}\": the beam has no key \"{key}\" (its keys: {}, and the reference energy energy_ev)",
                    known.join(", ")
                ))
            });
        }
        let index = *by_name.get(owner).ok_or_else(|| {
            Error::Config(format!("{at}: \"{text}\": no element named \"{owner}\""))
        })?;
        let element = &self.elements[index].element;
        match Key::from_name(key) {
            Some(k) if element.optics().keys().contains(&k) => Ok(Path::Element { index, key: k }),
            _ => Err(Error::Config(format!(
                "{at}: \"{text}\": element {owner}: {}",
                unknown_key_message(element, key)
            ))),
        }
    }

    pub fn get(&self, path: &Path) -> f64 {
        match *path {
            Path::Element { index, key } => self.elements[index].element.optics().get(key),
            Path::Beam(key) => self.beam.get(key),
            Path::Energy => self.rel.energy_ev,
        }
    }

    /// Writes one path's value.
    ///
    /// # Panics
    /// On [`Path::Energy`] with an energy not above the rest energy (there are no relativistic
    /// factors to write): a caller with a value from outside uses [`Lattice::set_energy`], which
    /// returns the error, as the plant does.
    pub fn set(&mut self, path: &Path, value: f64) {
        match *path {
            Path::Element { index, key } => {
                self.elements[index].element.optics_mut().set(key, value)
            }
            Path::Beam(key) => self.beam.set(key, value),
            Path::Energy => {
                if let Err(e) = self.set_energy(value) {
                    panic!("Lattice::set: {e}");
                }
            }
        }
    }

    /// The entrance reference energy (total, eV) and its relativistic factors.
    pub fn set_energy(&mut self, energy_ev: f64) -> Result<()> {
        self.rel = Relativistic::new(energy_ev, &self.species)
            .map_err(|e| Error::InvalidArgument(format!("beamline: {ENERGY_PATH}: {e}")))?;
        Ok(())
    }

    /// Whether `beam.energy_ev` is an input or a parameter.
    pub fn varies_energy(&self) -> bool {
        self.inputs
            .iter()
            .chain(&self.parameters)
            .any(|p| *p == Path::Energy)
    }

    /// `"Q1.k1"` / `"beam.sigma_x"`.
    pub fn path_name(&self, path: &Path) -> String {
        match *path {
            Path::Element { index, key } => format!("{}.{}", self.elements[index].name, key.name()),
            Path::Beam(key) => format!("beam.{}", key.name()),
            Path::Energy => ENERGY_PATH.into(),
        }
    }

    pub fn element_index(&self, name: &str) -> Option<usize> {
        self.elements.iter().position(|e| e.name == name)
    }

    /// Writes u and θ into the lattice (panics as [`Lattice::set`] does).
    pub fn load(&mut self, u: &[f64], theta: &[f64]) {
        for (i, &v) in u.iter().enumerate().take(self.inputs.len()) {
            let path = self.inputs[i];
            self.set(&path, v);
        }
        for (i, &v) in theta.iter().enumerate().take(self.parameters.len()) {
            let path = self.parameters[i];
            self.set(&path, v);
        }
    }

    /// Whether an element changes the reference energy (a cavity).
    pub fn changes_energy(&self) -> bool {
        self.elements
            .iter()
            .any(|e| e.element.optics().changes_energy())
    }

    /// An error naming the first element without a first-order map (a transverse deflecting
    /// cavity, which only a particle beam passes), if any.
    pub fn check_moment_maps(&self) -> Result<()> {
        for e in &self.elements {
            if let Some(why) = e.element.moment_beam_refusal() {
                return Err(Error::Unsupported(format!(
                    "element {} ({}): {why}",
                    e.name,
                    e.element.type_name()
                )));
            }
        }
        Ok(())
    }

    /// Every element's map at the current values (every element must have one:
    /// [`Lattice::check_moment_maps`]), at the line's energy (a cavity's energy gain
    /// is not applied here: see [`Lattice::track_energy`]).
    pub fn maps(&self) -> Vec<Map7> {
        self.elements
            .iter()
            .map(|e| e.element.optics().map(&self.rel))
            .collect()
    }

    /// The beam moments and reference energy at every element boundary.
    pub fn track_energy(&self) -> Result<Tracked> {
        self.check_moment_maps()?;
        let (mu, cov) = beam_moments(&self.beam);
        tracking::forward(self, self.elements.len(), mu, cov)
    }

    /// The beam moments (mu, cov) at the exit of every element, propagated element by element;
    /// an error only where a cavity takes the energy below the rest energy.
    pub fn track(&self) -> Result<Vec<(Vec7, Map7)>> {
        let t = self.track_energy()?;
        Ok(t.mu.into_iter().zip(t.cov).skip(1).collect())
    }

    /// The measurements from a [`Lattice::track`] result.
    pub fn measure(&self, tracked: &[(Vec7, Map7)]) -> Vec<f64> {
        self.measurements
            .iter()
            .map(|m| {
                let (mu, cov) = &tracked[m.element];
                m.quantity.evaluate(mu, cov) - m.offset
            })
            .collect()
    }
}

fn parse_measurement(
    at: &str,
    text: &str,
    by_name: &HashMap<String, usize>,
    elements: &[NamedElement],
) -> Result<Measurement> {
    let (owner, quantity) = text.split_once('.').ok_or_else(|| {
        Error::Config(format!(
            "{at}: \"{text}\" is not a measurement ELEMENT.quantity"
        ))
    })?;
    let element = *by_name
        .get(owner)
        .ok_or_else(|| Error::Config(format!("{at}: \"{text}\": no element named \"{owner}\"")))?;
    let quantity = QUANTITIES
        .iter()
        .find(|(name, _)| *name == quantity)
        .map(|(_, q)| *q)
        .ok_or_else(|| {
            let known: Vec<&str> = QUANTITIES.iter().map(|(n, _)| *n).collect();
            Error::Config(format!(
                "{at}: \"{text}\": unknown quantity \"{quantity}\" (known: {})",
                known.join(", ")
            ))
        })?;
    let offset = match (&elements[element].element, quantity) {
        (Element::Marker(m), Quantity::Mu(i)) => m.centroid_offset(i),
        _ => 0.0,
    };
    Ok(Measurement {
        element,
        quantity,
        offset,
    })
}
