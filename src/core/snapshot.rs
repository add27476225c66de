//! Snapshots: the byte blobs that `save` writes and `restore` reads back (MPC, estimator, MHE,
//! and a closed loop of them, which nests their blobs).
//!
//! One layout for every object, all integers little-endian:
//!
//! | bytes | field |
//! | --- | --- |
//! | 8 | magic `DMPCSNAP` |
//! | 4 | format version ([`FORMAT_VERSION`]) |
//! | 4 | kind ([`SnapshotKind`]: 1 MPC, 2 estimator, 3 MHE, 4 closed loop) |
//! | 8 | plant fingerprint (FNV-1a 64 of the plant's kind, dims, layouts, nominal input and θ) |
//! | 8 | setup fingerprint (FNV-1a 64 of the object's options and structure) |
//! | 8 | payload length p |
//! | p | payload: the object's run-time state |
//! | 8 | checksum: FNV-1a 64 of every byte before it |
//!
//! Floats are stored as their IEEE-754 bit patterns, so a restore is bit-exact (NaN payloads and
//! signed zeros included). The fingerprints make a blob "foreign" to an object that was built
//! from another plant or with other options: restoring it would not continue the same loop.
//! FNV-1a is a checksum against truncation and accidental corruption, not against tampering.
//! Readers check, in this order: length, magic, version, checksum, kind, fingerprints, payload;
//! a restore builds the whole new state before it replaces the old one, so a failure changes
//! nothing.

use crate::core::plant::Plant;
use crate::error::{Error, Result};

/// The blob's first eight bytes.
pub const MAGIC: [u8; 8] = *b"DMPCSNAP";
/// The layout version written by this library; blobs of other versions are refused.
pub const FORMAT_VERSION: u32 = 1;
/// Header bytes before the payload (magic, version, kind, two fingerprints, payload length).
pub const HEADER_LEN: usize = 8 + 4 + 4 + 8 + 8 + 8;
/// Bytes after the payload (the checksum).
pub const TRAILER_LEN: usize = 8;

/// Which object a blob belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SnapshotKind {
    Mpc = 1,
    Estimator = 2,
    Mhe = 3,
    ClosedLoop = 4,
}

impl SnapshotKind {
    fn name(code: u32) -> &'static str {
        match code {
            1 => "an MPC controller",
            2 => "a parameter estimator",
            3 => "an MHE",
            4 => "a closed loop",
            _ => "an unknown object",
        }
    }
}

const FNV_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;
const FNV_PRIME: u64 = 0x0000_0100_0000_01b3;

/// FNV-1a 64 over `bytes`, continuing from `hash`.
fn fnv1a(mut hash: u64, bytes: &[u8]) -> u64 {
    for &b in bytes {
        hash ^= u64::from(b);
        hash = hash.wrapping_mul(FNV_PRIME);
    }
    hash
}

/// FNV-1a 64 of a whole byte string.
pub fn checksum(bytes: &[u8]) -> u64 {
    fnv1a(FNV_OFFSET, bytes)
}

/// A running FNV-1a 64 hash of typed values (each prefixed so that `("ab", "c")` and
/// `("a", "bc")` differ).
#[derive(Debug, Clone, Copy)]
pub struct Fingerprint(u64);

impl Default for Fingerprint {
    fn default() -> Self {
        Fingerprint(FNV_OFFSET)
    }
}

impl Fingerprint {
    pub fn new() -> Fingerprint {
        Fingerprint::default()
    }

    pub fn u64(&mut self, v: u64) -> &mut Self {
        self.0 = fnv1a(self.0, &v.to_le_bytes());
        self
    }

    pub fn usize(&mut self, v: usize) -> &mut Self {
        self.u64(v as u64)
    }

    pub fn f64(&mut self, v: f64) -> &mut Self {
        self.u64(v.to_bits())
    }

    pub fn f64s(&mut self, v: &[f64]) -> &mut Self {
        self.usize(v.len());
        for x in v {
            self.f64(*x);
        }
        self
    }

    pub fn usizes(&mut self, v: &[usize]) -> &mut Self {
        self.usize(v.len());
        for x in v {
            self.usize(*x);
        }
        self
    }

    pub fn str(&mut self, s: &str) -> &mut Self {
        self.usize(s.len());
        self.0 = fnv1a(self.0, s.as_bytes());
        self
    }

    pub fn finish(&self) -> u64 {
        self.0
    }
}

