//! The swimmer's batches ([`Plant::step_many`], [`Plant::step_jvp_many`]): independent control
//! steps, such as an estimator's records, run side by side on the plant's worker pool instead of
//! one after another.
//!
//! Why: one 256² control step uses two cores at ≈ 80 % (`docs/results/scaling.md`): the pool's
//! fork and join around each of a solver step's dozen parallel loops, and the serial pieces
//! between them, leave a core idle part of the time. Independent control steps have no joins
//! between them, so running them together can fill those gaps, and on a host with more cores
//! than one step uses well, it puts the extra cores to work.
//!
//! Off by default (the config's `side_by_side_records`): on the project's 2-core machine the
//! measured gain was within the machine's noise (`docs/results/scaling.md`, "records side by
//! side"), and each extra job costs a copy of the plant's solvers.
//!
//! How: the last job runs on the plant itself (so a forward keeps its checkpoints for a gradient
//! at the same point, as [`Plant::step`] does); every other job runs on a copy of the plant
//! (`batch_workers`, made at the first batch and kept: its own solvers and buffers, the same
//! config, probes and pool, no checkpoints kept). Each job performs exactly the operations its
//! single call would, so its results are that call's bits whatever ran beside it.
//!
//! The plant's progress callback hears the mean of the jobs' fractions, from one job at a time
//! (the C contract: never concurrently for one plant). Once it asks to stop, or a job fails,
//! every job stops at its next report, and the batch reports the failed job of lowest index
//! among those that failed by themselves.

use std::sync::{Arc, Mutex};

use rayon::prelude::*;

use crate::core::plant::{JobError, Progress};
use crate::error::Result;

use super::plant::SwimmerPlant;

/// One progress callback for all the jobs of a batch.
struct BatchProgress {
    inner: Option<Progress>,
    state: Mutex<ProgressState>,
}

struct ProgressState {
    fractions: Vec<f64>,
    /// The plant's callback asked to stop: every later report hears `false`.
    cancelled: bool,
    /// A job failed: the others stop at their next report.
    failed: bool,
    /// Jobs stopped because another one failed (their errors are not their own).
    stopped_by_failure: Vec<bool>,
}

impl BatchProgress {
    fn new(inner: Option<Progress>, jobs: usize) -> Self {
        BatchProgress {
            inner,
            state: Mutex::new(ProgressState {
                fractions: vec![0.0; jobs],
                cancelled: false,
                failed: false,
                stopped_by_failure: vec![false; jobs],
            }),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, ProgressState> {
        // A panic in a callback is caught further up; the state stays meaningful.
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Job k's callback.
    fn job(self: &Arc<Self>, k: usize) -> Progress {
        let shared = Arc::clone(self);
        Arc::new(move |fraction: f64| {
            let mut s = shared.lock();
            if s.failed {
                s.stopped_by_failure[k] = true;
                return false;
            }
            if s.cancelled {
                return false;
            }
            s.fractions[k] = fraction;
            let Some(inner) = &shared.inner else {
                return true;
            };
            let mean = s.fractions.iter().sum::<f64>() / s.fractions.len() as f64;
            // Called with the lock held: the callback never runs twice at once.
            let go = inner(mean);
            s.cancelled |= !go;
            go
        })
    }

    fn fail(&self) {
        self.lock().failed = true;
    }

    fn stopped_by_failure(&self, k: usize) -> bool {
        self.lock().stopped_by_failure[k]
    }
}

impl SwimmerPlant {
    /// Runs `run(plant, job, keep_for_gradient)` for every job: side by side (module doc) where
    /// the config asks for it (`side_by_side_records`), the pool has two threads or more and
    /// there are two jobs or more; else one after another on this plant. Side by side, the jobs
    /// run in waves of at most two per thread, which bounds the copies a batch makes.
    pub(super) fn run_batch<J: Send>(
        &mut self,
        jobs: &mut [J],
        run: impl Fn(&mut SwimmerPlant, &mut J, bool) -> Result<()> + Sync,
    ) -> std::result::Result<(), JobError> {
        let threads = self.pool.current_num_threads();
        if !self.config().side_by_side_records || jobs.len() < 2 || threads < 2 {
            for (k, job) in jobs.iter_mut().enumerate() {
                run(self, job, true).map_err(|e| (k, e))?;
            }
            return Ok(());
        }
        let progress = Arc::new(BatchProgress::new(self.progress.clone(), jobs.len()));
        let own = self.progress.clone();
        let mut result = Ok(());
        for (w, wave) in jobs.chunks_mut(2 * threads).enumerate() {
            result = self.run_wave(wave, w * 2 * threads, &progress, &run);
            if result.is_err() {
                break;
            }
        }
        self.progress = own;
        result
    }

    /// One wave of [`SwimmerPlant::run_batch`]: jobs `first ..` of the batch, the last on this
    /// plant, the others on the kept copies.
    fn run_wave<J: Send>(
        &mut self,
        jobs: &mut [J],
        first: usize,
        progress: &Arc<BatchProgress>,
        run: &(impl Fn(&mut SwimmerPlant, &mut J, bool) -> Result<()> + Sync),
    ) -> std::result::Result<(), JobError> {
        let n = jobs.len();
        let mut workers = std::mem::take(&mut self.batch_workers);
        while workers.len() < n - 1 {
            workers.push(self.clone());
        }
        for (k, w) in workers.iter_mut().enumerate().take(n - 1) {
            w.progress = Some(progress.job(first + k));
        }
        self.progress = Some(progress.job(first + n - 1));
        let (last, rest) = jobs.split_last_mut().expect("a wave has a job");
        let pool = Arc::clone(&self.pool);
        let checked = |r: Result<()>| {
            if r.is_err() {
                progress.fail();
            }
            r
        };
        let (last_result, rest_results) = pool.install(|| {
            rayon::join(
                || checked(run(self, last, true)),
                || {
                    rest.par_iter_mut()
                        .zip(workers.par_iter_mut())
                        .map(|(job, w)| checked(run(w, job, false)))
                        .collect::<Vec<_>>()
                },
            )
        });
        for w in &mut workers {
            // The callback's user data need not outlive the batch in a copy.
            w.progress = None;
        }
        self.batch_workers = workers;
        let mut failures: Vec<(usize, crate::Error)> = rest_results
            .into_iter()
            .chain(std::iter::once(last_result))
            .enumerate()
            .filter_map(|(k, r)| r.err().map(|e| (first + k, e)))
            .collect();
        if failures.is_empty() {
            return Ok(());
        }
        let own_failure = failures
            .iter()
            .position(|(k, _)| !progress.stopped_by_failure(*k))
            .unwrap_or(0);
        Err(failures.swap_remove(own_failure))
    }
}
