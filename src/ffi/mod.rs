//! The C ABI (SPEC §2).
