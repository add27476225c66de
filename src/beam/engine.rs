//! The fast propagation behind the plant: beam moments pushed through a precomputed list of stages,
//! with the reverse (VJP) and forward (JVP) sweeps of that propagation beside it.
//!
//! Each stage is either one *variable* element (one whose keys are inputs or parameters; its map is
//! rebuilt per call) or the merged product of a run of *fixed* elements between variable elements
//! and read-out points (built once). The 7-D moments are carried as independent planes of the
//! phase-space components the measurements can see: τ never feeds x, px, y, py or p at first order,
//! and p is invariant, so τ is dropped. Without x–y coupling (no tilt, no solenoid) the planes are
//! (x, px, p) and (y, py), 3×3 and 2×2 instead of 7×7; otherwise one (x, px, y, py, p) plane.
//!
//! Per stage, with map (A, b) on a plane and stored input (μ, C):
//!
//!     forward   μ' = A μ + b,                C' = A C Aᵀ
//!     reverse   Ā += 2 C̄' A C + μ̄' μᵀ,  b̄ += μ̄',  μ̄ = Aᵀ μ̄',  C̄ = Aᵀ C̄' A   (C̄ symmetric)
//!     tangent   μ̇' = A μ̇ + Ȧ μ + ḃ,       Ċ' = A Ċ Aᵀ + Ȧ C Aᵀ + A C Ȧᵀ
//!
//! When no measurement is a centroid, mu is not propagated at all (the covariance never sees it).
//!
//! The forward states of the last [`FRAMES`] distinct (u, θ) are kept, keyed by their exact bits:
//! an optimiser evaluates h at the N plans of a horizon and then asks for the N VJPs at the same
//! points, and with the frames the VJP is the reverse sweep alone. A hit returns bit-identical
//! results to a recomputation (the same code on the same numbers produced the frame). Likewise
//! each variable element keeps its map and derivative blocks for its last [`MEMO`] distinct
//! values, so an estimator that revisits the same inputs at a new θ only propagates the beam.

use std::ops::Range;

use nalgebra::{SMatrix, SVector};

use super::batch::Batch;
use super::lattice::{Lattice, Quantity};
use super::records::Record;
use super::{Map7, Vec7};
use crate::core::point_cache::PointCache;
use crate::error::{Error, Result};

/// An affine map on one plane.
#[derive(Debug, Clone, Copy)]
pub(super) struct Affine<const N: usize> {
    pub(super) a: SMatrix<f64, N, N>,
    pub(super) b: SVector<f64, N>,
}

impl<const N: usize> Affine<N> {
    pub(super) fn zeros() -> Self {
        Affine {
            a: SMatrix::zeros(),
            b: SVector::zeros(),
        }
    }

    /// The plane's block of a 7×7 affine map.
    pub(super) fn extract(r: &Map7, idx: &[usize; N]) -> Self {
        let mut m = Affine::zeros();
        for (i, &p) in idx.iter().enumerate() {
            for (j, &q) in idx.iter().enumerate() {
                m.a[(i, j)] = r[(p, q)];
            }
            m.b[i] = r[(p, 6)];
        }
        m
    }
}

/// Moments (or their cotangents / tangents) on one plane.
#[derive(Debug, Clone, Copy)]
pub(super) struct Moments<const N: usize> {
    pub(super) mu: SVector<f64, N>,
    pub(super) cov: SMatrix<f64, N, N>,
}

impl<const N: usize> Moments<N> {
    pub(super) fn zeros() -> Self {
        Moments {
            mu: SVector::zeros(),
            cov: SMatrix::zeros(),
        }
    }

    pub(super) fn extract(mu7: &Vec7, cov7: &Map7, idx: &[usize; N]) -> Self {
        let mut m = Moments::zeros();
        for (i, &p) in idx.iter().enumerate() {
            m.mu[i] = mu7[p];
            for (j, &q) in idx.iter().enumerate() {
                m.cov[(i, j)] = cov7[(p, q)];
            }
        }
        m
    }

    /// Adds this plane's part into 7-D (mu, cov).
    pub(super) fn scatter(&self, idx: &[usize; N], mu7: &mut Vec7, cov7: &mut Map7) {
        for (i, &p) in idx.iter().enumerate() {
            mu7[p] += self.mu[i];
            for (j, &q) in idx.iter().enumerate() {
                cov7[(p, q)] += self.cov[(i, j)];
            }
        }
    }
}

#[derive(Debug, Clone, Copy)]
pub(super) enum Stage {
    /// Index into the fixed maps.
    Fixed(usize),
    /// Index of the variable slot.
    Variable(usize),
}

/// How many forward evaluations are kept (see the module doc).
pub const FRAMES: usize = 16;

/// How many record linearisations are kept: an estimation window of up to this many records
/// runs entirely on them.
pub const RECORDS: usize = 64;

