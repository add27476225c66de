//! Parameter estimation (paper eqs. 10, 17).
use crate::control::SolveInfo;
use crate::core::plant::Plant;
use crate::error::Result;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EstimatorSolver {
    Adam,
    LevenbergMarquardt,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Reparameterization {
    Identity,
    Scale(f64),
    Log,
}

#[derive(Debug, Clone, PartialEq)]
pub struct EstimatorOptions {
    pub window: usize,
    pub capacity: usize,
    pub solver: EstimatorSolver,
    pub max_iterations: usize,
    pub learning_rate: f64,
    pub tolerance: f64,
    pub output_scale: f64,
}

pub struct Estimator {
    _plant: Box<dyn Plant>,
}

impl Estimator {
    pub fn new(_plant: Box<dyn Plant>, _options: EstimatorOptions) -> Result<Estimator> {
        todo!()
    }
    pub fn set_bounds(&mut self, _theta_min: &[f64], _theta_max: &[f64]) -> Result<()> {
        todo!()
    }
    pub fn set_prior(&mut self, _theta_bar: &[f64], _lambda: f64) -> Result<()> {
        todo!()
    }
    pub fn set_output_weights(&mut self, _weights: &[f64]) -> Result<()> {
        todo!()
    }
    pub fn set_reparameterization(&mut self, _kinds: &[Reparameterization]) -> Result<()> {
        todo!()
    }
    pub fn push(&mut self, _x_start: &[f64], _u: &[f64], _y: &[f64]) -> Result<()> {
        todo!()
    }
    pub fn estimate(&mut self, _theta: &mut [f64]) -> Result<SolveInfo> {
        todo!()
    }
    pub fn loss_history(&self) -> &[f64] {
        todo!()
    }
    pub fn len(&self) -> usize {
        todo!()
    }
}
