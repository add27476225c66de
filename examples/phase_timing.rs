use std::sync::Arc;
use std::time::Instant;
use diffmpc::fluid::advection::{advect, advect_vjp, AdvectionScratch, Scheme};
use diffmpc::fluid::grid::Grid;
use diffmpc::fluid::pressure::Projection;
use diffmpc::fluid::rheology::{viscous, viscous_vjp, Rheology, ViscousScratch};
use diffmpc::fluid::body::{Ellipse, place_markers, Pose};
use diffmpc::fluid::immersed::*;
fn cpu() -> f64 { let mut ts = libc::timespec{tv_sec:0,tv_nsec:0}; unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut ts); } ts.tv_sec as f64 + ts.tv_nsec as f64*1e-9 }
fn t<F: FnMut()>(name: &str, mut f: F) { f(); let n=50; let c=cpu(); let s=Instant::now(); for _ in 0..n { f(); } println!("{name}: wall {:.3} ms, cpu {:.3} ms", s.elapsed().as_secs_f64()*1e3/n as f64, (cpu()-c)*1e3/n as f64); }
fn main() {
    let g = Grid::new(256,256,10.0,10.0);
    let n = g.cells();
    let ux: Vec<f64> = (0..n).map(|k| 1.0 + 0.1*((k as f64)*0.37).sin()).collect();
    let uy: Vec<f64> = (0..n).map(|k| 0.1*((k as f64)*0.21).cos()).collect();
    let mut ox = vec![0.0; n]; let mut oy = vec![0.0; n];
    let mut sc = AdvectionScratch::new(&g);
    for s in [Scheme::Upwind, Scheme::VanLeer] {
        t(&format!("advect {s:?}"), || advect(&g, s, 1e-3, &ux, &uy, 1e-3, &mut ox, &mut oy, &mut sc));
        let (a,b) = (ox.clone(), oy.clone());
        t(&format!("advect_vjp {s:?}"), || advect_vjp(&g, s, 1e-3, &ux, &uy, 1e-3, &a, &b, &mut ox, &mut oy, &mut sc));
    }
    let r = Rheology::Newtonian{viscosity:1e-3};
    let mut vs = ViscousScratch::<f64>::new(&g, &r);
    t("viscous", || viscous(&g, &r, &ux, &uy, 1e-3, &mut ox, &mut oy, &mut vs));
    let (a,b) = (ox.clone(), oy.clone());
    let mut pb=[0.0;5];
    t("viscous_vjp", || viscous_vjp(&g, &r, &ux, &uy, 1e-3, &a, &b, &mut ox, &mut oy, &mut pb, &mut vs));
    let mut proj = Projection::new(&g);
    let mut p = vec![0.0; n];
    let (mut x, mut y) = (ux.clone(), uy.clone());
    t("project", || proj.project(&g, &mut x, &mut y, &mut p));
    t("project_vjp", || proj.project_vjp(&g, &mut x, &mut y, &ux));
    let body = Ellipse::new(0.5,0.06,298);
    let mut m = Markers::new(298);
    place_markers(&body, &Pose{pitch:0.2,pitch_rate:0.1,heave_rate:0.5,centre_x:3.0,centre_y:5.0}, &mut m);
    let mut w = ForcingWork::new(298);
    t("ib", || { immersed_boundary(&g, &m, 1e-3, &mut x, &mut y, &mut w); });
    let mut bw = ForcingBarWork::new(298); let mut mb = MarkersBar::new(298);
    t("ib_vjp", || { immersed_boundary_vjp(&g, &m, 1e-3, &ux, &uy, &w, Forces{fx:1.0,fy:0.0,p_osc:1.0}, &mut x, &mut y, &mut bw, &mut mb); });
    let _ = Arc::new(0);
}