/// One plane's maps and states.
#[derive(Debug, Clone)]
pub(super) struct Plane<const N: usize> {
    pub(super) idx: [usize; N],
    fixed: Vec<Affine<N>>,
    /// Variable maps, frame-major: variable[frame * slots + slot].
    variable: Vec<Affine<N>>,
    slots: usize,
    /// States, frame-major: states[frame * width + s] is the input of stage s, width = stages + 1.
    states: Vec<Moments<N>>,
    width: usize,
    /// Tangents of one frame's states (forward mode).
    dots: Vec<Moments<N>>,
    /// Per-slot map cotangents of the last reverse sweep.
    slot_bars: Vec<Affine<N>>,
    /// The last component is p, which every first-order map leaves unchanged: the last row of
    /// every A is e_last exactly, and the kernels skip its products.
    invariant_last: bool,
}

impl<const N: usize> Plane<N> {
    fn new(idx: [usize; N]) -> Self {
        Plane {
            invariant_last: idx.last() == Some(&5),
            idx,
            fixed: vec![],
            variable: vec![],
            slots: 0,
            states: vec![],
            width: 0,
            dots: vec![],
            slot_bars: vec![],
        }
    }

    fn allocate(&mut self, slots: usize, width: usize) {
        self.slots = slots;
        self.width = width;
        self.variable = vec![Affine::zeros(); FRAMES * slots];
        self.states = vec![Moments::zeros(); FRAMES * width];
        self.dots = vec![Moments::zeros(); width];
        self.slot_bars = vec![Affine::zeros(); slots];
    }

    pub(super) fn map(&self, frame: usize, stage: Stage) -> &Affine<N> {
        match stage {
            Stage::Fixed(i) => &self.fixed[i],
            Stage::Variable(slot) => &self.variable[frame * self.slots + slot],
        }
    }

    fn state(&self, frame: usize, s: usize) -> &Moments<N> {
        &self.states[frame * self.width + s]
    }

    fn forward(&mut self, frame: usize, stages: &[Stage], track_mu: bool) {
        let base = frame * self.width;
        for (s, &stage) in stages.iter().enumerate() {
            let m = self.map(frame, stage);
            let input = &self.states[base + s];
            let cov = congruence(&m.a, &input.cov, self.invariant_last);
            let mu = if track_mu {
                m.a * input.mu + m.b
            } else {
                SVector::zeros()
            };
            self.states[base + s + 1] = Moments { mu, cov };
        }
    }

    /// One reverse stage: for a variable stage, accumulates the map cotangent (Ā, b̄) of its
    /// slot; then pulls `bar` back through the stage.
    fn backward_stage(
        &mut self,
        frame: usize,
        s: usize,
        stage: Stage,
        bar: &mut Moments<N>,
        track_mu: bool,
    ) {
        let m = *self.map(frame, stage);
        let last = self.invariant_last;
        // C̄ A, shared by the map cotangent and the pull-back.
        let bar_a = times_map(&bar.cov, &m.a, last);
        if let Stage::Variable(slot) = stage {
            let input = self.state(frame, s);
            // Ā = 2 C̄ A C; an invariant last row has no cotangent (its derivative is zero).
            let rows = if last { N - 1 } else { N };
            let mut a_bar = SMatrix::<f64, N, N>::zeros();
            for i in 0..rows {
                for j in 0..N {
                    let mut v = 0.0;
                    for k in 0..N {
                        v += bar_a[(i, k)] * input.cov[(k, j)];
                    }
                    a_bar[(i, j)] = 2.0 * v;
                }
            }
            if track_mu {
                a_bar += bar.mu * input.mu.transpose();
            }
            let slot_bar = &mut self.slot_bars[slot];
            slot_bar.a += a_bar;
            slot_bar.b += bar.mu;
        }
        if track_mu {
            bar.mu = m.a.transpose() * bar.mu;
        }
        bar.cov = transpose_times(&m.a, &bar_a, last);
    }

    /// ⟨(Ā, b̄) of `slot`, a derivative already in this plane's blocks⟩.
    fn slot_dot_blocks(&self, slot: usize, d: &Affine<N>) -> f64 {
        let bar = &self.slot_bars[slot];
        let mut acc = 0.0;
        for i in 0..N {
            let mut row = bar.b[i] * d.b[i];
            for j in 0..N {
                row += bar.a[(i, j)] * d.a[(i, j)];
            }
            acc += row;
        }
        acc
    }

    /// ⟨(Ā, b̄) of `slot`, the plane's block of a 7×7 map derivative⟩.
    fn slot_dot(&self, slot: usize, d: &Map7) -> f64 {
        let bar = &self.slot_bars[slot];
        let mut acc = 0.0;
        for (i, &p) in self.idx.iter().enumerate() {
            let mut row = bar.b[i] * d[(p, 6)];
            for (j, &q) in self.idx.iter().enumerate() {
                row += bar.a[(i, j)] * d[(p, q)];
            }
            acc += row;
        }
        acc
    }

