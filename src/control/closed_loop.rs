//! The closed loop of paper §III-F: at every step solve the MPC at (x̂_t, θ̂_t), apply u_t to the
//! true plant, record the (optionally noisy) measurement, and every M steps re-estimate θ over the
//! window (the decoupled scheme). The state is either known (x̂_t = x_t, as in both of the paper's
//! experiments) or estimated from the measurements by a moving-horizon estimator
//! ([`ClosedLoop::with_state_estimator`]); an MHE with `estimate_theta` estimates (x, θ) together
//! (the fully coupled scheme), and then the parameter estimator is not needed (M = 0).

use std::time::Instant;

use crate::control::estimation::Estimator;
use crate::control::mhe::Mhe;
use crate::control::mpc::Mpc;
use crate::control::SolveInfo;
use crate::core::plant::Plant;
use crate::core::snapshot::{
    malformed, open, plant_fingerprint, Fingerprint, SnapshotKind, Writer,
};
use crate::error::{check_vector, Error, Result};

/// Loop settings.
#[derive(Debug, Clone, PartialEq)]
pub struct ClosedLoopOptions {
    /// M: re-estimate θ after every M-th step (1 = every step; 0 = never).
    pub estimate_every: usize,
    /// Standard deviation of additive Gaussian measurement noise per output (empty = none).
    pub noise_std: Vec<f64>,
    pub seed: u64,
}

impl Default for ClosedLoopOptions {
    fn default() -> Self {
        ClosedLoopOptions {
            estimate_every: 1,
            noise_std: Vec::new(),
            seed: 0x5eed,
        }
    }
}

/// Everything that happened in one step.
#[derive(Debug, Clone, PartialEq)]
pub struct StepRecord {
    pub step: usize,
    /// u_t as applied.
    pub u: Vec<f64>,
    /// The true plant's y_t, and what the estimator saw (with noise).
    pub y_true: Vec<f64>,
    pub y_measured: Vec<f64>,
    /// θ̂ used by this step's MPC, and θ̂ after this step's estimation.
    pub theta_used: Vec<f64>,
    pub theta_after: Vec<f64>,
    pub mpc: SolveInfo,
    pub mpc_loss_history: Vec<f64>,
    pub estimation: Option<SolveInfo>,
    pub estimation_loss_history: Vec<f64>,
    /// The state the MPC planned from: x_t itself, or the MHE's x̂_{t|t−1}.
    pub x_used: Vec<f64>,
    /// The true state x_t (the same as `x_used` when the state is known).
    pub x_true: Vec<f64>,
    /// How this step's state-estimation solve ended (None when the state is known).
    pub state_estimation: Option<SolveInfo>,
    pub time_state_estimation_s: f64,
    pub time_mpc_s: f64,
    pub time_plant_s: f64,
    pub time_estimation_s: f64,
}

/// The closed loop: a true plant (with θ_true) controlled by an MPC and watched by an estimator.
pub struct ClosedLoop {
    true_plant: Box<dyn Plant>,
    theta_true: Vec<f64>,
    x: Vec<f64>,
    mpc: Mpc,
    estimator: Estimator,
    theta_hat: Vec<f64>,
    u_prev: Vec<f64>,
    options: ClosedLoopOptions,
    rng: SplitMix64,
    t: usize,
    /// The moving-horizon estimator and its current estimate x̂, when the state is not known.
    state_estimator: Option<(Mhe, Vec<f64>)>,
}

impl ClosedLoop {
    pub fn new(
        mut true_plant: Box<dyn Plant>,
        theta_true: &[f64],
        mpc: Mpc,
        estimator: Estimator,
        theta_guess: &[f64],
        u_initial: &[f64],
        options: ClosedLoopOptions,
    ) -> Result<ClosedLoop> {
        let dims = true_plant.dims();
        check_vector("closed loop: theta_true", theta_true, dims.ntheta)?;
        check_vector("closed loop: theta_guess", theta_guess, dims.ntheta)?;
        check_vector("closed loop: u_initial", u_initial, dims.nu)?;
        if mpc.dims() != dims || estimator.dims() != dims {
            return Err(Error::InvalidArgument(
                "closed loop: the MPC, the estimator and the true plant have different dimensions"
                    .into(),
            ));
        }
        if !options.noise_std.is_empty() {
            check_vector("closed loop: noise_std", &options.noise_std, dims.ny)?;
        }
        let x = true_plant.initial_state()?;
        Ok(ClosedLoop {
            true_plant,
            theta_true: theta_true.to_vec(),
            x,
            mpc,
            estimator,
            theta_hat: theta_guess.to_vec(),
            u_prev: u_initial.to_vec(),
            rng: SplitMix64(options.seed),
            options,
            t: 0,
            state_estimator: None,
        })
    }

    /// Runs the loop on an estimated state: the MPC plans from the MHE's x̂, which starts at the
    /// MHE's arrival prior and is updated from every measurement; the parameter estimator's
    /// records start from x̂ too. The true plant's state is never read by the controller.
    pub fn with_state_estimator(mut self, mhe: Mhe) -> Result<ClosedLoop> {
        if mhe.dims() != self.true_plant.dims() {
            return Err(Error::InvalidArgument(
                "closed loop: the MHE and the true plant have different dimensions".into(),
            ));
        }
        let x_hat = mhe.arrival_prior().to_vec();
        self.state_estimator = Some((mhe, x_hat));
        Ok(self)
    }

