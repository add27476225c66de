//! CPU time (not wall time) per call of the beamline plant's hot paths on the IPF lattice, for a
//! shared machine where criterion's wall-clock medians include time spent descheduled. Same
//! operations as `benches/beam.rs`; each is run `--repeat` times and the median is printed.
//!
//!     cargo run --release --example beam_timing [-- --repeat 5] [--estimation-only on|off]

use diffmpc::beam::BeamlinePlant;
use diffmpc::control::estimation::{
    Estimator, EstimatorOptions, EstimatorSolver, Reparameterization,
};
use diffmpc::control::excitation::{
    evaluate_excitation, ExcitationInput, ExcitationSpec, ExcitationVariant,
};
use diffmpc::control::mpc::{Mpc, MpcOptions, MpcSolver};
use diffmpc::control::objective::Objective;
use diffmpc::core::config::parse_json;
use diffmpc::{Dims, Plant, Result};

/// The beamline without its second-order rule: what the excitation term's finite-difference
/// fallback costs on it.
#[derive(Clone)]
struct WithoutSecondOrder(BeamlinePlant);

impl Plant for WithoutSecondOrder {
    fn kind(&self) -> &'static str {
        "beamline without step_jvp_vjp"
    }
    fn dims(&self) -> Dims {
        self.0.dims()
    }
    fn nominal_input(&self) -> Vec<f64> {
        self.0.nominal_input()
    }
    fn nominal_theta(&self) -> Vec<f64> {
        self.0.nominal_theta()
    }
    fn initial_state(&mut self) -> Result<Vec<f64>> {
        self.0.initial_state()
    }
    fn step(
        &mut self,
        x: &[f64],
        u: &[f64],
        th: &[f64],
        xn: &mut [f64],
        y: &mut [f64],
    ) -> Result<()> {
        self.0.step(x, u, th, xn, y)
    }
    #[allow(clippy::too_many_arguments)]
    fn step_vjp(
        &mut self,
        x: &[f64],
        u: &[f64],
        th: &[f64],
        xnb: &[f64],
        yb: &[f64],
        xb: &mut [f64],
        ub: &mut [f64],
        tb: &mut [f64],
    ) -> Result<()> {
        self.0.step_vjp(x, u, th, xnb, yb, xb, ub, tb)
    }
    #[allow(clippy::too_many_arguments)]
    fn step_jvp(
        &mut self,
        x: &[f64],
        u: &[f64],
        th: &[f64],
        xd: &[f64],
        ud: &[f64],
        td: &[f64],
        xnd: &mut [f64],
        yd: &mut [f64],
    ) -> Result<()> {
        self.0.step_jvp(x, u, th, xd, ud, td, xnd, yd)
    }
    fn clone_box(&self) -> Box<dyn Plant> {
        Box::new(self.clone())
    }
}

fn cpu_seconds() -> f64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec through a valid pointer.
    unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut ts) };
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