    /// dots[s + 1] from dots[s] through stage s, with the stage's 7×7 map tangent if it moves.
    fn tangent_stage(&mut self, frame: usize, s: usize, stage: Stage, r_dot: Option<&Map7>) {
        let m = *self.map(frame, stage);
        let input = *self.state(frame, s);
        let dot = &self.dots[s];
        let mut mu = m.a * dot.mu;
        let mut cov = m.a * dot.cov * m.a.transpose();
        if let Some(r_dot) = r_dot {
            let d = Affine::extract(r_dot, &self.idx);
            mu += d.a * input.mu + d.b;
            let cross = d.a * input.cov * m.a.transpose();
            cov += cross + cross.transpose();
        }
        self.dots[s + 1] = Moments { mu, cov };
    }
}

/// A C Aᵀ for a symmetric C, computing the upper triangle only; with `invariant_last` the last
/// row of A is e_last (then the last row of A C is that of C, and (A C Aᵀ)_{i,last} = (A C)_{i,last}).
fn congruence<const N: usize>(
    a: &SMatrix<f64, N, N>,
    c: &SMatrix<f64, N, N>,
    invariant_last: bool,
) -> SMatrix<f64, N, N> {
    let rows = if invariant_last { N - 1 } else { N };
    let mut t = SMatrix::<f64, N, N>::zeros();
    for i in 0..rows {
        for j in 0..N {
            let mut v = 0.0;
            for k in 0..N {
                v += a[(i, k)] * c[(k, j)];
            }
            t[(i, j)] = v;
        }
    }
    if invariant_last {
        for j in 0..N {
            t[(N - 1, j)] = c[(N - 1, j)];
        }
    }
    let mut out = SMatrix::<f64, N, N>::zeros();
    for i in 0..N {
        for j in i..N {
            let v = if invariant_last && j == N - 1 {
                t[(i, N - 1)]
            } else {
                let mut v = 0.0;
                for k in 0..N {
                    v += t[(i, k)] * a[(j, k)];
                }
                v
            };
            out[(i, j)] = v;
            out[(j, i)] = v;
        }
    }
    out
}

/// C̄ A (C̄ symmetric, A with an invariant last row when `invariant_last`).
fn times_map<const N: usize>(
    c_bar: &SMatrix<f64, N, N>,
    a: &SMatrix<f64, N, N>,
    invariant_last: bool,
) -> SMatrix<f64, N, N> {
    let inner = if invariant_last { N - 1 } else { N };
    let mut out = SMatrix::<f64, N, N>::zeros();
    for i in 0..N {
        for j in 0..N {
            let mut v = 0.0;
            for k in 0..inner {
                v += c_bar[(i, k)] * a[(k, j)];
            }
            if invariant_last && j == N - 1 {
                v += c_bar[(i, N - 1)];
            }
            out[(i, j)] = v;
        }
    }
    out
}

/// Aᵀ B where Aᵀ B is known to be symmetric (B = C̄ A): the upper triangle, mirrored.
fn transpose_times<const N: usize>(
    a: &SMatrix<f64, N, N>,
    b: &SMatrix<f64, N, N>,
    invariant_last: bool,
) -> SMatrix<f64, N, N> {
    let inner = if invariant_last { N - 1 } else { N };
    let mut out = SMatrix::<f64, N, N>::zeros();
    for i in 0..N {
        for j in i..N {
            let mut v = 0.0;
            for k in 0..inner {
                v += a[(k, i)] * b[(k, j)];
            }
            if invariant_last && i == N - 1 {
                v += b[(N - 1, j)];
            }
            out[(i, j)] = v;
            out[(j, i)] = v;
        }
    }
    out
}

/// Where a measurement reads: state index, plane 0 or 1, local indices.
#[derive(Debug, Clone, Copy)]
pub(super) struct Readout {
    pub(super) state: usize,
    pub(super) plane: usize,
    pub(super) quantity: Quantity,
}

/// How many distinct value sets of one variable element have their map blocks kept.
pub const MEMO: usize = 16;

/// A variable element's map blocks and, once a VJP asked for them, its derivative blocks (one
/// per varied key), for one value set of its varied keys.
#[derive(Debug, Clone)]
struct SlotMaps<const NA: usize, const NB: usize> {
    map: (Affine<NA>, Affine<NB>),
    derivatives: Vec<(Affine<NA>, Affine<NB>)>,
    has_derivatives: bool,
}

