//! The unit tests of single modules, through their public items.

mod beam_body;
mod beam_jet;
mod beam_species;
mod core_alloc;
mod core_checkpoint;
mod core_config;
mod core_point_cache;
mod core_snapshot;
mod fluid_advection_kernels;
mod fluid_probes;
mod optim_adam;
mod optim_qp;
