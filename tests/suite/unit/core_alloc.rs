//! Unit tests of `src/core/alloc.rs` (moved out of the crate: a `#[cfg(test)]` module makes `cargo test`
//! compile the whole library a second time, as its own test harness).

use diffmpc::core::alloc::*;
#[allow(unused_imports)]
use diffmpc::error::{Error, Result};

#[test]
fn an_impossible_buffer_is_an_error_not_an_abort() {
    assert!(matches!(
        try_zeros("y", usize::MAX / 8),
        Err(Error::OutOfMemory(_))
    ));
    assert!(matches!(
        checked_size("plan", 1 << 40, 1 << 40),
        Err(Error::OutOfMemory(_))
    ));
    assert_eq!(try_zeros("y", 3).unwrap(), vec![0.0; 3]);
}
