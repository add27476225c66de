//! A beamline whose beam is N macro-particles (`"beam": {"kind": "particles", …}`): the same
//! static plant y = h(u; θ) as [`crate::beam::BeamlinePlant`] — same inputs, parameters and
//! measurements, so every controller and estimator runs on it unchanged — with y read from the
//! statistics of tracked particles instead of propagated moments.
//!
//! The incoming particles are x = μ + L z ([`super::sampling`]): z is drawn once from the
//! config's seed, μ and Σ = L Lᵀ come from the beam keys at every call. Element keys are
//! differentiated by the tracker's reverse/forward sweeps; beam keys through the particles'
//! cotangents, the sampling's rule (μ̄, L̄) and the Cholesky factor's rule Σ̄, then the moment
//! beam's own key rule. Each call tracks afresh: nothing is cached between calls, so results
//! never depend on call history.

use super::sampling::{
    block, cholesky, cholesky_jvp, cholesky_vjp, sample, sample_jvp, sample_vjp, standard_normals,
    Mat6, Normal6,
};
use super::tracker::{ParticleMeasurement, ParticleTracker};
use super::ParticleBeam;
use crate::beam::lattice::{Lattice, Path};
use crate::beam::moments::{beam_moments, beam_moments_derivative, beam_moments_vjp, BeamKey};
use crate::beam::{Map7, Vec7};
use crate::core::plant::{Dims, Plant};
use crate::error::{Error, Result};

/// Where a varied value sits in (u, θ).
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

    fn write(self, value: f64, u_bar: &mut [f64], theta_bar: &mut [f64]) {
        match self {
            Source::Input(i) => u_bar[i] = value,
            Source::Parameter(i) => theta_bar[i] = value,
        }
    }
}

/// The `"kind": "beamline"` plant with `beam.kind = "particles"`.
#[derive(Debug, Clone)]
pub struct ParticlePlant {
    lattice: Lattice,
    tracker: ParticleTracker,
    measurements: Vec<ParticleMeasurement>,
    /// Screen misalignments subtracted from centroid readings (constants).
    offsets: Vec<f64>,
    /// The fixed standard normal samples, one per particle.
    normals: Vec<Normal6>,
    /// `beam.total_charge_c` (None: the species' charge per particle).
    total_charge_c: Option<f64>,
    dims: Dims,
    nominal_input: Vec<f64>,
    nominal_theta: Vec<f64>,
    /// Varied element keys (the tracker's paths) and beam keys, with their sources.
    element_paths: Vec<Path>,
    element_sources: Vec<Source>,
    beam_keys: Vec<(BeamKey, Source)>,
}

impl ParticlePlant {
    /// The plant of a lattice read with `beam.kind = "particles"`.
    pub fn new(lattice: Lattice) -> Result<ParticlePlant> {
        let settings = lattice.particle_beam.clone().ok_or_else(|| {
            Error::InvalidArgument(
                "particle plant: the lattice's beam is a moment beam (beam.kind \"moments\")"
                    .into(),
            )
        })?;
        let tracker = settings.tracker(&lattice)?;
        let measurements = ParticleMeasurement::from_lattice(&lattice);
        let offsets = lattice.measurements.iter().map(|m| m.offset).collect();
        let normals = standard_normals(settings.count, settings.seed);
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
        let (mut element_paths, mut element_sources, mut beam_keys) = (vec![], vec![], vec![]);
        for (path, source) in sources {
            match path {
                Path::Element { .. } => {
                    element_paths.push(path);
                    element_sources.push(source);
                }
                Path::Beam(key) => beam_keys.push((key, source)),
                Path::Energy => {
                    return Err(Error::InvalidArgument(format!(
                        "particle plant: {}",
                        crate::beam::lattice::PARTICLE_ENERGY_REFUSAL
                    )))
                }
            }
        }
        let dims = Dims {
            nx: 0,
            nu: lattice.inputs.len(),
            ny: lattice.measurements.len(),
            ntheta: lattice.parameters.len(),
        };
        let nominal_input = lattice.inputs.iter().map(|p| lattice.get(p)).collect();
        let nominal_theta = lattice.parameters.iter().map(|p| lattice.get(p)).collect();
        Ok(ParticlePlant {
            lattice,
            tracker,
            measurements,
            offsets,
            normals,
            total_charge_c: settings.total_charge_c,
            dims,
            nominal_input,
            nominal_theta,
            element_paths,
            element_sources,
            beam_keys,
        })
    }

    pub fn lattice(&self) -> &Lattice {
        &self.lattice
    }

    pub fn tracker(&self) -> &ParticleTracker {
        &self.tracker
    }

