//! The crate's one error type. Each variant maps to one C status code in `ffi/`; the message always
//! names the offending argument, key or element so a C caller can act on it.

use thiserror::Error;

#[derive(Debug, Clone, PartialEq, Error)]
pub enum Error {
    /// A value is outside its allowed range or contradicts another (inverted bounds, horizon 0, ...).
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
    /// A slice has the wrong number of values for the plant's dimensions.
    #[error("length mismatch: {0}")]
    LengthMismatch(String),
    /// NaN or infinity where a finite number is required.
    #[error("non-finite input: {0}")]
    NonFinite(String),
    /// A JSON config is malformed, has an unknown key, a wrong type, or a physically impossible value.
    #[error("bad config: {0}")]
    Config(String),
    /// The computation itself failed: blow-up, CFL violation, divergence, singular system.
    #[error("numerical failure: {0}")]
    Numerical(String),
    /// The operation exists in the API but this plant does not provide it (e.g. a JVP).
    #[error("unsupported: {0}")]
    Unsupported(String),
    /// A progress callback asked to stop.
    #[error("cancelled: {0}")]
    Cancelled(String),
    /// A user callback (a callback plant's step, step_vjp, ...) returned non-zero; the message
    /// names the callback and carries the callback's own message.
    #[error("callback failed: {0}")]
    Callback(String),
    /// A buffer sized by the caller's numbers could not be allocated (or its size overflows).
    #[error("out of memory: {0}")]
    OutOfMemory(String),
}

pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    /// Prefixes the message with where it happened, keeping the variant.
    pub fn context(self, what: &str) -> Error {
        match self {
            Error::InvalidArgument(m) => Error::InvalidArgument(format!("{what}: {m}")),
            Error::LengthMismatch(m) => Error::LengthMismatch(format!("{what}: {m}")),
            Error::NonFinite(m) => Error::NonFinite(format!("{what}: {m}")),
            Error::Config(m) => Error::Config(format!("{what}: {m}")),
            Error::Numerical(m) => Error::Numerical(format!("{what}: {m}")),
            Error::Unsupported(m) => Error::Unsupported(format!("{what}: {m}")),
            Error::Cancelled(m) => Error::Cancelled(format!("{what}: {m}")),
            Error::Callback(m) => Error::Callback(format!("{what}: {m}")),
            Error::OutOfMemory(m) => Error::OutOfMemory(format!("{what}: {m}")),
        }
    }
}

/// Checks that `values` has exactly `expected` entries.
pub fn check_len(what: &str, values: &[f64], expected: usize) -> Result<()> {
    if values.len() != expected {
        return Err(Error::LengthMismatch(format!(
            "{what} has {} values, expected {expected}",
            values.len()
        )));
    }
    Ok(())
}

/// Checks that every entry of `values` is finite, naming the first bad index.
pub fn check_finite(what: &str, values: &[f64]) -> Result<()> {
    match values.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(i) => Err(Error::NonFinite(format!("{what}[{i}] is {}", values[i]))),
    }
}

/// Length and finiteness together: the usual check on a caller's vector.
pub fn check_vector(what: &str, values: &[f64], expected: usize) -> Result<()> {
    check_len(what, values, expected)?;
    check_finite(what, values)
}