/// The last [`MEMO`] distinct value sets of one variable element, keyed by their exact bits. An
/// estimator re-evaluates the same records (same u) at a new θ every iteration: the magnet maps
/// are then reused and only the beam is propagated again.
type SlotMemo<const NA: usize, const NB: usize> = PointCache<SlotMaps<NA, NB>>;

fn slot_memo<const NA: usize, const NB: usize>(keys: usize) -> SlotMemo<NA, NB> {
    PointCache::new(MEMO, keys, || SlotMaps {
        map: (Affine::zeros(), Affine::zeros()),
        derivatives: vec![(Affine::zeros(), Affine::zeros()); keys],
        has_derivatives: false,
    })
}

/// The stage list and its two planes (NB = 0 when the planes are coupled into one).
#[derive(Debug, Clone)]
pub struct Engine<const NA: usize, const NB: usize> {
    stages: Vec<Stage>,
    a: Plane<NA>,
    b: Plane<NB>,
    readouts: Vec<Readout>,
    /// Measurement indices read at each state.
    reads_at: Vec<Vec<usize>>,
    /// Which (u, θ) each frame holds (the frame's states live in the planes).
    frames: PointCache<()>,
    memos: Vec<SlotMemo<NA, NB>>,
    /// The memo entry each frame's variable maps came from (frame-major).
    frame_entries: Vec<usize>,
    /// Per-record linearisations keyed by the element-key values (see [`super::records`]), and
    /// the element-key values seen by recent propagations: a value set seen a second time (an
    /// estimator's record at a new θ) gets a linearisation, a one-off one (an MPC plan) does not.
    records: PointCache<Record<NA, NB>>,
    sightings: PointCache<()>,
    /// The element-key indices of each variable slot (slot order, keys in slot order).
    slot_pairs: Vec<Range<usize>>,
    /// The incoming beam of the last [`Engine::load_record_beam`], per plane.
    record_beam: (Moments<NA>, Moments<NB>),
    /// An estimation window's records as one linear function of the beam (see [`Batch`]).
    batch: Batch<NA, NB>,
    /// Whether any measurement is a centroid. If none is, mu is not propagated at all: at first
    /// order the covariance never sees the mean, so no output depends on it.
    track_mu: bool,
}

impl<const NA: usize, const NB: usize> Engine<NA, NB> {
    /// Builds the stages from the lattice at its current values; `slot_of[e]` is the variable
    /// slot of element e, if it has one; `key_len` = nu + ntheta. The planes must be closed under
    /// every map.
    pub fn new(
        lattice: &Lattice,
        slot_of: &[Option<usize>],
        slot_keys: &[usize],
        key_len: usize,
        idx_a: [usize; NA],
        idx_b: [usize; NB],
    ) -> Result<Self> {
        let slots = slot_keys.len();
        let mut slot_pairs = Vec::with_capacity(slots);
        let mut pairs = 0;
        for &n in slot_keys {
            slot_pairs.push(pairs..pairs + n);
            pairs += n;
        }
        let mut engine = Engine {
            stages: vec![],
            a: Plane::new(idx_a),
            b: Plane::new(idx_b),
            readouts: vec![],
            reads_at: vec![],
            frames: PointCache::new(FRAMES, key_len, || ()),
            memos: slot_keys.iter().map(|&k| slot_memo(k)).collect(),
            frame_entries: vec![0; FRAMES * slots],
            records: PointCache::new(RECORDS, pairs, Record::default),
            sightings: PointCache::new(RECORDS, pairs, || ()),
            slot_pairs,
            record_beam: (Moments::zeros(), Moments::zeros()),
            batch: Batch::default(),
            track_mu: lattice
                .measurements
                .iter()
                .any(|m| matches!(m.quantity, Quantity::Mu(_))),
        };
        let last_read = lattice
            .measurements
            .iter()
            .map(|m| m.element)
            .max()
            .expect("a plant has measurements");
        let mut pending: Option<Map7> = None;
        let mut reads: Vec<(usize, usize)> = vec![]; // (state, measurement)
        for (e, named) in lattice.elements.iter().enumerate().take(last_read + 1) {
            if let Some(slot) = slot_of[e] {
                engine.flush(&mut pending);
                engine.stages.push(Stage::Variable(slot));
            } else if !named.element.is_identity() {
                let r = named.element.optics().map(&lattice.rel);
                pending = Some(match pending {
                    None => r,
                    Some(p) => r * p,
                });
            }
            let measured: Vec<usize> = lattice
                .measurements
                .iter()
                .enumerate()
                .filter(|(_, m)| m.element == e)
                .map(|(i, _)| i)
                .collect();
            if !measured.is_empty() {
                engine.flush(&mut pending);
                for i in measured {
                    reads.push((engine.stages.len(), i));
                }
            }
        }
        let width = engine.stages.len() + 1;
        engine.readouts = vec![
            Readout {
                state: 0,
                plane: 0,
                quantity: Quantity::Mu(0),
            };
            lattice.measurements.len()
        ];
        engine.reads_at = vec![vec![]; width];
        for (state, i) in reads {
            let (plane, quantity) = engine.locate(lattice.measurements[i].quantity)?;
            engine.readouts[i] = Readout {
                state,
                plane,
                quantity,
            };
            engine.reads_at[state].push(i);
        }
        engine.a.allocate(slots, width);
        engine.b.allocate(slots, width);
        Ok(engine)
    }

