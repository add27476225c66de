//! Unit tests of `src/optim/qp.rs` (moved out of the crate: a `#[cfg(test)]` module makes `cargo test`
//! compile the whole library a second time, as its own test harness).

#[allow(unused_imports)]
use diffmpc::error::{Error, Result};
use diffmpc::optim::qp::*;
#[allow(unused_imports)]
use faer::linalg::solvers::Solve;
#[allow(unused_imports)]
use faer::{Col, ColRef, Mat, Side};
#[allow(unused_imports)]
use std::sync::Arc;

#[test]
fn projection_onto_a_box_is_the_clamp() {
    let g = Mat::<f64>::identity(3, 3);
    let z = [2.0, -3.0, 0.5];
    // minimise ½‖p − z‖² = ½pᵀp − zᵀp over [-1, 1]³, starting from the feasible 0.
    let lin: Vec<f64> = z.iter().map(|v| -v).collect();
    let mut cons = vec![];
    for i in 0..3 {
        cons.push(Constraint::single(i, 1.0, -1.0));
        cons.push(Constraint::single(i, -1.0, -1.0));
    }
    let mut p = [0.0; 3];
    solve_qp(&g, &lin, &cons, &mut p, &mut vec![]).unwrap();
    assert_eq!(p, [1.0, -1.0, 0.5]);
}

#[test]
fn coupled_constraint_matches_the_hand_solution() {
    // min ½‖p − (1, −1)‖² s.t. p0 − p1 ≤ 1: the projection onto the half-plane is (0.5, −0.5).
    let g = Mat::<f64>::identity(2, 2);
    let cons = [Constraint::pair(0, -1.0, 1, 1.0, -1.0)];
    let mut p = [0.0, 0.0];
    solve_qp(&g, &[-1.0, 1.0], &cons, &mut p, &mut vec![]).unwrap();
    assert!(
        (p[0] - 0.5).abs() < 1e-15 && (p[1] + 0.5).abs() < 1e-15,
        "{p:?}"
    );
}

#[test]
fn removing_a_constraint_from_the_factor_matches_refactoring_without_it() {
    // A dense SPD H and six coupled rows; after removing row 2 (and then the first), L Lᵀ must
    // equal A H Aᵀ of the remaining rows to round-off (entries are O(1): 1e-13 absolute).
    let n = 6;
    let h = Mat::<f64>::from_fn(n, n, |i, j| {
        let d = if i == j { 2.0 + i as f64 } else { 0.0 };
        d + 0.3 * (((i * 5 + j * 5) as f64) * 0.7).cos()
    });
    let cons: Vec<Constraint> = (0..6)
        .map(|k| Constraint::pair(k, 1.0 + k as f64 * 0.1, (k + 2) % n, -0.7, 0.0))
        .collect();
    let mut working: Vec<usize> = Vec::new();
    let mut kkt = ReducedKkt::new(n);
    for ci in 0..6 {
        kkt.push(&h, &cons, &working, &cons[ci]).unwrap();
        working.push(ci);
    }
    for w in [2, 0] {
        working.remove(w);
        kkt.remove(w);
        let m = working.len();
        assert_eq!(kkt.len(), m);
        for r in 0..m {
            for c in 0..m {
                let llt: f64 = (0..m).map(|k| kkt.factor(r, k) * kkt.factor(c, k)).sum();
                let column: Vec<f64> = (0..n)
                    .map(|i| {
                        (0..n)
                            .map(|j| h[(i, j)] * dense(&cons[working[c]], n)[j])
                            .sum()
                    })
                    .collect();
                let exact = cons[working[r]].dot(&column);
                assert!((llt - exact).abs() < 1e-13, "({r},{c}): {llt} vs {exact}");
            }
        }
    }
}

fn dense(c: &Constraint, n: usize) -> Vec<f64> {
    let mut v = vec![0.0; n];
    for &(i, a) in c.terms() {
        v[i] += a;
    }
    v
}