/// What identifies a plant without running it: kind, dims, state and output layouts, nominal
/// input and θ. Two configs that differ only in numbers the plant does not expose (e.g. a linear
/// plant's fixed matrix entries) share a fingerprint.
pub fn plant_fingerprint(plant: &dyn Plant) -> u64 {
    let dims = plant.dims();
    Fingerprint::new()
        .str(plant.kind())
        .usize(dims.nx)
        .usize(dims.nu)
        .usize(dims.ny)
        .usize(dims.ntheta)
        .str(&plant.state_layout())
        .str(&plant.output_layout())
        .f64s(&plant.nominal_input())
        .f64s(&plant.nominal_theta())
        .finish()
}

/// Builds a payload of typed values.
#[derive(Debug, Default)]
pub struct Writer {
    bytes: Vec<u8>,
}

impl Writer {
    pub fn new() -> Writer {
        Writer::default()
    }

    pub fn u64(&mut self, v: u64) {
        self.bytes.extend_from_slice(&v.to_le_bytes());
    }

    pub fn usize(&mut self, v: usize) {
        self.u64(v as u64);
    }

    pub fn bool(&mut self, v: bool) {
        self.bytes.push(u8::from(v));
    }

    pub fn f64(&mut self, v: f64) {
        self.u64(v.to_bits());
    }

    /// A length, then the values.
    pub fn f64s(&mut self, v: &[f64]) {
        self.usize(v.len());
        for x in v {
            self.f64(*x);
        }
    }

    /// A length, then the bytes (a nested blob).
    pub fn bytes(&mut self, v: &[u8]) {
        self.usize(v.len());
        self.bytes.extend_from_slice(v);
    }

    /// A length, then one byte per flag.
    pub fn bools(&mut self, v: &[bool]) {
        self.usize(v.len());
        self.bytes.extend(v.iter().map(|&b| u8::from(b)));
    }

    /// Wraps the payload in the header and checksum of [`SnapshotKind`] `kind`.
    pub fn seal(self, kind: SnapshotKind, plant: u64, setup: u64) -> Vec<u8> {
        let mut blob = Vec::with_capacity(HEADER_LEN + self.bytes.len() + TRAILER_LEN);
        blob.extend_from_slice(&MAGIC);
        blob.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
        blob.extend_from_slice(&(kind as u32).to_le_bytes());
        blob.extend_from_slice(&plant.to_le_bytes());
        blob.extend_from_slice(&setup.to_le_bytes());
        blob.extend_from_slice(&(self.bytes.len() as u64).to_le_bytes());
        blob.extend_from_slice(&self.bytes);
        let sum = checksum(&blob);
        blob.extend_from_slice(&sum.to_le_bytes());
        blob
    }
}

fn refuse(message: String) -> Error {
    Error::InvalidArgument(format!("snapshot: {message}"))
}

fn le_u32(bytes: &[u8]) -> u32 {
    u32::from_le_bytes(bytes.try_into().expect("4 bytes"))
}

fn le_u64(bytes: &[u8]) -> u64 {
    u64::from_le_bytes(bytes.try_into().expect("8 bytes"))
}