    fn flush(&mut self, pending: &mut Option<Map7>) {
        if let Some(r) = pending.take() {
            debug_assert!(p_is_invariant(&r), "a first-order map changed p: {r}");
            self.a.fixed.push(Affine::extract(&r, &self.a.idx));
            self.b.fixed.push(Affine::extract(&r, &self.b.idx));
            self.stages.push(Stage::Fixed(self.a.fixed.len() - 1));
        }
    }

    /// The plane and local indices of a 7-D quantity.
    fn locate(&self, q: Quantity) -> Result<(usize, Quantity)> {
        let find = |i: usize| -> Option<(usize, usize)> {
            if let Some(k) = self.a.idx.iter().position(|&p| p == i) {
                return Some((0, k));
            }
            self.b.idx.iter().position(|&p| p == i).map(|k| (1, k))
        };
        let missing =
            || Error::Unsupported(format!("{q:?} is not carried by the propagation planes"));
        Ok(match q {
            Quantity::Sigma(i) => {
                let (p, k) = find(i).ok_or_else(missing)?;
                (p, Quantity::Sigma(k))
            }
            Quantity::Mu(i) => {
                let (p, k) = find(i).ok_or_else(missing)?;
                (p, Quantity::Mu(k))
            }
            Quantity::Cov(i, j) => {
                let (p, k) = find(i).ok_or_else(missing)?;
                let (p2, l) = find(j).ok_or_else(missing)?;
                if p != p2 {
                    return Err(missing());
                }
                (p, Quantity::Cov(k, l))
            }
        })
    }

    /// The frame holding exactly this (u, θ), if any.
    pub fn find(&self, key: &[f64]) -> Option<usize> {
        self.frames.find(&[key])
    }

    /// The next frame to fill (round robin); invalid until [`Engine::commit`].
    pub fn claim(&mut self) -> usize {
        self.frames.claim()
    }

    /// Marks `frame` as holding the forward pass at `key`.
    pub fn commit(&mut self, frame: usize, key: &[f64]) {
        self.frames.commit(frame, &[key]);
    }

    /// The record linearisation for these element-key values, if one is kept.
    pub fn record(&self, element_values: &[f64]) -> Option<usize> {
        self.records.find(&[element_values])
    }

    pub fn drop_records(&mut self) {
        self.records.clear();
        self.sightings.clear();
    }

    pub fn records_kept(&self) -> usize {
        self.records.len()
    }

    /// Whether these element-key values were seen before; remembers them if not.
    pub fn sighted(&mut self, element_values: &[f64]) -> bool {
        if self.sightings.find(&[element_values]).is_some() {
            return true;
        }
        let e = self.sightings.claim();
        self.sightings.commit(e, &[element_values]);
        false
    }

    /// Keeps the linearisation of `frame`'s maps for `element_values`; `derivatives[k]` is the
    /// 7×7 map derivative of element key k (plant order).
    pub fn linearise(&mut self, frame: usize, element_values: &[f64], derivatives: &[Map7]) {
        let blocks_a: Vec<Affine<NA>> = derivatives
            .iter()
            .map(|d| Affine::extract(d, &self.a.idx))
            .collect();
        let blocks_b: Vec<Affine<NB>> = derivatives
            .iter()
            .map(|d| Affine::extract(d, &self.b.idx))
            .collect();
        let e = self.records.claim();
        let record = self.records.value_mut(e);
        record.a.build(
            &self.a,
            0,
            frame,
            &self.stages,
            &self.readouts,
            &self.reads_at,
            &self.slot_pairs,
            &blocks_a,
        );
        record.b.build(
            &self.b,
            1,
            frame,
            &self.stages,
            &self.readouts,
            &self.reads_at,
            &self.slot_pairs,
            &blocks_b,
        );
        self.records.commit(e, &[element_values]);
    }

    /// The incoming beam for [`Engine::record_outputs`] and [`Engine::record_vjp`].
    pub fn load_record_beam(&mut self, mu7: &Vec7, cov7: &Map7) {
        self.record_beam = (
            Moments::extract(mu7, cov7, &self.a.idx),
            Moments::extract(mu7, cov7, &self.b.idx),
        );
    }

