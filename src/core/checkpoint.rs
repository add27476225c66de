//! Reverse sweeps over long chains s_{i+1} = F_i(s_i) under a memory budget.
//!
//! The reverse sweep needs every s_i, in reverse order. Storing all n costs O(n) states; instead we
//! store m checkpoints on a first forward pass, then recompute each segment (storing all of its
//! states) just before its reverse pass. With m ≈ √n segments of length ≈ √n the peak is ≈ 2√n
//! states at the price of one extra forward pass; a larger budget buys more, shorter segments and
//! so fewer recomputed steps (n − m). When a budget is tighter than that, segments are split
//! recursively (each level one more forward pass), the classical trade of recursive
//! checkpointing. Horizons of a plant and the solver sub-steps inside a plant both use this.

use crate::error::{Error, Result};

/// The chain to be reversed: `forward` is F_i, `backward` consumes s_i and updates the adjoint the
/// implementor holds (from the cotangent of s_{i+1} to that of s_i). Backward is called exactly
/// once per index, in order n-1, n-2, ..., 0.
pub trait ReverseSweep<S> {
    fn forward(&mut self, index: usize, state: &S, next: &mut S) -> Result<()>;
    fn backward(&mut self, index: usize, state: &S) -> Result<()>;
}

/// How many states may be held at once.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum MemoryBudget {
    /// ≈ 2√n + 2 states: one extra forward pass.
    #[default]
    Auto,
    /// Keep every state: no recomputation.
    StoreAll,
    /// At most this many states alive at once (≥ 3), recursing as deep as needed.
    States(usize),
}

/// What a sweep cost, for tests and benchmarks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SweepStats {
    /// Largest number of states alive at once (checkpoints, segment states and scratch).
    pub peak_states: usize,
    /// Calls of `forward`, including recomputation (a plain forward pass is n - 1 or n).
    pub forward_steps: usize,
    /// Whether a sweep from checkpoints only read them and handed them back intact
    /// ([`reverse_sweep_reusing`]): another sweep at the same point can start from them again.
    pub checkpoints_kept: bool,
}

/// Runs the full reverse sweep of an n-step chain starting at `s0`.
pub fn reverse_sweep<S: Clone>(
    chain: &mut dyn ReverseSweep<S>,
    n: usize,
    s0: &S,
    budget: MemoryBudget,
) -> Result<SweepStats> {
    reverse_sweep_pooled(chain, n, s0, budget, &mut Vec::new())
}

/// [`reverse_sweep`] that takes its state buffers from `buffers` (contents ignored) before
/// allocating any, and leaves every buffer it used there on return (see
/// [`reverse_sweep_reusing`]).
pub fn reverse_sweep_pooled<S: Clone>(
    chain: &mut dyn ReverseSweep<S>,
    n: usize,
    s0: &S,
    budget: MemoryBudget,
    buffers: &mut Vec<S>,
) -> Result<SweepStats> {
    if n == 0 {
        return Ok(SweepStats::default());
    }
    let limit = state_limit(n, budget)?;
    let mut sweeper = Sweeper::new(chain);
    sweeper.pool = std::mem::take(buffers);
    let mut first = sweeper.take(s0);
    first.clone_from(s0);
    let result = sweeper.segment(0, n, first, limit - 1);
    *buffers = std::mem::take(&mut sweeper.pool);
    result?;
    Ok(sweeper.stats)
}

/// The indices i whose states s_i the first forward pass of [`reverse_sweep`] keeps as its
/// top-level checkpoints (always starting with 0). A caller that has just run the chain forward
/// (to evaluate a loss) can keep exactly these states and hand them to
/// [`reverse_sweep_from_checkpoints`], which then skips that pass.
pub fn first_pass_checkpoints(n: usize, budget: MemoryBudget) -> Result<Vec<usize>> {
    if n == 0 {
        return Ok(Vec::new());
    }
    let extra = state_limit(n, budget)? - 1;
    Ok(match top_level(n, extra) {
        TopLevel::Segments(starts) => starts,
        TopLevel::StoreAll | TopLevel::Peel => vec![0],
    })
}

