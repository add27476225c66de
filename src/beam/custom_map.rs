//! Cheetah's `CustomTransferMap`: a user's fixed 7×7 affine first-order map R (mu' = R mu,
//! cov' = R cov Rᵀ), with a `length` that only places the element (R does not depend on it, so
//! dR/d(length) = 0).
//!
//! The fast plant carries (x, px, p) and (y, py) (or, coupled, (x, px, y, py, p)) and drops τ
//! (`engine`): that is exact for every map whose p row is e_p and whose τ column feeds nothing
//! but τ. A custom map must therefore have row 6 = e₇ (Cheetah's own check), row 5 = e₆, and
//! R[i][4] = 0 for i ≠ 4; anything else is a config error rather than a silently wrong beam.

use super::optics::{key_table, read_length, Key, Optics};
use super::species::Relativistic;
use super::Map7;
use crate::core::config::{f64_matrix, ConfigObject};
use crate::error::Result;

#[derive(Debug, Clone, PartialEq)]
pub struct CustomMap {
    /// m (placement only)
    pub length: f64,
    /// Boxed: 392 bytes would make every `Element` that large.
    pub map: Box<Map7>,
}

impl CustomMap {
    pub fn from_config(obj: &mut ConfigObject) -> Result<CustomMap> {
        let length = read_length(obj)?;
        let value = obj.required_value("map")?;
        let rows = f64_matrix(&obj.key_path("map"), value)?;
        if rows.len() != 7 || rows.iter().any(|r| r.len() != 7) {
            return Err(obj.error(
                "map",
                format!(
                    "expected a 7×7 matrix, got {} rows of {} entries",
                    rows.len(),
                    rows.first().map_or(0, |r| r.len())
                ),
            ));
        }
        let map = Map7::from_fn(|i, j| rows[i][j]);
        if let Some(why) = unsupported_structure(&map) {
            return Err(obj.error("map", why));
        }
        Ok(CustomMap {
            length,
            map: Box::new(map),
        })
    }
}

/// Why the moment plant cannot carry this map exactly, if it cannot.
pub fn unsupported_structure(r: &Map7) -> Option<String> {
    if r.iter().any(|v| !v.is_finite()) {
        return Some("every entry must be finite".into());
    }
    let unit = |row: usize, j: usize| if j == row { 1.0 } else { 0.0 };
    if (0..7).any(|j| r[(6, j)] != unit(6, j)) {
        return Some("row 6 must be [0, 0, 0, 0, 0, 0, 1] (an affine map)".into());
    }
    if (0..7).any(|j| r[(5, j)] != unit(5, j)) {
        return Some(
            "row 5 must be [0, 0, 0, 0, 0, 1, 0]: the moment plant keeps p = ΔE/(P₀c) invariant \
             (no energy change; see docs/config.md)"
                .into(),
        );
    }
    if let Some(i) = [0, 1, 2, 3].into_iter().find(|&i| r[(i, 4)] != 0.0) {
        return Some(format!(
            "R[{i}][4] = {}: the moment plant drops τ, so τ may feed only τ (column 4 must be zero \
             outside row 4)",
            r[(i, 4)]
        ));
    }
    None
}

impl Optics for CustomMap {
    key_table!("custom transfer map" {
        Length => length,
    });
    fn map(&self, _rel: &Relativistic) -> Map7 {
        *self.map
    }
    fn map_energy_derivative(&self, _rel: &Relativistic) -> Map7 {
        // Energy-independent.
        Map7::zeros()
    }
    fn map_derivative(&self, _rel: &Relativistic, key: Key) -> Map7 {
        match key {
            Key::Length => Map7::zeros(),
            other => unreachable!("a custom transfer map has no key {}", other.name()),
        }
    }
    fn couples_planes(&self, _variable: &[Key]) -> bool {
        let horizontal = [0, 1, 5];
        let vertical = [2, 3];
        horizontal
            .iter()
            .any(|&i| vertical.iter().any(|&j| self.map[(i, j)] != 0.0))
            || vertical
                .iter()
                .any(|&i| horizontal.iter().any(|&j| self.map[(i, j)] != 0.0))
    }
}