    /// The measurements of record `e` for the loaded beam.
    pub fn record_outputs(&self, e: usize, y: &mut [f64]) {
        let record = self.records.value(e);
        record.a.outputs(&self.record_beam.0, y);
        record.b.outputs(&self.record_beam.1, y);
    }

    /// Reverse rule of [`Engine::record_outputs`]: writes the bars of the element keys marked
    /// in `wanted` into `pair_bars` (zero elsewhere) and the incoming beam's (mū, cov̄) into
    /// `beam_bar` (an out-parameter: returned by value, its 56 doubles were copied twice).
    pub fn record_vjp(
        &self,
        e: usize,
        y_bar: &[f64],
        wanted: &[bool],
        pair_bars: &mut [f64],
        beam_bar: &mut (Vec7, Map7),
    ) -> Result<()> {
        pair_bars.fill(0.0);
        let record = self.records.value(e);
        let mut bar_a = Moments::<NA>::zeros();
        let mut bar_b = Moments::<NB>::zeros();
        record
            .a
            .vjp(&self.record_beam.0, y_bar, wanted, pair_bars, &mut bar_a)?;
        record
            .b
            .vjp(&self.record_beam.1, y_bar, wanted, pair_bars, &mut bar_b)?;
        *beam_bar = (Vec7::zeros(), Map7::zeros());
        bar_a.scatter(&self.a.idx, &mut beam_bar.0, &mut beam_bar.1);
        bar_b.scatter(&self.b.idx, &mut beam_bar.0, &mut beam_bar.1);
        Ok(())
    }

    /// Empties the record batch.
    pub fn batch_clear(&mut self) {
        self.batch.clear();
    }

    /// Appends record linearisation `e` to the batch (measurements `ny` wide).
    pub fn batch_push(&mut self, e: usize, ny: usize) {
        let record = self.records.value(e);
        self.batch.push(&record.a, &record.b, ny);
    }

    pub fn batch_len(&self) -> usize {
        self.batch.len()
    }

    /// The incoming beam the batch is evaluated for.
    pub fn batch_load_beam(&mut self, mu7: &Vec7, cov7: &Map7) {
        self.batch.load_beam(
            &Moments::extract(mu7, cov7, &self.a.idx),
            &Moments::extract(mu7, cov7, &self.b.idx),
        );
    }

    /// Whether [`Engine::batch_outputs`] ran at the loaded beam.
    pub fn batch_evaluated(&self) -> bool {
        self.batch.evaluated()
    }

    /// Every batch record's measurements, record-major.
    pub fn batch_outputs(&mut self, y: &mut [f64]) {
        self.batch.outputs(y);
    }

    /// Reverse rule of [`Engine::batch_outputs`] (after it, at the same beam): the incoming
    /// beam's (mū, cov̄) from every record's ȳ, summed.
    pub fn batch_vjp(&self, y_bar: &[f64]) -> Result<(Vec7, Map7)> {
        let mut bar_a = Moments::<NA>::zeros();
        let mut bar_b = Moments::<NB>::zeros();
        self.batch.vjp(y_bar, &mut bar_a, &mut bar_b)?;
        let mut beam_bar = (Vec7::zeros(), Map7::zeros());
        bar_a.scatter(&self.a.idx, &mut beam_bar.0, &mut beam_bar.1);
        bar_b.scatter(&self.b.idx, &mut beam_bar.0, &mut beam_bar.1);
        Ok(beam_bar)
    }

    /// Each batch output's gradient with respect to the incoming beam, as `row(at, mū, cov̄)`
    /// (`at` its place in the record-major y).
    pub fn batch_jacobian(&self, mut row: impl FnMut(usize, &Vec7, &Map7)) -> Result<()> {
        let (idx_a, idx_b) = (&self.a.idx, &self.b.idx);
        let mut row_a = |at: usize, bar: &Moments<NA>| {
            let mut beam_bar = (Vec7::zeros(), Map7::zeros());
            bar.scatter(idx_a, &mut beam_bar.0, &mut beam_bar.1);
            row(at, &beam_bar.0, &beam_bar.1);
        };
        let mut rows = vec![];
        self.batch.jacobian(
            |at, bar| row_a(at, bar),
            |at, bar: &Moments<NB>| {
                let mut beam_bar = (Vec7::zeros(), Map7::zeros());
                bar.scatter(idx_b, &mut beam_bar.0, &mut beam_bar.1);
                rows.push((at, beam_bar));
            },
        )?;
        for (at, (mu, cov)) in &rows {
            row(at.to_owned(), mu, cov);
        }
        Ok(())
    }

    pub fn load_beam(&mut self, frame: usize, mu7: &Vec7, cov7: &Map7) {
        let (wa, wb) = (self.a.width, self.b.width);
        self.a.states[frame * wa] = Moments::extract(mu7, cov7, &self.a.idx);
        self.b.states[frame * wb] = Moments::extract(mu7, cov7, &self.b.idx);
    }

