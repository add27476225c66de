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

fn run(n: usize, budget: MemoryBudget) -> (f64, SweepStats, Vec<usize>) {
    let c: Vec<f64> = (0..n).map(|i| 0.3 + 0.01 * (i as f64).cos()).collect();
    let mut chain = SineChain {
        c,
        adjoint: 1.0,
        visited: vec![],
    };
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
        let c: Vec<f64> = (0..n).map(|i| 0.3 + 0.01 * (i as f64).cos()).collect();
        let keep = first_pass_checkpoints(n, budget).unwrap();
        assert_eq!(keep[0], 0);
        let (mut s, mut states) = (0.7, vec![]);
        for i in 0..n {
            if keep.contains(&i) {
                states.push(s);
            }
            s = f64::sin(s) + c[i];
        }
        let mut chain = SineChain {
            c,
            adjoint: 1.0,
            visited: vec![],
        };
        let stats = reverse_sweep_from_checkpoints(&mut chain, n, states, budget).unwrap();
        assert_eq!(chain.visited, visited_full, "{n} {budget:?}");
        assert_eq!(chain.adjoint, reference, "{n} {budget:?}");
        let first_pass = keep.last().copied().unwrap_or(0);
        assert_eq!(
            stats.forward_steps + first_pass,
            full.forward_steps,
            "{n} {budget:?}"
        );
        assert!(stats.peak_states <= full.peak_states, "{n} {budget:?}");
    }
    let mut chain = SineChain {
        c: vec![0.0; 10],
        adjoint: 1.0,
        visited: vec![],
    };
    let err = reverse_sweep_from_checkpoints(&mut chain, 10, vec![], MemoryBudget::Auto);
    assert!(matches!(err, Err(Error::InvalidArgument(_))));
}