    pub fn state_estimator(&self) -> Option<&Mhe> {
        self.state_estimator.as_ref().map(|(m, _)| m)
    }

    /// The moving-horizon estimator, to retune it between steps (its bounds or weights, e.g. a
    /// state known exactly as the window slides); its estimate is read at the next step.
    pub fn state_estimator_mut(&mut self) -> Option<&mut Mhe> {
        self.state_estimator.as_mut().map(|(m, _)| m)
    }

    /// The state the next MPC solve plans from.
    pub fn state_used(&self) -> &[f64] {
        match &self.state_estimator {
            Some((_, x_hat)) => x_hat,
            None => &self.x,
        }
    }

    pub fn mpc(&self) -> &Mpc {
        &self.mpc
    }

    pub fn mpc_mut(&mut self) -> &mut Mpc {
        &mut self.mpc
    }

    pub fn estimator_mut(&mut self) -> &mut Estimator {
        &mut self.estimator
    }

    pub fn theta_hat(&self) -> &[f64] {
        &self.theta_hat
    }

    /// The true plant's current state.
    pub fn state(&self) -> &[f64] {
        &self.x
    }

    /// The true plant's y at the current state and the last applied input, without advancing it
    /// (static plants: the measurement before the first move).
    pub fn measure_current(&mut self) -> Result<Vec<f64>> {
        let dims = self.true_plant.dims();
        let mut x_next = vec![0.0; dims.nx];
        let mut y = vec![0.0; dims.ny];
        self.true_plant
            .step(&self.x, &self.u_prev, &self.theta_true, &mut x_next, &mut y)?;
        Ok(y)
    }

    /// One step of the loop.
    pub fn step(&mut self) -> Result<StepRecord> {
        let dims = self.true_plant.dims();
        let started = Instant::now();
        let x_used = self.state_used().to_vec();
        let solution = self.mpc.solve(&x_used, &self.theta_hat, &self.u_prev)?;
        let time_mpc_s = started.elapsed().as_secs_f64();
        let mpc_loss_history = self.mpc.loss_history().to_vec();

        let started = Instant::now();
        let mut x_next = vec![0.0; dims.nx];
        let mut y_true = vec![0.0; dims.ny];
        self.true_plant.step(
            &self.x,
            &solution.u_apply,
            &self.theta_true,
            &mut x_next,
            &mut y_true,
        )?;
        let time_plant_s = started.elapsed().as_secs_f64();
        let mut y_measured = y_true.clone();
        for (y, s) in y_measured.iter_mut().zip(&self.options.noise_std) {
            *y += s * self.rng.gaussian();
        }
        self.estimator
            .push(&x_used, &solution.u_apply, &y_measured)?;

        let theta_used = self.theta_hat.clone();
        let started = Instant::now();
        let state_estimation = match &mut self.state_estimator {
            Some((mhe, x_hat)) => {
                mhe.push(&solution.u_apply, &y_measured, None)?;
                let info = mhe.estimate(&mut self.theta_hat)?;
                x_hat.clear();
                x_hat.extend_from_slice(mhe.state_estimate());
                Some(info)
            }
            None => None,
        };
        let time_state_estimation_s = started.elapsed().as_secs_f64();
        let started = Instant::now();
        let m = self.options.estimate_every;
        let (estimation, estimation_loss_history) = if m > 0 && (self.t + 1) % m == 0 {
            let info = self.estimator.estimate(&mut self.theta_hat)?;
            (Some(info), self.estimator.loss_history().to_vec())
        } else {
            (None, Vec::new())
        };
        if self.mpc.objective_mut().has_excitation_schedule() {
            // The excitation term's schedule (issue 12): on while θ̂ is poorly determined. A
            // window with no more residuals than parameters counts as no information.
            let min_eigenvalue = match self.estimator.diagnostics(&self.theta_hat) {
                Ok(d) => d.min_eigenvalue,
                Err(Error::InvalidArgument(_)) => 0.0,
                Err(e) => return Err(e),
            };
            self.mpc.objective_mut().schedule_excitation(min_eigenvalue);
        }
        let time_estimation_s = started.elapsed().as_secs_f64();

        let x_true = std::mem::replace(&mut self.x, x_next);
        self.u_prev.clone_from(&solution.u_apply);
        let record = StepRecord {
            step: self.t,
            u: solution.u_apply,
            y_true,
            y_measured,
            theta_used,
            theta_after: self.theta_hat.clone(),
            mpc: solution.info,
            mpc_loss_history,
            estimation,
            estimation_loss_history,
            x_used,
            x_true,
            state_estimation,
            time_state_estimation_s,
            time_mpc_s,
            time_plant_s,
            time_estimation_s,
        };
        self.t += 1;
        Ok(record)
    }

