//! Unit tests of `src/fluid/probes.rs` (moved out of the crate: a `#[cfg(test)]` module makes `cargo test`
//! compile the whole library a second time, as its own test harness).

#[allow(unused_imports)]
use diffmpc::fluid::grid::Grid;
use diffmpc::fluid::probes::*;
#[allow(unused_imports)]
use diffmpc::fluid::real::Real;
#[allow(unused_imports)]
use diffmpc::fluid::step::SolverState;

fn grid() -> Grid {
    Grid::new(8, 6, 1.6, 1.2)
}

#[test]
fn a_probe_on_a_node_reads_that_node_and_between_nodes_their_average() {
    let g = grid();
    let n = g.cells();
    let x: Vec<f64> = (0..3 * n).map(|k| (k as f64).sin()).collect();
    let h = g.h;
    // u_x[2,3] sits at (3h, 3.5h); u_y[2,3] at (2.5h, 4h); P[2,3] at (2.5h, 3.5h).
    let config = ProbeConfig {
        velocity: vec![[3.0 * h, 3.5 * h], [3.5 * h, 3.5 * h]],
        pressure: vec![[2.5 * h, 3.5 * h]],
        ..ProbeConfig::default()
    };
    let probes = Probes::new(&g, &config);
    let mut y = vec![0.0; probes.len()];
    probes.sample(&x, &mut y);
    assert!((y[0] - x[g.idx(2, 3)]).abs() < 1e-15);
    let uy_at = [2.5 * h, 4.0 * h];
    let uy = Probes::new(
        &g,
        &ProbeConfig {
            velocity: vec![uy_at],
            ..ProbeConfig::default()
        },
    );
    let mut yy = [0.0; 2];
    uy.sample(&x, &mut yy);
    assert!((yy[1] - x[n + g.idx(2, 3)]).abs() < 1e-15);
    assert!((y[2] - 0.5 * (x[g.idx(2, 3)] + x[g.idx(3, 3)])).abs() < 1e-15);
    assert!((y[4] - x[2 * n + g.idx(2, 3)]).abs() < 1e-15);
}

#[test]
fn probes_wrap_around_the_periodic_box() {
    let g = grid();
    let x: Vec<f64> = (0..3 * g.cells()).map(|k| (0.3 * k as f64).cos()).collect();
    let p = [0.03, 1.19];
    let shifted = [p[0] + g.lx, p[1] - g.ly];
    let (mut a, mut b) = ([0.0; 3], [0.0; 3]);
    let config = |q| ProbeConfig {
        velocity: vec![q],
        pressure: vec![q],
        ..ProbeConfig::default()
    };
    Probes::new(&g, &config(p)).sample(&x, &mut a);
    Probes::new(&g, &config(shifted)).sample(&x, &mut b);
    for (a, b) in a.iter().zip(&b) {
        assert!((a - b).abs() < 1e-12, "{a} vs {b}");
    }
}

#[test]
fn bilinear_probes_converge_at_second_order_on_a_smooth_field() {
    let point = [0.713, 0.291];
    let f =
        |x: f64, y: f64| (2.0 * std::f64::consts::PI * x).sin() * (std::f64::consts::PI * y).cos();
    let error = |cells: usize| {
        let g = Grid::new(cells, cells, 2.0, 2.0);
        let mut x = vec![0.0; 3 * g.cells()];
        for i in 0..cells {
            for j in 0..cells {
                x[g.idx(i, j)] = f((i as f64 + 1.0) * g.h, (j as f64 + 0.5) * g.h);
            }
        }
        let probes = Probes::new(
            &g,
            &ProbeConfig {
                velocity: vec![point],
                ..ProbeConfig::default()
            },
        );
        let mut y = [0.0; 2];
        probes.sample(&x, &mut y);
        (y[0] - f(point[0], point[1])).abs()
    };
    let (coarse, fine) = (error(32), error(64));
    let order = (coarse / fine).log2();
    // Bilinear interpolation is second order; at one point the leading error terms may
    // partly cancel, so the observed order can exceed 2 (2.5 here) but never fall below it.
    assert!(order > 1.8, "order {order} ({coarse} → {fine})");
}

/// ⟨S x, ȳ⟩ = ⟨x, Sᵀ ȳ⟩ at random points and random vectors.
#[test]
fn the_probe_adjoint_satisfies_the_dot_product_identity() {
    let g = grid();
    let mut s = 12345u64;
    let mut next = || {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (s >> 11) as f64 / (1u64 << 53) as f64
    };
    let config = ProbeConfig {
        velocity: (0..5).map(|_| [next() * g.lx, next() * g.ly]).collect(),
        pressure: (0..3).map(|_| [next() * g.lx, next() * g.ly]).collect(),
        ..ProbeConfig::default()
    };
    let probes = Probes::new(&g, &config);
    let x: Vec<f64> = (0..3 * g.cells()).map(|_| next() - 0.5).collect();
    let y_bar: Vec<f64> = (0..probes.len()).map(|_| next() - 0.5).collect();
    let mut y = vec![0.0; probes.len()];
    probes.sample(&x, &mut y);
    let mut x_bar = vec![0.0; x.len()];
    probes.sample_vjp(&y_bar, &mut x_bar);
    let lhs: f64 = y.iter().zip(&y_bar).map(|(a, b)| a * b).sum();
    let rhs: f64 = x.iter().zip(&x_bar).map(|(a, b)| a * b).sum();
    assert!(
        (lhs - rhs).abs() <= 1e-14 * lhs.abs().max(1.0),
        "{lhs} vs {rhs}"
    );
}

/// The solver-state form reads exactly what the packed form reads, and its adjoint is the
/// packed adjoint: ⟨w S s, ȳ⟩ = ⟨s, w Sᵀ ȳ⟩.
#[test]
fn accumulating_on_a_solver_state_matches_sampling_the_packed_state() {
    let g = grid();
    let n = g.cells();
    let config = ProbeConfig {
        velocity: vec![[0.37, 0.81], [1.51, 0.02]],
        pressure: vec![[0.93, 1.11]],
        ..ProbeConfig::default()
    };
    let probes = Probes::new(&g, &config);
    let x: Vec<f64> = (0..3 * n).map(|k| (0.7 * k as f64).sin()).collect();
    let mut s = SolverState::<f64>::zeros(&g);
    s.ux.copy_from_slice(&x[..n]);
    s.uy.copy_from_slice(&x[n..2 * n]);
    s.p.copy_from_slice(&x[2 * n..]);
    let (mut packed, mut fields) = (vec![0.0; probes.len()], vec![1.0; probes.len()]);
    probes.sample(&x, &mut packed);
    probes.accumulate(&s, 0.25, &mut fields);
    for (p, f) in packed.iter().zip(&fields) {
        assert!((1.0 + 0.25 * p - f).abs() < 1e-15, "{p} vs {f}");
    }
    let y_bar: Vec<f64> = (0..probes.len()).map(|k| (1.3 * k as f64).cos()).collect();
    let mut s_bar = SolverState::<f64>::zeros(&g);
    probes.accumulate_vjp(&y_bar, 0.25, &mut s_bar);
    let lhs: f64 = packed.iter().zip(&y_bar).map(|(a, b)| 0.25 * a * b).sum();
    let rhs: f64 = [(&s.ux, &s_bar.ux), (&s.uy, &s_bar.uy), (&s.p, &s_bar.p)]
        .iter()
        .flat_map(|(a, b)| a.iter().zip(b.iter()).map(|(a, b)| a * b))
        .sum();
    assert!((lhs - rhs).abs() < 1e-14, "{lhs} vs {rhs}");
}