/// [`reverse_sweep`] given the states at [`first_pass_checkpoints`]`(n, budget)`, in that
/// order, from an earlier forward run of the same chain: the same backward calls on the same
/// states (so the same adjoint, bit for bit, when the chain is deterministic), one forward pass
/// fewer.
pub fn reverse_sweep_from_checkpoints<S: Clone>(
    chain: &mut dyn ReverseSweep<S>,
    n: usize,
    mut checkpoints: Vec<S>,
    budget: MemoryBudget,
) -> Result<SweepStats> {
    reverse_sweep_reusing(chain, n, &mut checkpoints, budget)
}

/// [`reverse_sweep_from_checkpoints`] that hands the buffers back, so the next forward run can
/// keep its checkpoints in them: a large budget is hundreds of megabytes of states, and a run
/// that allocated them afresh would pay the page faults of touching them every time.
///
/// When every segment fits whole in the budget (always at the automatic budget or above) the
/// sweep only reads the checkpoints: it recomputes each segment from its checkpoint into other
/// buffers and holds all of them to the end. That is at most one state more than releasing them
/// as it goes, and within the budget (the first segment reversed, the last in time, held them
/// all anyway). Then `checkpoints` comes back holding exactly the same checkpoints, and
/// [`SweepStats::checkpoints_kept`] says so: a second sweep at the same point (another
/// cotangent) needs no forward pass either. Otherwise (a budget below ≈ 2√n, where segments
/// recurse) the checkpoints are consumed and `checkpoints` holds every state buffer the sweep
/// used, contents stale.
pub fn reverse_sweep_reusing<S: Clone>(
    chain: &mut dyn ReverseSweep<S>,
    n: usize,
    checkpoints: &mut Vec<S>,
    budget: MemoryBudget,
) -> Result<SweepStats> {
    let expected = first_pass_checkpoints(n, budget)?;
    if checkpoints.len() != expected.len() {
        return Err(Error::InvalidArgument(format!(
            "reverse sweep of {n} steps: {} checkpoints given, the budget's first pass keeps {}",
            checkpoints.len(),
            expected.len()
        )));
    }
    if n == 0 {
        return Ok(SweepStats {
            checkpoints_kept: true,
            ..SweepStats::default()
        });
    }
    let extra = state_limit(n, budget)? - 1;
    let mut sweeper = Sweeper::new(chain);
    for _ in checkpoints.iter() {
        sweeper.adopt();
    }
    let top = top_level(n, extra);
    // Segment j (0-based from the start) runs [starts[j], ends[j]) with extra − j spare states.
    let segments: Option<Vec<(usize, usize)>> = match &top {
        TopLevel::StoreAll => Some(vec![(0, n)]),
        TopLevel::Segments(starts) => {
            let bounds: Vec<(usize, usize)> = starts
                .iter()
                .enumerate()
                .map(|(j, &a)| (a, starts.get(j + 1).copied().unwrap_or(n)))
                .collect();
            let whole = bounds
                .iter()
                .enumerate()
                .all(|(j, &(a, b))| matches!(top_level(b - a, extra - j), TopLevel::StoreAll));
            whole.then_some(bounds)
        }
        TopLevel::Peel => None,
    };
    if let Some(segments) = segments {
        for (j, &(a, b)) in segments.iter().enumerate().rev() {
            sweeper.store_all_from(a, b, &checkpoints[j])?;
        }
        sweeper.stats.checkpoints_kept = true;
        return Ok(sweeper.stats);
    }
    let mut held: Vec<S> = std::mem::take(checkpoints);
    let result = match top {
        TopLevel::Segments(starts) => sweeper.reverse_segments(&starts, n, held, extra),
        TopLevel::StoreAll | TopLevel::Peel => {
            // (StoreAll kept its checkpoint above.)
            let first = held.pop().expect("one checkpoint");
            sweeper.peel(0, n, first, extra)
        }
    };
    // Every state the sweep consumed went back to its pool (an error may leave a few with the
    // unwound frames; those are simply dropped).
    *checkpoints = std::mem::take(&mut sweeper.pool);
    result?;
    Ok(sweeper.stats)
}