/// Checks a blob's header and checksum against the object restoring it and returns a reader of
/// its payload. `plant` and `setup` are the restoring object's own fingerprints.
pub fn open(blob: &[u8], kind: SnapshotKind, plant: u64, setup: u64) -> Result<Reader<'_>> {
    let expected = SnapshotKind::name(kind as u32);
    if blob.len() < 8 || blob[..8] != MAGIC {
        return Err(refuse(format!(
            "these {} bytes are not a diffmpc snapshot (no DMPCSNAP magic at the start)",
            blob.len()
        )));
    }
    if blob.len() < HEADER_LEN + TRAILER_LEN {
        return Err(refuse(format!(
            "truncated: {} bytes, shorter than the {}-byte header and checksum",
            blob.len(),
            HEADER_LEN + TRAILER_LEN
        )));
    }
    let version = le_u32(&blob[8..12]);
    if version != FORMAT_VERSION {
        return Err(refuse(format!(
            "format version {version}, this library reads version {FORMAT_VERSION} only"
        )));
    }
    let payload_len = le_u64(&blob[32..40]);
    let total = (HEADER_LEN + TRAILER_LEN) as u64;
    if payload_len.checked_add(total) != Some(blob.len() as u64) {
        return Err(refuse(format!(
            "truncated or extended: the header announces {payload_len} payload bytes, so {} \
             bytes in all, but {} were given",
            payload_len.saturating_add(total),
            blob.len()
        )));
    }
    let body = blob.len() - TRAILER_LEN;
    let stored = le_u64(&blob[body..]);
    let computed = checksum(&blob[..body]);
    if stored != computed {
        return Err(refuse(format!(
            "corrupted: the checksum is {stored:#018x}, the bytes give {computed:#018x}"
        )));
    }
    let code = le_u32(&blob[12..16]);
    if code != kind as u32 {
        return Err(refuse(format!(
            "foreign: it was saved from {}, not {expected}",
            SnapshotKind::name(code)
        )));
    }
    if le_u64(&blob[16..24]) != plant {
        return Err(refuse(format!(
            "foreign: it was saved from {expected} on another plant (kind, dims, layouts or \
             nominal values differ)"
        )));
    }
    if le_u64(&blob[24..32]) != setup {
        return Err(refuse(format!(
            "foreign: it was saved from {expected} with other options or another structure \
             (horizon, solver, objective terms, window ...); create the object as it was created \
             before saving"
        )));
    }
    Ok(Reader {
        data: &blob[HEADER_LEN..body],
        pos: 0,
    })
}

/// Reads a payload's typed values back; every read is bounds-checked.
pub struct Reader<'a> {
    data: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8]> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.data.len());
        match end {
            Some(end) => {
                let bytes = &self.data[self.pos..end];
                self.pos = end;
                Ok(bytes)
            }
            None => Err(refuse(format!(
                "malformed payload: {what} needs {n} bytes at offset {}, {} are left",
                self.pos,
                self.data.len() - self.pos
            ))),
        }
    }

    pub fn u64(&mut self, what: &str) -> Result<u64> {
        Ok(le_u64(self.take(8, what)?))
    }

    pub fn usize(&mut self, what: &str) -> Result<usize> {
        let v = self.u64(what)?;
        usize::try_from(v).map_err(|_| refuse(format!("malformed payload: {what} = {v}")))
    }

    pub fn bool(&mut self, what: &str) -> Result<bool> {
        match self.take(1, what)?[0] {
            0 => Ok(false),
            1 => Ok(true),
            other => Err(refuse(format!(
                "malformed payload: {what} is {other}, not a flag"
            ))),
        }
    }

    pub fn f64(&mut self, what: &str) -> Result<f64> {
        Ok(f64::from_bits(self.u64(what)?))
    }

    /// A length-prefixed vector; the length is checked against the bytes left before anything
    /// is allocated.
    pub fn f64s(&mut self, what: &str) -> Result<Vec<f64>> {
        let n = self.usize(what)?;
        let bytes = self.take(n.saturating_mul(8), what)?;
        Ok(bytes
            .chunks_exact(8)
            .map(|c| f64::from_bits(le_u64(c)))
            .collect())
    }

    /// A length-prefixed vector that must hold exactly `expected` values.
    pub fn f64s_of(&mut self, what: &str, expected: usize) -> Result<Vec<f64>> {
        let v = self.f64s(what)?;
        if v.len() != expected {
            return Err(refuse(format!(
                "malformed payload: {what} has {} values, expected {expected}",
                v.len()
            )));
        }
        Ok(v)
    }

    /// A length-prefixed byte string (a nested blob), borrowed from the payload.
    pub fn bytes(&mut self, what: &str) -> Result<&'a [u8]> {
        let n = self.usize(what)?;
        self.take(n, what)
    }

    pub fn bools(&mut self, what: &str) -> Result<Vec<bool>> {
        let n = self.usize(what)?;
        let bytes = self.take(n, what)?;
        bytes
            .iter()
            .map(|&b| match b {
                0 => Ok(false),
                1 => Ok(true),
                other => Err(refuse(format!(
                    "malformed payload: {what} holds {other}, not a flag"
                ))),
            })
            .collect()
    }

    /// Fails unless every payload byte was read.
    pub fn finish(self) -> Result<()> {
        if self.pos != self.data.len() {
            return Err(refuse(format!(
                "malformed payload: {} bytes left over after the last field",
                self.data.len() - self.pos
            )));
        }
        Ok(())
    }
}

/// A malformed-payload error for a value that was read but is out of its range.
pub fn malformed(message: String) -> Error {
    refuse(format!("malformed payload: {message}"))
}