    /// The fixed standard normal samples z (one per particle).
    pub fn normals(&self) -> &[Normal6] {
        &self.normals
    }

    /// Writes (u, θ) into the lattice, checks the varied values, and returns the incoming beam,
    /// its mean and the Cholesky factor of its covariance.
    fn prepare(&mut self, u: &[f64], theta: &[f64]) -> Result<(ParticleBeam, Vec7, Mat6)> {
        // The lattice holds no energy path (refused in `new`), so this cannot panic.
        self.lattice.load(u, theta);
        for path in &self.element_paths {
            let Path::Element { index, .. } = *path else {
                continue;
            };
            let named = &self.lattice.elements[index];
            if let Err((key, why)) = named.element.optics().validate() {
                return Err(Error::InvalidArgument(format!(
                    "beamline: {}.{}: {why}",
                    named.name,
                    key.name()
                )));
            }
        }
        for &(key, _) in &self.beam_keys {
            let value = self.lattice.beam.get(key);
            if matches!(key, BeamKey::Sigma(_)) && (value.is_nan() || value <= 0.0) {
                return Err(Error::InvalidArgument(format!(
                    "beamline: beam.{} = {value}: a beam size must be > 0",
                    key.name()
                )));
            }
        }
        let (mu, cov) = beam_moments(&self.lattice.beam);
        let l = cholesky(&block(&cov)).ok_or_else(|| {
            let why = self
                .lattice
                .beam
                .check_positive_definite()
                .err()
                .unwrap_or_else(|| "the beam covariance is not positive definite".into());
            Error::InvalidArgument(format!("beamline: beam: {why}"))
        })?;
        let particles = sample(&mu, &l, &self.normals);
        let mut beam = ParticleBeam::new(particles, &self.lattice.species)?;
        if let Some(q) = self.total_charge_c {
            // Q/N each, as Cheetah's from_parameters(total_charge=Q); constants of the plant.
            let each = q / beam.len() as f64;
            beam.charges_c.fill(each);
        }
        Ok((beam, mu, l))
    }
}

impl Plant for ParticlePlant {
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
        let (beam, _, _) = self.prepare(u, theta)?;
        let values = self
            .tracker
            .measure(&self.lattice, &beam, &self.measurements)?;
        for ((out, v), offset) in y.iter_mut().zip(values).zip(&self.offsets) {
            *out = v - offset;
        }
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
        let (beam, _, l) = self.prepare(u, theta)?;
        let gradient = self.tracker.measure_vjp(
            &self.lattice,
            &beam,
            &self.measurements,
            y_bar,
            &self.element_paths,
        )?;
        u_bar.fill(0.0);
        theta_bar.fill(0.0);
        for (source, bar) in self.element_sources.iter().zip(&gradient.paths) {
            source.write(*bar, u_bar, theta_bar);
        }
        if !self.beam_keys.is_empty() {
            let (mu_bar, l_bar) = sample_vjp(&self.normals, &gradient.particles);
            let mut cov_bar = Map7::zeros();
            cov_bar
                .fixed_view_mut::<6, 6>(0, 0)
                .copy_from(&cholesky_vjp(&l, &l_bar));
            for &(key, source) in &self.beam_keys {
                let bar = beam_moments_vjp(&self.lattice.beam, &mu_bar, &cov_bar, key);
                source.write(bar, u_bar, theta_bar);
            }
        }
        Ok(())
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
        let (beam, _, l) = self.prepare(u, theta)?;
        let path_dots: Vec<f64> = self
            .element_sources
            .iter()
            .map(|s| s.read(u_dot, theta_dot))
            .collect();
        let mut mu_dot = Vec7::zeros();
        let mut cov_dot = Map7::zeros();
        for &(key, source) in &self.beam_keys {
            let dot = source.read(u_dot, theta_dot);
            if dot != 0.0 {
                let (m, c) = beam_moments_derivative(&self.lattice.beam, key);
                mu_dot += m * dot;
                cov_dot += c * dot;
            }
        }
        let l_dot = cholesky_jvp(&l, &block(&cov_dot));
        let particle_dots = sample_jvp(&mu_dot, &l_dot, &self.normals);
        let values = self.tracker.measure_jvp(
            &self.lattice,
            &beam,
            &self.measurements,
            &self.element_paths,
            &path_dots,
            &particle_dots,
        )?;
        y_dot.copy_from_slice(&values);
        Ok(())
    }

    fn clone_box(&self) -> Box<dyn Plant> {
        Box::new(self.clone())
    }

    fn state_layout(&self) -> String {
        "no state: a static plant, y = h(u; theta)".into()
    }
}