    /// The same incoming beam in every frame (when no beam key varies).
    pub fn load_beam_everywhere(&mut self, mu7: &Vec7, cov7: &Map7) {
        for f in 0..FRAMES {
            self.load_beam(f, mu7, cov7);
        }
    }

    /// Loads `slot`'s map for `values` (its varied keys) into `frame`, from the memo or, on a
    /// miss, from `build()` (then kept). Returns the memo entry.
    pub fn load_variable_memo(
        &mut self,
        frame: usize,
        slot: usize,
        values: &[f64],
        build: impl FnOnce() -> Map7,
    ) -> usize {
        let memo = &mut self.memos[slot];
        let entry = match memo.find(&[values]) {
            Some(e) => e,
            None => {
                let e = memo.claim();
                let r = build();
                debug_assert!(p_is_invariant(&r), "a first-order map changed p: {r}");
                let maps = memo.value_mut(e);
                maps.map = (
                    Affine::extract(&r, &self.a.idx),
                    Affine::extract(&r, &self.b.idx),
                );
                maps.has_derivatives = false;
                memo.commit(e, &[values]);
                e
            }
        };
        let (ma, mb) = memo.value(entry).map;
        let (sa, sb) = (self.a.slots, self.b.slots);
        self.a.variable[frame * sa + slot] = ma;
        self.b.variable[frame * sb + slot] = mb;
        self.frame_entries[frame * sa + slot] = entry;
        entry
    }

    /// After [`Engine::backward`]: each key̅ of `slot` at `values` into `out` (one per varied
    /// key), from the memo's derivative blocks, or from `derivative(k)` (the 7×7 dR/d(key k)),
    /// which are then kept.
    pub fn slot_vjp_memo(
        &mut self,
        frame: usize,
        slot: usize,
        values: &[f64],
        mut derivative: impl FnMut(usize) -> Map7,
        out: &mut [f64],
    ) {
        // The entry this frame's map came from, if it still holds these values.
        let hint = self.frame_entries[frame * self.a.slots + slot];
        let memo = &mut self.memos[slot];
        let memo_entry = if memo.holds(hint, &[values]) {
            Some(hint)
        } else {
            memo.find(&[values])
        };
        if let Some(e) = memo_entry {
            let (idx_a, idx_b) = (&self.a.idx, &self.b.idx);
            let maps = memo.value_mut(e);
            if !maps.has_derivatives {
                for (k, blocks) in maps.derivatives.iter_mut().enumerate() {
                    let d = derivative(k);
                    *blocks = (Affine::extract(&d, idx_a), Affine::extract(&d, idx_b));
                }
                maps.has_derivatives = true;
            }
            for (o, (da, db)) in out.iter_mut().zip(&maps.derivatives) {
                *o = self.a.slot_dot_blocks(slot, da) + self.b.slot_dot_blocks(slot, db);
            }
        } else {
            for (k, o) in out.iter_mut().enumerate() {
                let d = derivative(k);
                *o = self.slot_vjp(slot, &d);
            }
        }
    }

    pub fn load_variable(&mut self, frame: usize, slot: usize, r: &Map7) {
        debug_assert!(p_is_invariant(r), "a first-order map changed p: {r}");
        let (sa, sb) = (self.a.slots, self.b.slots);
        self.a.variable[frame * sa + slot] = Affine::extract(r, &self.a.idx);
        self.b.variable[frame * sb + slot] = Affine::extract(r, &self.b.idx);
    }

    pub fn forward(&mut self, frame: usize) {
        self.a.forward(frame, &self.stages, self.track_mu);
        self.b.forward(frame, &self.stages, self.track_mu);
    }

    fn value(&self, frame: usize, r: &Readout) -> f64 {
        let v = if r.plane == 0 {
            read(self.a.state(frame, r.state), r.quantity)
        } else {
            read(self.b.state(frame, r.state), r.quantity)
        };
        match r.quantity {
            Quantity::Sigma(_) => v.sqrt(),
            _ => v,
        }
    }

    /// The measurements of a frame.
    pub fn outputs(&self, frame: usize, y: &mut [f64]) {
        for (out, r) in y.iter_mut().zip(&self.readouts) {
            *out = self.value(frame, r);
        }
    }

