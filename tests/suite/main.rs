//! Every integration test, one module per file, in a single test binary: each binary links the
//! whole crate, so one binary instead of forty cuts the build of `cargo test` by minutes (issue 13).
//! Run one file's tests with `cargo test --release --test suite <module>::`, e.g.
//! `cargo test --release --test suite header::`. A file in this folder that is not listed here is
//! not compiled, so `self_contained::every_test_file_is_a_module_of_the_suite` checks the list.

mod common;
mod support;

/// The IPF closed loop of `examples/ipf_closed_loop.rs` (the example itself, included), shared by
/// the tests that assert the paper's accelerator result on it.
#[path = "../../examples/ipf_closed_loop.rs"]
#[allow(dead_code)]
mod ipf;

mod beam_aperture;
mod beam_cavity;
mod beam_cavity_particles;
mod beam_cheetah;
mod beam_config;
mod beam_dipole_drift_kick_drift;
mod beam_dipole_second_order;
mod beam_elements;
mod beam_energy_path;
mod beam_estimation_batch;
mod beam_gradients;
mod beam_import;
mod beam_ipf_closed_loop;
mod beam_ipf_excitation;
mod beam_particle_plant;
mod beam_particles;
mod beam_physics;
mod beam_space_charge_plant;
mod beam_tdc;
mod closed_loop_estimated_state;
mod closed_loop_linear;
mod estimation_linear;
mod estimation_masks;
mod excitation_prior;
mod exports;
mod ffi;
mod ffi_hostile;
mod ffi_identifiability;
mod ffi_mhe;
mod ffi_snapshot;
mod fluid_gradients;
mod fluid_operators;
mod fluid_physics;
mod fluid_plant;
mod fluid_prior;
mod fluid_probes;
mod fluid_reference;
mod header;
mod identifiability;
mod mhe_linear;
mod mhe_preconditioning;
mod mpc_carried_moments;
mod mpc_constraints;
mod mpc_linear;
mod objective_gradients;
mod objective_runtime;
mod optim_solvers;
mod rollout_gradients;
mod self_contained;
mod snapshot;
mod snapshot_closed_loop;
mod solve_contracts;
mod swimmer_batch;
mod swimmer_carreau_yasuda;
mod swimmer_closed_loop;
mod swimmer_mhe;
mod unit;
mod user_plant;
mod user_plant_reentry;
