//! Unit tests of `src/core/checkpoint.rs` (moved out of the crate: a `#[cfg(test)]` module makes `cargo test`
//! compile the whole library a second time, as its own test harness).

#![allow(clippy::needless_range_loop)]

use diffmpc::core::checkpoint::*;
#[allow(unused_imports)]
use diffmpc::error::{Error, Result};

/// A scalar chain s_{i+1} = sin(s_i) + c_i whose adjoint is easy to check by hand.
struct SineChain {
    c: Vec<f64>,
    adjoint: f64,
    visited: Vec<usize>,
}

impl ReverseSweep<f64> for SineChain {
    fn forward(&mut self, i: usize, s: &f64, next: &mut f64) -> Result<()> {
        *next = s.sin() + self.c[i];
        Ok(())
    }
    fn backward(&mut self, i: usize, s: &f64) -> Result<()> {
        self.visited.push(i);
        self.adjoint *= s.cos();
        Ok(())
    }
}

/// The coefficients c_i of [`run`]'s chain.
fn coefficients(n: usize) -> Vec<f64> {
    (0..n).map(|i| 0.3 + 0.01 * (i as f64).cos()).collect()
}

/// [`run`]'s chain, adjoint seeded with 1.
fn chain_of(n: usize) -> SineChain {
    SineChain {
        c: coefficients(n),
        adjoint: 1.0,
        visited: vec![],
    }
}

/// The states at [`first_pass_checkpoints`]`(n, budget)` of a forward run of [`run`]'s chain.
fn kept_states(n: usize, budget: MemoryBudget) -> Vec<f64> {
    let c = coefficients(n);
    let keep = first_pass_checkpoints(n, budget).unwrap();
    let (mut s, mut states) = (0.7, vec![]);
    for i in 0..n {
        if keep.contains(&i) {
            states.push(s);
        }
        s = f64::sin(s) + c[i];
    }
    states
}

fn run(n: usize, budget: MemoryBudget) -> (f64, SweepStats, Vec<usize>) {
    let mut chain = chain_of(n);
    let stats = reverse_sweep(&mut chain, n, &0.7, budget).unwrap();
    (chain.adjoint, stats, chain.visited)
}

#[test]
fn every_budget_visits_each_step_once_in_reverse_and_gives_the_same_adjoint() {
    let n = 137;
    let (reference, _, _) = run(n, MemoryBudget::StoreAll);
    for budget in [
        MemoryBudget::Auto,
        MemoryBudget::States(3),
        MemoryBudget::States(7),
        MemoryBudget::States(30),
    ] {
        let (adjoint, stats, visited) = run(n, budget);
        assert_eq!(visited, (0..n).rev().collect::<Vec<_>>(), "{budget:?}");
        // Same arithmetic in the same order: bitwise equal.
        assert_eq!(adjoint, reference, "{budget:?}");
        if let MemoryBudget::States(k) = budget {
            assert!(
                stats.peak_states <= k,
                "{budget:?}: peak {}",
                stats.peak_states
            );
        }
    }
}

#[test]
fn auto_budget_holds_order_sqrt_n_states_with_one_extra_forward_pass() {
    let n = 10_000;
    let (_, stats, _) = run(n, MemoryBudget::Auto);
    // 2√n + 2 = 202; one extra forward pass means < 2n forward calls.
    assert!(stats.peak_states <= 202, "peak {}", stats.peak_states);
    assert!(
        stats.forward_steps < 2 * n,
        "forward {}",
        stats.forward_steps
    );
}

#[test]
fn a_sweep_from_the_forward_runs_checkpoints_gives_the_same_adjoint_with_one_pass_less() {
    for (n, budget) in [
        (137, MemoryBudget::Auto),
        (137, MemoryBudget::States(7)),
        (137, MemoryBudget::States(3)),
        (137, MemoryBudget::StoreAll),
        (1, MemoryBudget::Auto),
        (4000, MemoryBudget::Auto),
    ] {
        let (reference, full, visited_full) = run(n, budget);
        let keep = first_pass_checkpoints(n, budget).unwrap();
        assert_eq!(keep[0], 0);
        let states = kept_states(n, budget);
        let mut chain = chain_of(n);
        let stats = reverse_sweep_from_checkpoints(&mut chain, n, states, budget).unwrap();
        assert_eq!(chain.visited, visited_full, "{n} {budget:?}");
        assert_eq!(chain.adjoint, reference, "{n} {budget:?}");
        let first_pass = keep.last().copied().unwrap_or(0);
        assert_eq!(
            stats.forward_steps + first_pass,
            full.forward_steps,
            "{n} {budget:?}"
        );
        // Within the budget; a sweep that keeps the checkpoints holds all of them to the end,
        // at most one state more than one that releases them.
        assert!(stats.peak_states <= full.peak_states + 1, "{n} {budget:?}");
        let limit = match budget {
            MemoryBudget::States(k) => k,
            MemoryBudget::StoreAll => n,
            MemoryBudget::Auto => {
                let m = (n as f64).sqrt().ceil() as usize;
                (m + n.div_ceil(m) + 2).min(n)
            }
        };
        assert!(stats.peak_states <= limit, "{n} {budget:?}");
    }
    let mut chain = SineChain {
        c: vec![0.0; 10],
        adjoint: 1.0,
        visited: vec![],
    };
    let err = reverse_sweep_from_checkpoints(&mut chain, 10, vec![], MemoryBudget::Auto);
    assert!(matches!(err, Err(Error::InvalidArgument(_))));
}

