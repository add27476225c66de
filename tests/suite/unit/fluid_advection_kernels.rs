//! The advection kernels' two compilations (generic x86-64 and AVX2, picked at run time) give
//! the same bits, forward (on f64 and on dual numbers) and adjoint, for every scheme, through the
//! public operators with the wide path allowed and forbidden. The integration tests check the
//! kernels against a reference on whatever path this CPU dispatches to; this checks both.
//! (Other tests may run while the wide path is forbidden: by this very claim their results do
//! not change.)

use diffmpc::fluid::advection::{advect, advect_vjp, set_wide_kernels, AdvectionScratch, Scheme};
use diffmpc::fluid::grid::Grid;
use diffmpc::fluid::real::{Dual, Real};

fn random(n: usize, seed: u64) -> Vec<f64> {
    let mut s = seed.wrapping_mul(6364136223846793005) | 1;
    (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
        })
        .collect()
}

fn bits<T: Real>(v: &[T]) -> Vec<[u64; 2]> {
    v.iter()
        .map(|x| [x.part(0).to_bits(), x.part(T::PARTS - 1).to_bits()])
        .collect()
}

fn forward<T: Real>(
    g: &Grid,
    scheme: Scheme,
    ux: &[T],
    uy: &[T],
) -> (Vec<[u64; 2]>, Vec<[u64; 2]>) {
    let start: Vec<T> = random(g.cells(), 9).into_iter().map(T::cst).collect();
    let (mut ox, mut oy) = (start.clone(), start);
    let mut scratch = AdvectionScratch::<T>::new(g);
    advect(
        g,
        scheme,
        0.3 * g.h,
        ux,
        uy,
        0.7,
        &mut ox,
        &mut oy,
        &mut scratch,
    );
    (bits(&ox), bits(&oy))
}

fn adjoint(g: &Grid, scheme: Scheme, ux: &[f64], uy: &[f64]) -> (Vec<[u64; 2]>, Vec<[u64; 2]>) {
    let (obx, oby) = (random(g.cells(), 5), random(g.cells(), 6));
    let start = random(g.cells(), 7);
    let (mut bx, mut by) = (start.clone(), start);
    let mut scratch = AdvectionScratch::<f64>::new(g);
    advect_vjp(
        g,
        scheme,
        0.3 * g.h,
        ux,
        uy,
        0.7,
        &obx,
        &oby,
        &mut bx,
        &mut by,
        &mut scratch,
    );
    (bits(&bx), bits(&by))
}

#[test]
fn generic_and_wide_kernels_agree_bit_for_bit() {
    for (nx, ny) in [(6, 4), (9, 13), (16, 24)] {
        let g = Grid::new(nx, ny, 0.1 * nx as f64, 0.1 * ny as f64);
        let (ux, uy) = (random(g.cells(), 1), random(g.cells(), 2));
        let dual = |v: &[f64], seed| -> Vec<Dual> {
            v.iter()
                .zip(random(g.cells(), seed))
                .map(|(&v, d)| Dual::new(v, d))
                .collect()
        };
        let (dx, dy) = (dual(&ux, 3), dual(&uy, 4));
        let run = || {
            let mut out = Vec::new();
            for scheme in [Scheme::Upwind, Scheme::VanLeer, Scheme::Central] {
                out.push(forward(&g, scheme, &ux, &uy));
                out.push(forward(&g, scheme, &dx, &dy));
                out.push(adjoint(&g, scheme, &ux, &uy));
            }
            out
        };
        let previous = set_wide_kernels(true);
        let wide = run();
        set_wide_kernels(false);
        let generic = run();
        set_wide_kernels(previous);
        assert!(wide == generic, "{nx}×{ny}: the two compilations differ");
    }
}