/// The most states a sweep of n steps may hold under `budget`.
fn state_limit(n: usize, budget: MemoryBudget) -> Result<usize> {
    Ok(match budget {
        MemoryBudget::StoreAll => n,
        MemoryBudget::Auto => {
            let m = (n as f64).sqrt().ceil() as usize;
            (m + n.div_ceil(m) + 2).min(n)
        }
        MemoryBudget::States(k) => {
            if k < 3 {
                return Err(Error::InvalidArgument(format!(
                    "checkpoint budget of {k} states is below the minimum of 3"
                )));
            }
            k
        }
    })
}

/// How a range of n steps with `extra` spare states is reversed.
enum TopLevel {
    StoreAll,
    Peel,
    /// Segment starts (the first is the range's start, relative index 0).
    Segments(Vec<usize>),
}

fn top_level(n: usize, extra: usize) -> TopLevel {
    if n <= extra + 1 {
        return TopLevel::StoreAll;
    }
    match segment_count(n, extra) {
        None => TopLevel::Peel,
        Some(m) => {
            let length = n.div_ceil(m);
            TopLevel::Segments((0..m).map(|j| j * length).filter(|&c| c < n).collect())
        }
    }
}

struct Sweeper<'c, S> {
    chain: &'c mut dyn ReverseSweep<S>,
    /// Released buffers, reused so a sweep allocates O(peak) states once, not one per step.
    pool: Vec<S>,
    live: usize,
    stats: SweepStats,
}

impl<'c, S: Clone> Sweeper<'c, S> {
    fn new(chain: &'c mut dyn ReverseSweep<S>) -> Self {
        Sweeper {
            chain,
            pool: Vec::new(),
            live: 0,
            stats: SweepStats::default(),
        }
    }

    fn take(&mut self, like: &S) -> S {
        self.live += 1;
        self.stats.peak_states = self.stats.peak_states.max(self.live);
        self.pool.pop().unwrap_or_else(|| like.clone())
    }

    /// Counts a state handed in from outside as live.
    fn adopt(&mut self) {
        self.live += 1;
        self.stats.peak_states = self.stats.peak_states.max(self.live);
    }

    fn give(&mut self, state: S) {
        self.live -= 1;
        self.pool.push(state);
    }

    fn advance(&mut self, index: usize, state: &S) -> Result<S> {
        let mut next = self.take(state);
        self.stats.forward_steps += 1;
        self.chain.forward(index, state, &mut next)?;
        Ok(next)
    }

    /// Reverses steps [a, b) given s_a (owned, counted live), with at most `extra` more states
    /// alive at once.
    fn segment(&mut self, a: usize, b: usize, s_a: S, extra: usize) -> Result<()> {
        let starts = match top_level(b - a, extra) {
            TopLevel::StoreAll => return self.store_all(a, b, s_a),
            TopLevel::Peel => return self.peel(a, b, s_a, extra),
            TopLevel::Segments(starts) => starts.into_iter().map(|c| a + c).collect::<Vec<_>>(),
        };
        let mut checkpoints: Vec<S> = vec![s_a];
        let mut scratch: Option<S> = None;
        let last_start = *starts.last().expect("at least one segment");
        for i in a..last_start {
            let next = {
                let src = scratch
                    .as_ref()
                    .unwrap_or_else(|| checkpoints.last().unwrap());
                self.advance(i, src)?
            };
            if starts.contains(&(i + 1)) {
                checkpoints.push(next);
                if let Some(old) = scratch.take() {
                    self.give(old);
                }
            } else if let Some(old) = scratch.replace(next) {
                self.give(old);
            }
        }
        self.reverse_segments(&starts, b, checkpoints, extra)
    }

