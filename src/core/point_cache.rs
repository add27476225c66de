//! A small cache of values keyed by the exact bits of a point (one or more `f64` slices): the
//! forward frames and element-map memo of the beamline, its per-record linearisations, and the
//! swimmer's forward checkpoints.
//!
//! Keys compare bitwise (`to_bits`), never by tolerance: a hit must give results bit-identical to a
//! recomputation, which only the same numbers guarantee (−0.0 and 0.0 are different points, a NaN
//! is its own point). Entries are replaced round robin; a claimed entry is invalid until committed,
//! so a computation that fails half-way never leaves a key pointing at a half-written value.

/// `capacity` entries of `V`, each valid for one key of `key_len` values.
#[derive(Debug, Clone)]
pub struct PointCache<V> {
    key_len: usize,
    /// The bits of each entry's first key value, scanned first (contiguous, cheap to compare).
    first: Vec<u64>,
    /// capacity × key_len.
    bits: Vec<u64>,
    valid: Vec<bool>,
    values: Vec<V>,
    next: usize,
}

impl<V> PointCache<V> {
    /// `capacity` ≥ 1 entries, each value made by `init` (storage reused by every later point).
    pub fn new(capacity: usize, key_len: usize, mut init: impl FnMut() -> V) -> Self {
        assert!(capacity >= 1, "a point cache needs at least one entry");
        PointCache {
            key_len,
            first: vec![0; capacity],
            bits: vec![0; capacity * key_len],
            valid: vec![false; capacity],
            values: (0..capacity).map(|_| init()).collect(),
            next: 0,
        }
    }

    pub fn capacity(&self) -> usize {
        self.valid.len()
    }

    /// How many entries hold a point.
    pub fn len(&self) -> usize {
        self.valid.iter().filter(|v| **v).count()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Whether entry `e` holds the point whose values are the concatenation of `parts`.
    pub fn holds(&self, e: usize, parts: &[&[f64]]) -> bool {
        if !self.valid[e] {
            return false;
        }
        let mut bits = self.bits[e * self.key_len..(e + 1) * self.key_len].iter();
        for part in parts {
            for v in *part {
                if bits.next() != Some(&v.to_bits()) {
                    return false;
                }
            }
        }
        bits.next().is_none()
    }

    /// The entry holding exactly this point, if any.
    pub fn find(&self, parts: &[&[f64]]) -> Option<usize> {
        debug_assert_eq!(
            parts.iter().map(|p| p.len()).sum::<usize>(),
            self.key_len,
            "a point cache key of the wrong length"
        );
        let first = first_bits(parts);
        (0..self.capacity()).find(|&e| self.first[e] == first && self.holds(e, parts))
    }

    /// An entry that holds no point (its value's storage may still be reused), if any.
    pub fn stale_entry(&self) -> Option<usize> {
        self.valid.iter().position(|v| !v)
    }

    /// The next entry to fill (round robin), invalid until [`PointCache::commit`].
    pub fn claim(&mut self) -> usize {
        let e = self.next;
        self.next = (e + 1) % self.capacity();
        self.valid[e] = false;
        e
    }

    /// Marks entry `e` as holding the point `parts`.
    pub fn commit(&mut self, e: usize, parts: &[&[f64]]) {
        let mut bits = self.bits[e * self.key_len..(e + 1) * self.key_len].iter_mut();
        for part in parts {
            for v in *part {
                *bits.next().expect("a point cache key of the wrong length") = v.to_bits();
            }
        }
        assert!(
            bits.next().is_none(),
            "a point cache key of the wrong length"
        );
        self.first[e] = first_bits(parts);
        self.valid[e] = true;
    }

    pub fn invalidate(&mut self, e: usize) {
        self.valid[e] = false;
    }

    /// Forgets every point (the values' storage is kept).
    pub fn clear(&mut self) {
        self.valid.fill(false);
    }

    pub fn value(&self, e: usize) -> &V {
        &self.values[e]
    }

    pub fn value_mut(&mut self, e: usize) -> &mut V {
        &mut self.values[e]
    }
}

/// The bits of a key's first value (0 for an empty key, which then matches on validity alone).
fn first_bits(parts: &[&[f64]]) -> u64 {
    parts
        .iter()
        .find_map(|p| p.first())
        .map_or(0, |v| v.to_bits())
}