    /// Reverse sweep of a frame from ȳ: leaves each variable slot's map cotangent for
    /// [`Engine::slot_vjp`] and returns the incoming beam's (mū, cov̄).
    pub fn backward(&mut self, frame: usize, y_bar: &[f64]) -> Result<(Vec7, Map7)> {
        for bar in self.a.slot_bars.iter_mut() {
            *bar = Affine::zeros();
        }
        for bar in self.b.slot_bars.iter_mut() {
            *bar = Affine::zeros();
        }
        let mut bar_a = Moments::<NA>::zeros();
        let mut bar_b = Moments::<NB>::zeros();
        let mut active = false;
        for s in (0..self.a.width).rev() {
            for &i in &self.reads_at[s] {
                if y_bar[i] == 0.0 {
                    continue;
                }
                active = true;
                let r = self.readouts[i];
                let weight = match r.quantity {
                    Quantity::Sigma(_) => {
                        let sigma = self.value(frame, &r);
                        if sigma.is_nan() || sigma <= 0.0 {
                            return Err(Error::Numerical(format!(
                                "beamline: measurement {i} is a beam size of {sigma}: its derivative is infinite"
                            )));
                        }
                        0.5 / sigma
                    }
                    _ => 1.0,
                };
                let g = y_bar[i] * weight;
                if r.plane == 0 {
                    add_readout(&mut bar_a, r.quantity, g);
                } else {
                    add_readout(&mut bar_b, r.quantity, g);
                }
            }
            if s == 0 || !active {
                continue;
            }
            let stage = self.stages[s - 1];
            self.a
                .backward_stage(frame, s - 1, stage, &mut bar_a, self.track_mu);
            self.b
                .backward_stage(frame, s - 1, stage, &mut bar_b, self.track_mu);
        }
        let mut beam_bar = (Vec7::zeros(), Map7::zeros());
        bar_a.scatter(&self.a.idx, &mut beam_bar.0, &mut beam_bar.1);
        bar_b.scatter(&self.b.idx, &mut beam_bar.0, &mut beam_bar.1);
        Ok(beam_bar)
    }

    /// After [`Engine::backward`]: ⟨R̄ of `slot`, dR⟩ for a 7×7 map derivative dR, over the
    /// entries the planes carry (the others cannot reach a measurement).
    pub fn slot_vjp(&self, slot: usize, d: &Map7) -> f64 {
        self.a.slot_dot(slot, d) + self.b.slot_dot(slot, d)
    }

    /// Forward-mode sweep of a frame: ẏ from each slot's map tangent (`None` when the slot does
    /// not move) and the incoming beam's tangent.
    pub fn tangent(
        &mut self,
        frame: usize,
        r_dots: &[Option<Map7>],
        beam_dot: &(Vec7, Map7),
        y_dot: &mut [f64],
    ) {
        self.a.dots[0] = Moments::extract(&beam_dot.0, &beam_dot.1, &self.a.idx);
        self.b.dots[0] = Moments::extract(&beam_dot.0, &beam_dot.1, &self.b.idx);
        for (s, &stage) in self.stages.iter().enumerate() {
            let r_dot = match stage {
                Stage::Variable(slot) => r_dots[slot].as_ref(),
                Stage::Fixed(_) => None,
            };
            self.a.tangent_stage(frame, s, stage, r_dot);
            self.b.tangent_stage(frame, s, stage, r_dot);
        }
        for (out, r) in y_dot.iter_mut().zip(&self.readouts) {
            let dot = if r.plane == 0 {
                read(&self.a.dots[r.state], r.quantity)
            } else {
                read(&self.b.dots[r.state], r.quantity)
            };
            *out = match r.quantity {
                Quantity::Sigma(_) => 0.5 * dot / self.value(frame, r),
                _ => dot,
            };
        }
    }
}

/// Whether the p row of a map is e_p (what the `invariant_last` kernels rely on).
/// A map with a NaN or infinite entry (an absurd element: a 1e308 m drift, a 400 m quadrupole)
/// is not a broken invariant but a numerical failure, which the rollout reports with the step
/// and output (`core::rollout::Finiteness`); only a finite map must keep p.
fn p_is_invariant(r: &Map7) -> bool {
    r.iter().any(|v| !v.is_finite()) || (0..7).all(|j| r[(5, j)] == if j == 5 { 1.0 } else { 0.0 })
}

/// A quantity of one plane's moments; for `Sigma` the variance (the caller takes the root).
fn read<const N: usize>(m: &Moments<N>, q: Quantity) -> f64 {
    match q {
        Quantity::Sigma(i) => m.cov[(i, i)],
        Quantity::Mu(i) => m.mu[i],
        Quantity::Cov(i, j) => m.cov[(i, j)],
    }
}

fn add_readout<const N: usize>(bar: &mut Moments<N>, q: Quantity, g: f64) {
    match q {
        Quantity::Sigma(i) => bar.cov[(i, i)] += g,
        Quantity::Mu(i) => bar.mu[i] += g,
        Quantity::Cov(i, j) => {
            // Kept symmetric: half on each of the two equal entries.
            bar.cov[(i, j)] += 0.5 * g;
            bar.cov[(j, i)] += 0.5 * g;
        }
    }
}