    /// `steps` steps of the loop.
    pub fn run(&mut self, steps: usize) -> Result<Vec<StepRecord>> {
        (0..steps).map(|_| self.step()).collect()
    }

    /// How many steps the loop has taken (the next step's index).
    pub fn steps_taken(&self) -> usize {
        self.t
    }
}

/// Save and restore (see [`crate::core::snapshot`]): a long run (the paper's 100 swimmer cycles
/// take hours) can stop and go on where it stopped, bit for bit. Saved: the step count, the true
/// plant's state, θ̂, the last applied input, the noise generator's state, the MHE's estimate,
/// and the MPC's, the estimator's and the MHE's own blobs, nested whole (each keeps its own
/// fingerprints and checks). θ_true, the options and whether the state is estimated are the
/// loop's setup: fingerprinted, not saved.
impl ClosedLoop {
    fn snapshot_fingerprints(&self) -> (u64, u64) {
        let mut setup = Fingerprint::new();
        setup
            .str(&format!("{:?}", self.options))
            .f64s(&self.theta_true)
            .u64(u64::from(self.state_estimator.is_some()));
        (plant_fingerprint(self.true_plant.as_ref()), setup.finish())
    }

    /// The loop's run-time state as a versioned, checksummed blob.
    pub fn save(&self) -> Vec<u8> {
        let mut w = Writer::new();
        w.usize(self.t);
        w.f64s(&self.x);
        w.f64s(&self.theta_hat);
        w.f64s(&self.u_prev);
        w.u64(self.rng.0);
        w.bytes(&self.mpc.save());
        w.bytes(&self.estimator.save());
        if let Some((mhe, x_hat)) = &self.state_estimator {
            w.bytes(&mhe.save());
            w.f64s(x_hat);
        }
        let (plant, setup) = self.snapshot_fingerprints();
        w.seal(SnapshotKind::ClosedLoop, plant, setup)
    }

    /// Replaces the run-time state with a blob from [`ClosedLoop::save`] of a loop built from the
    /// same true plant, θ_true and options, with an MPC, estimator and (if any) MHE built as the
    /// saved loop's were. A truncated, corrupted or foreign blob (the nested ones included) is an
    /// error and changes nothing.
    pub fn restore(&mut self, blob: &[u8]) -> Result<()> {
        let (plant, setup) = self.snapshot_fingerprints();
        let mut r = open(blob, SnapshotKind::ClosedLoop, plant, setup)?;
        let dims = self.true_plant.dims();
        let t = r.usize("closed loop: step count")?;
        let x = r.f64s_of("closed loop: the true plant's state", dims.nx)?;
        let theta_hat = r.f64s_of("closed loop: theta_hat", dims.ntheta)?;
        let u_prev = r.f64s_of("closed loop: the last input", dims.nu)?;
        let rng = r.u64("closed loop: the noise generator")?;
        let mpc = r.bytes("closed loop: the MPC")?;
        let estimator = r.bytes("closed loop: the estimator")?;
        let state_estimator = match self.state_estimator {
            Some(_) => Some((
                r.bytes("closed loop: the MHE")?,
                r.f64s_of("closed loop: the MHE's estimate", dims.nx)?,
            )),
            None => None,
        };
        r.finish()?;
        let finite = |v: &[f64]| v.iter().all(|x| x.is_finite());
        if !(finite(&x) && finite(&theta_hat) && finite(&u_prev))
            || state_estimator
                .as_ref()
                .is_some_and(|(_, x_hat)| !finite(x_hat))
        {
            return Err(malformed(
                "closed loop: the state, theta_hat, the last input or the MHE's estimate holds a \
                 non-finite value"
                    .into(),
            ));
        }
        // The nested restores each change nothing when they fail; the ones already applied are
        // rolled back from blobs of their own (which cannot be refused: same object).
        let before = (self.mpc.save(), self.estimator.save());
        self.mpc.restore(mpc)?;
        let nested = self.estimator.restore(estimator).and_then(|()| {
            match (&mut self.state_estimator, &state_estimator) {
                (Some((mhe, _)), Some((blob, _))) => mhe.restore(blob),
                _ => Ok(()),
            }
        });
        if let Err(e) = nested {
            self.mpc.restore(&before.0)?;
            self.estimator.restore(&before.1)?;
            return Err(e);
        }
        if let (Some((_, x_hat)), Some((_, saved))) = (&mut self.state_estimator, state_estimator) {
            *x_hat = saved;
        }
        self.t = t;
        self.x = x;
        self.theta_hat = theta_hat;
        self.u_prev = u_prev;
        self.rng = SplitMix64(rng);
        Ok(())
    }
}

/// A small, seedable generator for measurement noise (SplitMix64 with Box–Muller), so runs are
/// reproducible without a dependency.
#[derive(Debug, Clone)]
pub struct SplitMix64(pub u64);

impl SplitMix64 {
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in (0, 1).
    pub fn uniform(&mut self) -> f64 {
        ((self.next_u64() >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }

    /// Standard normal.
    pub fn gaussian(&mut self) -> f64 {
        let (u1, u2) = (self.uniform(), self.uniform());
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }
}
