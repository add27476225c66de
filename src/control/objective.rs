//! MPC objective terms (SPEC §1).
use crate::error::Result;

pub struct Objective {}

/// A user-supplied term: loss and its gradient w.r.t. the scaled outputs and the inputs.
pub trait CustomTerm: Send {
    fn evaluate(
        &mut self,
        y: &[f64],
        u: &[f64],
        horizon: usize,
        y_bar: &mut [f64],
        u_bar: &mut [f64],
    ) -> Result<f64>;
}

impl Objective {
    pub fn from_json(_text: &str, _ny: usize, _nu: usize) -> Result<Objective> {
        todo!()
    }
    pub fn add_custom(&mut self, _weight: f64, _term: Box<dyn CustomTerm>) -> Result<()> {
        todo!()
    }
}
