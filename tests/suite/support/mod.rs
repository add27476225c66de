//! Test oracles and checkers shared by several test modules.

pub mod beam_jacobian;
pub mod qp_reference;
