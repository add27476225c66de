//! Fallible allocation for buffers whose size comes from a caller's numbers (a horizon, a
//! sequence length, a grid). A library embedded in a control system must never abort its host:
//! `vec![0.0; n]` aborts the process when `n` values do not fit, `try_reserve` returns instead.

use crate::error::{Error, Result};

/// `a · b` for sizes, or an out-of-memory error naming what was being sized.
pub fn checked_size(what: &str, a: usize, b: usize) -> Result<usize> {
    a.checked_mul(b).ok_or_else(|| {
        Error::OutOfMemory(format!(
            "{what}: {a} × {b} values overflow the address space"
        ))
    })
}

/// A vector of `len` copies of `value`, or an out-of-memory error naming `what`.
pub fn try_filled<T: Clone>(what: &str, len: usize, value: T) -> Result<Vec<T>> {
    let mut v = Vec::new();
    v.try_reserve_exact(len).map_err(|_| {
        Error::OutOfMemory(format!(
            "{what}: cannot allocate {len} values of {} bytes",
            std::mem::size_of::<T>()
        ))
    })?;
    v.resize(len, value);
    Ok(v)
}

/// `len` zeros, fallibly (see [`try_filled`]).
pub fn try_zeros(what: &str, len: usize) -> Result<Vec<f64>> {
    try_filled(what, len, 0.0)
}

/// This machine's physical memory in bytes, when the OS says (`sysconf`): the ceiling for a
/// memory budget a caller names, since a budget beyond it can only end in the OOM killer.
pub fn physical_memory_bytes() -> Option<u64> {
    // SAFETY: sysconf only reads system constants; a negative return means "unknown".
    let (pages, page) = unsafe {
        (
            libc::sysconf(libc::_SC_PHYS_PAGES),
            libc::sysconf(libc::_SC_PAGESIZE),
        )
    };
    (pages > 0 && page > 0).then(|| (pages as u64).saturating_mul(page as u64))
}