    /// The reverse half of [`Sweeper::segment`]: segment j runs from `starts[j]` to the next
    /// start (the last to `b`) and begins at `checkpoints[j]`.
    fn reverse_segments(
        &mut self,
        starts: &[usize],
        b: usize,
        mut checkpoints: Vec<S>,
        extra: usize,
    ) -> Result<()> {
        for (j, &start) in starts.iter().enumerate().rev() {
            let end = starts.get(j + 1).copied().unwrap_or(b);
            let base = checkpoints.pop().expect("one checkpoint per segment");
            self.segment(start, end, base, extra - j)?;
        }
        Ok(())
    }

    /// The last resort of a tiny budget: recompute each state from s_a with two scratch buffers,
    /// reverse the last step, and shrink the range until the rest can be stored whole.
    fn peel(&mut self, a: usize, b: usize, s_a: S, extra: usize) -> Result<()> {
        let mut end = b;
        while end - a > extra + 1 {
            let mut current: Option<S> = None;
            for i in a..end - 1 {
                let next = self.advance(i, current.as_ref().unwrap_or(&s_a))?;
                if let Some(old) = current.replace(next) {
                    self.give(old);
                }
            }
            let state = current.expect("end - a > 1 leaves at least one step");
            let result = self.chain.backward(end - 1, &state);
            self.give(state);
            result?;
            end -= 1;
        }
        self.store_all(a, end, s_a)
    }

    /// [`Sweeper::store_all`] from a state it only reads (a caller's checkpoint, counted live by
    /// the caller): the same forward and backward calls in the same order.
    fn store_all_from(&mut self, a: usize, b: usize, s_a: &S) -> Result<()> {
        let mut states: Vec<S> = Vec::with_capacity(b - a - 1);
        for i in a..b - 1 {
            let next = self.advance(i, states.last().unwrap_or(s_a))?;
            states.push(next);
        }
        for i in (a + 1..b).rev() {
            let state = states.pop().expect("one state per step after the first");
            let result = self.chain.backward(i, &state);
            self.give(state);
            result?;
        }
        self.chain.backward(a, s_a)
    }

    fn store_all(&mut self, a: usize, b: usize, s_a: S) -> Result<()> {
        let mut states = Vec::with_capacity(b - a);
        states.push(s_a);
        for i in a..b - 1 {
            let next = self.advance(i, states.last().unwrap())?;
            states.push(next);
        }
        for i in (a..b).rev() {
            let state = states.pop().unwrap();
            let result = self.chain.backward(i, &state);
            self.give(state);
            result?;
        }
        Ok(())
    }
}

/// The number of segments for n steps with `extra` spare states. Two levels need, on the forward
/// pass, the checkpoints plus two scratch states (m + 1 spare), and on the reverse pass the
/// checkpoints below the last segment plus that segment stored whole (m − 1 + L − 1 spare, for
/// segments of L = ⌈n/m⌉ steps). Each segment's first state is a checkpoint and the rest are
/// recomputed once, so two levels cost n − m recomputed steps: the shortest segments that fit
/// win, spending the whole budget on fewer recomputations (m + L falls until L ≈ √n and rises
/// after, so the lengths that fit are an interval). When none fits, about half the spare states
/// become checkpoints and the segments recurse with the rest; `None` when not even two
/// checkpoints fit.
fn segment_count(n: usize, extra: usize) -> Option<usize> {
    let longest = 2 * ((n as f64).sqrt().ceil() as usize) + 2;
    for length in 1..=longest.min(n) {
        // [`top_level`] cuts segments of ⌈n/m⌉ steps, so m = ⌈n/L⌉ gives length L exactly.
        let m = n.div_ceil(length);
        if m >= 2 && m < extra && m + length - 2 <= extra {
            return Some(m);
        }
    }
    if extra >= 3 {
        Some(extra.div_ceil(2).clamp(2, extra - 1).min(n))
    } else {
        None
    }
}
