//! Receding-horizon MPC (paper eqs. 5–6; SPEC §1).
use crate::control::objective::Objective;
use crate::control::SolveInfo;
use crate::core::checkpoint::MemoryBudget;
use crate::core::plant::Plant;
use crate::error::Result;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MpcSolver {
    ProjectedAdam,
    AdamBacktracking,
    ProjectedQuasiNewton,
}

#[derive(Debug, Clone, PartialEq)]
pub struct MpcOptions {
    pub horizon: usize,
    pub solver: MpcSolver,
    pub max_iterations: usize,
    pub learning_rate: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub epsilon: f64,
    pub tolerance: f64,
    pub armijo_c: f64,
    pub backtrack_factor: f64,
    pub max_backtracks: usize,
    pub warm_start: bool,
    pub memory_budget: MemoryBudget,
}

pub struct Mpc {
    _plant: Box<dyn Plant>,
}

pub struct MpcSolution {
    pub u_apply: Vec<f64>,
    pub info: SolveInfo,
}

impl Mpc {
    pub fn new(_plant: Box<dyn Plant>, _options: MpcOptions, _objective: Objective) -> Result<Mpc> {
        todo!()
    }
    pub fn set_bounds(&mut self, _u_min: &[f64], _u_max: &[f64], _du_max: &[f64]) -> Result<()> {
        todo!()
    }
    pub fn set_learning_rates(&mut self, _rates: &[f64]) -> Result<()> {
        todo!()
    }
    pub fn solve(
        &mut self,
        _x_hat: &[f64],
        _theta_hat: &[f64],
        _u_prev: &[f64],
    ) -> Result<MpcSolution> {
        todo!()
    }
    pub fn plan(&self) -> &[f64] {
        todo!()
    }
    pub fn loss_history(&self) -> &[f64] {
        todo!()
    }
    pub fn reset(&mut self) {
        todo!()
    }
}
