//! The framework's physics-free heart (paper §III): the plant contract, rollouts over a horizon and
//! their reverse sweeps with checkpointing, and the strict JSON reader every plant config goes through.

pub mod alloc;
pub mod checkpoint;
pub mod config;
pub mod gradient_check;
pub mod plant;
pub mod point_cache;
pub mod prior;
pub mod rollout;
pub mod snapshot;
