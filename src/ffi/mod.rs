//! The C ABI (SPEC §2): a thin layer of pointer and length checks and conversions over the Rust
//! API, modelled on OSQP (options structs, call status vs solve status) and rustls-ffi (opaque
//! handles, one panic boundary, a generated header).
//!
//! - [`boundary`]: the panic boundary, the thread-local last error, handle locks, array checks.
//! - [`status`]: `DmpcStatus` (the only place `crate::Error` becomes a C code), solve info.
//! - [`plant`], [`mpc`], [`estimator`], [`mhe`]: the four handles.
//! - [`user_plant`]: a plant made of the caller's callbacks; [`gradient_check`]: checking any
//!   plant's VJP against its rollout.
//!
//! `include/diffmpc.h` is generated from this module by cbindgen (`cbindgen.toml`); the test
//! `tests/suite/header.rs` fails when the checked-in header is stale. Only `dmpc_*` symbols leave the
//! shared library (`build.rs`, `src/ffi/exports.map`).

use std::ffi::c_char;

pub mod boundary;
pub mod status;

// cbindgen emits in module order: the header reads plant → controller → estimator → state
// estimator, then user plants and the gradient checker.
pub mod plant;

pub mod mpc;

pub mod estimator;

pub mod mhe;

pub mod user_plant;

pub mod gradient_check;

pub use estimator::DmpcEstimator;
pub use mhe::DmpcMhe;
pub use mpc::DmpcMpc;
pub use plant::DmpcPlant;
pub use status::{DmpcSolveInfo, DmpcSolveStatus, DmpcStatus};

/// Major version of the library (Cargo.toml; checked by tests/suite/header.rs).
pub const DMPC_VERSION_MAJOR: u32 = 0;
/// Minor version of the library.
pub const DMPC_VERSION_MINOR: u32 = 1;
/// Patch version of the library.
pub const DMPC_VERSION_PATCH: u32 = 0;
/// The ABI number, also the soname suffix (`libdiffmpc.so.0`). 0: not yet stable, any release
/// may change it.
pub const DMPC_ABI_VERSION: u32 = 0;

static VERSION: &str = concat!(env!("CARGO_PKG_VERSION"), "\0");

/// The library's version, `"MAJOR.MINOR.PATCH"`, as a static NUL-terminated string (never NULL,
/// never freed). Compare with the header's `DMPC_VERSION_*` to detect a mismatched library.
#[no_mangle]
pub extern "C" fn dmpc_version() -> *const c_char {
    VERSION.as_ptr().cast()
}

/// The ABI number of the loaded library (`DMPC_ABI_VERSION` of the header it was built with).
#[no_mangle]
pub extern "C" fn dmpc_abi_version() -> u32 {
    DMPC_ABI_VERSION
}