/// Median over `repeat` runs of the CPU time per call of `op`, in µs.
fn time(repeat: usize, calls: usize, mut op: impl FnMut(usize)) -> f64 {
    let mut samples: Vec<f64> = (0..repeat)
        .map(|_| {
            let start = cpu_seconds();
            for k in 0..calls {
                op(k);
            }
            (cpu_seconds() - start) / calls as f64 * 1e6
        })
        .collect();
    samples.sort_by(f64::total_cmp);
    samples[repeat / 2]
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let repeat = args
        .iter()
        .position(|a| a == "--repeat")
        .and_then(|i| args.get(i + 1))
        .and_then(|s| s.parse().ok())
        .unwrap_or(5);
    let mut plant = BeamlinePlant::from_config(&parse_json(diffmpc::beam::IPF_CONFIG)?)?;
    // 64 distinct points: more than the plant keeps forward frames for.
    let us: Vec<[f64; 7]> = (0..64)
        .map(|i| {
            let d = 1e-3 * i as f64;
            [2.9 + d, -2.1 - d, 1.9 + d, -1.6, 2.5 - d, -2.0, 1.4 + d]
        })
        .collect();
    let theta = [0.0052, 0.0011, 0.0043, 0.0008];
    let y_bar = [0.3, -0.2, 0.5, 0.1, -0.4, 0.7, 1.0, -0.9];
    let mut y = [0.0; 8];
    let (mut u_bar, mut theta_bar) = ([0.0; 7], [0.0; 4]);
    let (mut j_u, mut j_theta) = ([0.0; 56], [0.0; 32]);

    let forward = time(repeat, 200_000, |k| {
        plant
            .step(&[], &us[k % 64], &theta, &mut [], &mut y)
            .unwrap();
    });
    let vjp = time(repeat, 100_000, |k| {
        plant
            .step_vjp(
                &[],
                &us[k % 64],
                &theta,
                &[],
                &y_bar,
                &mut [],
                &mut u_bar,
                &mut theta_bar,
            )
            .unwrap();
    });
    let pair = time(repeat, 100_000, |k| {
        plant
            .step(&[], &us[k % 64], &theta, &mut [], &mut y)
            .unwrap();
        plant
            .step_vjp(
                &[],
                &us[k % 64],
                &theta,
                &[],
                &y_bar,
                &mut [],
                &mut u_bar,
                &mut theta_bar,
            )
            .unwrap();
    });
    let jacobian = time(repeat, 50_000, |k| {
        plant
            .jacobian(&us[k % 64], &theta, &mut j_u, &mut j_theta)
            .unwrap();
    });

    let objective = Objective::from_json(
        r#"{"output_scale": 1000.0, "terms": [
            {"type": "track", "outputs": [6, 7], "reference": [0.01, 0.01], "weight": 1.0},
            {"type": "smooth", "weight": 1e-4},
            {"type": "soft_upper", "outputs": "all", "bound": 0.014, "weight": 1.0}]}"#,
        8,
        7,
    )?;
    let options = MpcOptions {
        horizon: 5,
        solver: MpcSolver::ProjectedAdam,
        max_iterations: 50,
        learning_rate: 1e-2,
        ..MpcOptions::default()
    };
    let mut mpc = Mpc::new(Box::new(plant.clone()), options, objective)?;
    mpc.set_bounds(&[-4.0; 7], &[4.0; 7], &[0.1; 7])?;
    let theta_guess = [0.0065, 0.0007, 0.003375, 0.00126];
    let u0 = [2.8, -2.0, 2.0, -1.7, 2.4, -2.1, 1.5];
    let mpc_step = time(repeat, 500, |_| {
        mpc.reset();
        mpc.solve(&[], &theta_guess, &u0).unwrap();
    });

    let theta_true = [0.005, 0.001, 0.0045, 0.0009];
    let mut records = vec![];
    for u in us.iter().take(11) {
        plant.step(&[], u, &theta_true, &mut [], &mut y)?;
        records.push((*u, y));
    }
    let paper_estimator = |plant: &BeamlinePlant, batching: bool| -> Result<Estimator> {
        let mut estimator = Estimator::new(
            Box::new(plant.clone()),
            EstimatorOptions {
                window: 0,
                solver: EstimatorSolver::Adam,
                max_iterations: 50,
                learning_rate: 1e-3,
                output_scale: 1000.0,
                ..EstimatorOptions::default()
            },
        )?;
        estimator.set_bounds(&[1e-4, 1e-5, 1e-4, 1e-5], &[0.05, 0.01, 0.05, 0.01])?;
        estimator.set_reparameterization(&theta_guess.map(Reparameterization::Scale))?;
        estimator.set_record_batching(batching);
        for (u, y) in &records {
            estimator.push(&[], u, y)?;
        }
        Ok(estimator)
    };
    let mut estimator = paper_estimator(&plant, true)?;
    let mut unbatched = paper_estimator(&plant, false)?;
    // `--estimation-only on|off`: 200 estimates of one path and nothing else (for callgrind:
    // `valgrind --tool=callgrind --toggle-collect='*Estimator*estimate*'`).
    if let Some(path) = args
        .iter()
        .position(|a| a == "--estimation-only")
        .and_then(|i| args.get(i + 1))
    {
        let estimator = if path == "off" {
            &mut unbatched
        } else {
            &mut estimator
        };
        for _ in 0..200 {
            let mut th = theta_guess;
            estimator.estimate(&mut th)?;
        }
        return Ok(());
    }
    let estimation = time(repeat, 200, |_| {
        let mut th = theta_guess;
        estimator.estimate(&mut th).unwrap();
    });
    let estimation_unbatched = time(repeat, 200, |_| {
        let mut th = theta_guess;
        unbatched.estimate(&mut th).unwrap();
    });
    // The same estimation with every evaluation propagating the beam (no record linearisations).
    let mut propagating_plant = plant.clone();
    propagating_plant.set_record_linearisation(false);
    let mut propagating = paper_estimator(&propagating_plant, true)?;
    let propagation_only = time(repeat, 200, |_| {
        let mut th = theta_guess;
        propagating.estimate(&mut th).unwrap();
    });

    // The excitation term's second-order part: ∇_u ⟨c, ∂y/∂θ_i⟩ along θ̇ = e_i, by the exact
    // rule and by the fallback's two VJPs at θ ± h e_i (h as in `control/excitation.rs`).
    let t_dot = [0.0, 1.0, 0.0, 0.0];
    let second_order = time(repeat, 20_000, |k| {
        plant
            .step_jvp_vjp(
                &[],
                &us[k % 64],
                &theta,
                &[],
                &[0.0; 7],
                &t_dot,
                &[],
                &y_bar,
                &mut [],
                &mut u_bar,
                &mut theta_bar,
            )
            .unwrap();
    });
    let h = 6e-6 * 2.9;
    let shifted = |sign: f64| {
        let mut th = theta;
        th[1] += sign * h;
        th
    };
    let (theta_plus, theta_minus) = (shifted(1.0), shifted(-1.0));
    let fallback = time(repeat, 20_000, |k| {
        for th in [&theta_plus, &theta_minus] {
            plant
                .step_vjp(
                    &[],
                    &us[k % 64],
                    th,
                    &[],
                    &y_bar,
                    &mut [],
                    &mut u_bar,
                    &mut theta_bar,
                )
                .unwrap();
        }
    });
    // The whole term (value and plan gradient, N = 5, log det over the 8 sizes in mm).
    let spec = ExcitationSpec {
        variant: ExcitationVariant::LogDet,
        epsilon: 1e-6,
        output_weights: vec![1.0; 8],
        active_below_min_eig: None,
        active: true,
        prior: None,
    };
    let plan: Vec<f64> = us.iter().take(5).flatten().copied().collect();
    let excitation_input = ExcitationInput {
        x0: &[],
        plan: &plan,
        theta: &theta,
        output_scale: &[1000.0; 8],
        weight: 0.1,
    };
    let excitation = time(repeat, 2_000, |_| {
        evaluate_excitation(&mut plant, &spec, &excitation_input, true, &mut None).unwrap();
    });
    let mut without = WithoutSecondOrder(plant.clone());
    let excitation_fallback = time(repeat, 2_000, |_| {
        evaluate_excitation(&mut without, &spec, &excitation_input, true, &mut None).unwrap();
    });

    println!("IPF beamline, CPU time per call (median of {repeat} runs):");
    println!("  forward, 8 sizes                     {forward:9.3} µs");
    println!("  VJP (7 inputs + 4 parameters), cold  {vjp:9.3} µs");
    println!("  forward then VJP at the same point   {pair:9.3} µs");
    println!("  Jacobian 8×11                        {jacobian:9.3} µs");
    println!("  paper MPC step (Adam 50, N = 5)      {mpc_step:9.1} µs");
    println!("  paper estimation (Adam 50, W = 11)   {estimation:9.1} µs");
    println!("    the same, record batching off      {estimation_unbatched:9.1} µs");
    println!("    the same, propagation only         {propagation_only:9.1} µs");
    println!("  step_jvp_vjp along θ̇ = e_1, exact    {second_order:9.3} µs");
    println!("    the fallback's two VJPs at θ ± h e_1 {fallback:9.3} µs");
    println!("  excitation term + gradient (N = 5)   {excitation:9.1} µs");
    println!("    the same, finite-difference fallback {excitation_fallback:9.1} µs");
    Ok(())
}