/// The sweep of [`run`]'s chain from the checkpoints its forward run keeps.
fn from_checkpoints(n: usize, budget: MemoryBudget) -> (f64, SweepStats) {
    let states = kept_states(n, budget);
    let mut chain = chain_of(n);
    let stats = reverse_sweep_from_checkpoints(&mut chain, n, states, budget).unwrap();
    (chain.adjoint, stats)
}

/// The fewest recomputed steps of any two-level schedule (m checkpoints, segments of ⌈n/m⌉)
/// that fits k states: what the sweep should achieve with a budget between ≈ 2√n and n.
fn best_two_level_recomputation(n: usize, k: usize) -> usize {
    let extra = k - 1;
    // Asking for m segments of ⌈n/m⌉ steps gives ⌈n/⌈n/m⌉⌉ of them.
    (2..=n)
        .map(|m| (n.div_ceil(n.div_ceil(m)), n.div_ceil(m)))
        .filter(|&(count, length)| count < extra && count + length - 2 <= extra)
        .map(|(count, _)| n - count)
        .min()
        .expect("a two-level schedule fits")
}

#[test]
fn a_larger_budget_buys_fewer_recomputed_steps_with_the_same_adjoint() {
    let n = 4000;
    let (reference, _, _) = run(n, MemoryBudget::StoreAll);
    let mut last = usize::MAX;
    for k in [130, 200, 400, 512, 1000, 3000] {
        let budget = MemoryBudget::States(k);
        let (adjoint, stats, visited) = run(n, budget);
        assert_eq!(adjoint, reference, "{k}");
        assert_eq!(visited, (0..n).rev().collect::<Vec<_>>(), "{k}");
        assert!(stats.peak_states <= k, "{k}: peak {}", stats.peak_states);
        // From the forward run's checkpoints, every forward call is a recomputation.
        let (adjoint, stats) = from_checkpoints(n, budget);
        assert_eq!(adjoint, reference, "{k}");
        let recomputed = stats.forward_steps;
        assert_eq!(recomputed, best_two_level_recomputation(n, k), "{k}");
        assert!(recomputed < last, "{k}: {recomputed} after {last}");
        last = recomputed;
    }
    // 512 states at n = 4000 (the 256² swimmer at 768 MiB): 500 segments of 8 steps.
    assert_eq!(best_two_level_recomputation(n, 512), 3500);
}

#[test]
fn a_reusing_sweep_hands_every_buffer_back_and_a_pooled_one_uses_them() {
    let n = 137;
    let budget = MemoryBudget::States(30);
    let (reference, full, _) = run(n, budget);
    let mut states = kept_states(n, budget);
    let mut chain = chain_of(n);
    let original = states.clone();
    let stats = reverse_sweep_reusing(&mut chain, n, &mut states, budget).unwrap();
    assert_eq!(chain.adjoint, reference);
    // Above ≈ 2√n every segment fits whole: the checkpoints were only read and come back as
    // they were, so a second sweep from them (another cotangent) is exact too.
    assert!(stats.checkpoints_kept);
    assert_eq!(states, original);
    let mut again = chain_of(n);
    let stats_again = reverse_sweep_reusing(&mut again, n, &mut states, budget).unwrap();
    assert_eq!(again.adjoint, reference);
    assert_eq!(stats_again, stats);
    // Below it (segments recurse) they are consumed, and every state the sweep held at its
    // peak comes back as a buffer (none leaked, none invented).
    let small = MemoryBudget::States(7);
    let mut few = kept_states(n, small);
    let mut consumed = chain_of(n);
    let small_stats = reverse_sweep_reusing(&mut consumed, n, &mut few, small).unwrap();
    assert_eq!(consumed.adjoint, reference);
    assert!(!small_stats.checkpoints_kept);
    assert_eq!(few.len(), small_stats.peak_states);
    // A cold sweep from buffers (contents ignored: poison them) is the same sweep.
    states.iter_mut().for_each(|v| *v = f64::NAN);
    let mut chain = chain_of(n);
    let pooled = reverse_sweep_pooled(&mut chain, n, &0.7, budget, &mut states).unwrap();
    assert_eq!(chain.adjoint, reference);
    assert_eq!(pooled, full);
    assert_eq!(states.len(), full.peak_states);
}
