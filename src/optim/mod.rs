//! Optimisation on plain vectors: Adam, projections onto box and rate constraints, a dense convex QP
//! solver, projected quasi-Newton, and Levenberg–Marquardt. Knows nothing about plants.

pub mod adam;
pub mod dense;
pub mod projection;
pub mod qp;
