//! A plant defined by the user as C functions (issue 16, "bring your own plant"): the step
//!
//!     (x_{t+1}, y_t) = step(x_t, u_t; theta)
//!
//! and its reverse-mode rule step_vjp (x̄_{t+1}, ȳ_t) ↦ (x̄_t, ū_t, θ̄), optionally the forward-mode
//! rule step_jvp, each a function pointer called with the caller's `user_data`. Everything else in
//! the library (rollouts, checkpointed gradients, every MPC solver, the estimator, closed loops)
//! sees an ordinary [`Plant`].
//!
//! This is the one file where those function pointers are called. The contract it enforces:
//! - outputs are filled with NaN before each call, so an entry the callback forgets to write is
//!   reported like one it wrote as NaN/Inf ([`Error::NonFinite`], naming the output);
//! - a non-zero return is [`Error::Callback`], naming the callback and carrying the message the
//!   callback left with [`set_callback_message`] (thread-local: the callback runs on the thread
//!   that called into the plant);
//! - one `user_data` is never entered by two threads at once: clones made with
//!   `clone_user_data` get their own; clones without it share the original behind a lock, and a
//!   callback that re-enters a plant sharing its own `user_data` is refused (never a deadlock).

use std::cell::RefCell;
use std::ffi::{c_int, c_void};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

use crate::core::plant::{Dims, Plant, Progress};
use crate::error::{Error, Result};
// The re-entry guard of the C boundary: this plant's callbacks are C callbacks like the
// progress and custom-term ones, and must follow the same rule.
use crate::ffi::boundary::in_callback;

/// `step(x, u, theta, x_next, y, user_data)`: writes x_{t+1} (nx) and y_t (ny); 0 on success.
pub type StepFn = unsafe extern "C" fn(
    *const f64,
    *const f64,
    *const f64,
    *mut f64,
    *mut f64,
    *mut c_void,
) -> c_int;

/// `step_vjp(x, u, theta, x_next_bar, y_bar, x_bar, u_bar, theta_bar, user_data)`.
pub type StepVjpFn = unsafe extern "C" fn(
    *const f64,
    *const f64,
    *const f64,
    *const f64,
    *const f64,
    *mut f64,
    *mut f64,
    *mut f64,
    *mut c_void,
) -> c_int;

/// `step_jvp(x, u, theta, x_dot, u_dot, theta_dot, x_next_dot, y_dot, user_data)`.
pub type StepJvpFn = unsafe extern "C" fn(
    *const f64,
    *const f64,
    *const f64,
    *const f64,
    *const f64,
    *const f64,
    *mut f64,
    *mut f64,
    *mut c_void,
) -> c_int;

/// A deep copy of `user_data` for a cloned plant; NULL when it cannot be made.
pub type CloneUserDataFn = unsafe extern "C" fn(*mut c_void) -> *mut c_void;

/// Releases `user_data` when the last plant using it is freed.
pub type FreeUserDataFn = unsafe extern "C" fn(*mut c_void);

/// The function pointers of a callback plant (`step` and `step_vjp` required).
#[derive(Clone, Copy)]
pub struct Callbacks {
    pub step: StepFn,
    pub step_vjp: StepVjpFn,
    pub step_jvp: Option<StepJvpFn>,
    pub clone_user_data: Option<CloneUserDataFn>,
    pub free_user_data: Option<FreeUserDataFn>,
}

/// Human-readable names of the vectors' entries, used in messages and the state layout. Each list
/// is empty or has exactly its dimension's length.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Names {
    pub inputs: Vec<String>,
    pub outputs: Vec<String>,
    pub parameters: Vec<String>,
    pub states: Vec<String>,
}

/// What the plant knows besides its callbacks: dims, defaults and names.
#[derive(Debug, Clone, PartialEq)]
pub struct Description {
    pub dims: Dims,
    /// Default input (nu values).
    pub nominal_input: Vec<f64>,
    /// Default theta (ntheta values).
    pub nominal_theta: Vec<f64>,
    /// Initial state (nx values).
    pub initial_state: Vec<f64>,
    pub names: Names,
}

/// The largest dimension accepted: one vector of this many doubles is 512 MiB, far beyond any
/// plant a callback computes per step, and small enough that sizes multiply without overflow.
pub const MAX_DIMENSION: usize = 1 << 26;

/// nu ≥ 1, ny ≥ 1 and no dimension above [`MAX_DIMENSION`]; checked before anything of these
/// sizes is allocated.
pub fn validate_dims(dims: Dims) -> Result<()> {
    let Dims { nx, nu, ny, ntheta } = dims;
    for (name, value) in [("nx", nx), ("nu", nu), ("ny", ny), ("ntheta", ntheta)] {
        if value > MAX_DIMENSION {
            return Err(Error::InvalidArgument(format!(
                "{name} = {value} is absurdly large (at most {MAX_DIMENSION})"
            )));
        }
    }
    if nu == 0 {
        return Err(Error::InvalidArgument(
            "nu is 0: a plant needs at least one input".into(),
        ));
    }
    if ny == 0 {
        return Err(Error::InvalidArgument(
            "ny is 0: a plant needs at least one output".into(),
        ));
    }
    Ok(())
}

impl Description {
    /// Zero defaults and no names for the given dims.
    pub fn new(dims: Dims) -> Description {
        Description {
            dims,
            nominal_input: vec![0.0; dims.nu],
            nominal_theta: vec![0.0; dims.ntheta],
            initial_state: vec![0.0; dims.nx],
            names: Names::default(),
        }
    }

    /// Dimensions in range, defaults of the right length and finite, name lists empty or full.
    pub fn validate(&self) -> Result<()> {
        validate_dims(self.dims)?;
        let Dims { nx, nu, ny, ntheta } = self.dims;
        for (what, values, len) in [
            ("nominal_input", &self.nominal_input, nu),
            ("nominal_theta", &self.nominal_theta, ntheta),
            ("initial_state", &self.initial_state, nx),
        ] {
            crate::error::check_vector(what, values, len)?;
        }
        let names = &self.names;
        for (what, list, len) in [
            ("input_names", &names.inputs, nu),
            ("output_names", &names.outputs, ny),
            ("parameter_names", &names.parameters, ntheta),
            ("state_names", &names.states, nx),
        ] {
            if !list.is_empty() && list.len() != len {
                return Err(Error::LengthMismatch(format!(
                    "{what} has {} names, expected {len}",
                    list.len()
                )));
            }
        }
        Ok(())
    }
}

thread_local! {
    /// The message a failing callback left on this thread (`dmpc_callback_error`).
    static CALLBACK_MESSAGE: RefCell<Option<String>> = const { RefCell::new(None) };
    /// Its address identifies the thread (non-zero, unique among live threads).
    static THREAD_MARKER: u8 = const { 0 };
}

/// Called by a callback (through `dmpc_callback_error`) before it returns non-zero: the message
/// becomes part of the [`Error::Callback`] the call fails with. The last message wins.
pub fn set_callback_message(message: &str) {
    CALLBACK_MESSAGE.with(|m| *m.borrow_mut() = Some(message.to_string()));
}

/// Forgets the message `set_callback_message` left on this thread.
pub fn clear_callback_message() {
    CALLBACK_MESSAGE.with(|m| m.borrow_mut().take());
}

/// Takes the message `set_callback_message` left on this thread (each is reported once).
pub fn take_callback_message() -> Option<String> {
    CALLBACK_MESSAGE.with(|m| m.borrow_mut().take())
}

fn thread_marker() -> usize {
    THREAD_MARKER.with(|m| m as *const u8 as usize)
}

/// One `user_data` and the lock that keeps two threads out of it. Dropped (and freed with
/// `free_user_data`) when the last plant sharing it goes.
struct UserData {
    pointer: *mut c_void,
    free: Option<FreeUserDataFn>,
    lock: Mutex<()>,
    /// The thread inside a callback on this user_data (0 if none), to refuse re-entry.
    owner: AtomicUsize,
}

// SAFETY: the header's contract makes user_data usable from any thread that calls into the plant;
// the lock below guarantees one thread at a time, which is all the contract promises callers.
unsafe impl Send for UserData {}
// SAFETY: as above: shared references only reach the pointer under `lock`.
unsafe impl Sync for UserData {}

impl Drop for UserData {
    fn drop(&mut self) {
        if let Some(free) = self.free {
            // SAFETY: the last owner of a user_data the caller handed over with its free function.
            unsafe { free(self.pointer) };
        }
    }
}

/// Held while a callback runs: the lock on its user_data and the re-entry marker.
struct Entered<'a> {
    _guard: std::sync::MutexGuard<'a, ()>,
    owner: &'a AtomicUsize,
}

impl Drop for Entered<'_> {
    fn drop(&mut self) {
        self.owner.store(0, Ordering::Release);
    }
}

impl UserData {
    fn enter(&self, callback: &str) -> Result<Entered<'_>> {
        let me = thread_marker();
        if self.owner.load(Ordering::Acquire) == me {
            return Err(Error::InvalidArgument(format!(
                "re-entrant call: the {callback} callback's user_data is busy in a callback on \
                 this thread (a callback must not call back into a plant that shares its \
                 user_data; give the plant clone_user_data to make independent copies)"
            )));
        }
        // A panic while the lock was held cannot have left the `()` inconsistent.
        let guard = self.lock.lock().unwrap_or_else(|e| e.into_inner());
        self.owner.store(me, Ordering::Release);
        Ok(Entered {
            _guard: guard,
            owner: &self.owner,
        })
    }
}

/// Whether every value is finite, without a branch per element (v·0 is 0 for a finite v and NaN
/// for ±∞ and NaN): the check runs on every output of every callback, the fast path of
/// [`CallbackPlant::check_written`], which names the culprit.
#[inline(always)]
fn all_finite(values: &[f64]) -> bool {
    values.iter().fold(0.0, |acc, v| acc + v * 0.0) == 0.0
}

/// A [`Plant`] whose step and derivatives are the user's callbacks.
pub struct CallbackPlant {
    callbacks: Callbacks,
    description: Arc<Description>,
    /// `Err` when `clone_user_data` returned NULL for this copy: every callback call then fails.
    user_data: std::result::Result<Arc<UserData>, String>,
    progress: Option<Progress>,
}

impl CallbackPlant {
    /// Takes ownership of `user_data` (freed with `free_user_data`, if given, when the last plant
    /// sharing it is dropped).
    ///
    /// # Safety
    /// The callbacks must be valid functions honouring the contract of `DmpcPlantCallbacks`
    /// (write exactly the documented lengths, be callable from any thread that uses the plant)
    /// for as long as the plant or any clone lives; `user_data` must stay valid as long.
    pub unsafe fn new(
        callbacks: Callbacks,
        description: Description,
        user_data: *mut c_void,
    ) -> Result<CallbackPlant> {
        description.validate()?;
        if callbacks.clone_user_data.is_some() && callbacks.free_user_data.is_none() {
            return Err(Error::InvalidArgument(
                "clone_user_data is set but free_user_data is NULL: every copy it makes would \
                 leak"
                    .into(),
            ));
        }
        Ok(CallbackPlant {
            callbacks,
            description: Arc::new(description),
            user_data: Ok(Arc::new(UserData {
                pointer: user_data,
                free: callbacks.free_user_data,
                lock: Mutex::new(()),
                owner: AtomicUsize::new(0),
            })),
            progress: None,
        })
    }

    pub fn description(&self) -> &Description {
        &self.description
    }

    /// Runs one callback on this plant's user_data: refuses re-entry, asks the progress callback
    /// first, and turns a non-zero return into [`Error::Callback`] with the callback's message.
    fn invoke(
        &mut self,
        callback: &'static str,
        run: impl FnOnce(*mut c_void) -> c_int,
    ) -> Result<()> {
        if let Some(progress) = &self.progress {
            if !progress(0.0) {
                return Err(Error::Cancelled(format!(
                    "stopped by the progress callback before the {callback} callback"
                )));
            }
        }
        let data = self
            .user_data
            .as_mut()
            .map_err(|why| Error::Callback(format!("{callback} callback: {why}")))?;
        // A message left by an earlier callback that then succeeded must not be reported here.
        clear_callback_message();
        // Inside the callback, a call on any busy handle is refused instead of waited for
        // (`in_callback`): two plants whose callbacks call into each other's busy handles on two
        // threads would otherwise deadlock.
        let rc = match Arc::get_mut(data) {
            // No other plant shares this user_data, and none can start to while we hold
            // `&mut self` (sharing needs a clone of this plant): no lock, no re-entry marker.
            // Re-entry through this plant's own handle is refused by the handle's lock.
            Some(unique) => in_callback(|| run(unique.pointer)),
            None => {
                let _entered = data.enter(callback)?;
                in_callback(|| run(data.pointer))
            }
        };
        if rc != 0 {
            let message = take_callback_message().map_or_else(String::new, |m| format!(": {m}"));
            return Err(Error::Callback(format!(
                "{callback} callback returned {rc}{message}"
            )));
        }
        Ok(())
    }

    /// Every value a callback wrote is finite; names the first that is not.
    fn check_written(
        &self,
        callback: &str,
        output: &str,
        values: &[f64],
        names: &[String],
    ) -> Result<()> {
        match values.iter().position(|v| !v.is_finite()) {
            None => Ok(()),
            Some(i) => {
                let name = names.get(i).map_or_else(String::new, |n| format!(" ({n})"));
                Err(Error::NonFinite(format!(
                    "{callback} callback: {output}[{i}]{name} is {} (written non-finite, or not \
                     written at all)",
                    values[i]
                )))
            }
        }
    }
}

impl Plant for CallbackPlant {
    fn kind(&self) -> &'static str {
        "callbacks"
    }

    fn dims(&self) -> Dims {
        self.description.dims
    }

    fn nominal_input(&self) -> Vec<f64> {
        self.description.nominal_input.clone()
    }

    fn nominal_theta(&self) -> Vec<f64> {
        self.description.nominal_theta.clone()
    }

    fn initial_state(&mut self) -> Result<Vec<f64>> {
        Ok(self.description.initial_state.clone())
    }

    fn step(
        &mut self,
        x: &[f64],
        u: &[f64],
        theta: &[f64],
        x_next: &mut [f64],
        y: &mut [f64],
    ) -> Result<()> {
        x_next.fill(f64::NAN);
        y.fill(f64::NAN);
        let step = self.callbacks.step;
        self.invoke("step", |data| {
            // SAFETY: every slice has its dimension's length (the Plant contract); the callback's
            // validity is the creator's promise.
            unsafe {
                step(
                    x.as_ptr(),
                    u.as_ptr(),
                    theta.as_ptr(),
                    x_next.as_mut_ptr(),
                    y.as_mut_ptr(),
                    data,
                )
            }
        })?;
        if all_finite(x_next) & all_finite(y) {
            return Ok(());
        }
        let names = &self.description.names;
        self.check_written("step", "x_next", x_next, &names.states)?;
        self.check_written("step", "y", y, &names.outputs)
    }

    fn step_vjp(
        &mut self,
        x: &[f64],
        u: &[f64],
        theta: &[f64],
        x_next_bar: &[f64],
        y_bar: &[f64],
        x_bar: &mut [f64],
        u_bar: &mut [f64],
        theta_bar: &mut [f64],
    ) -> Result<()> {
        x_bar.fill(f64::NAN);
        u_bar.fill(f64::NAN);
        theta_bar.fill(f64::NAN);
        let step_vjp = self.callbacks.step_vjp;
        self.invoke("step_vjp", |data| {
            // SAFETY: as in `step`.
            unsafe {
                step_vjp(
                    x.as_ptr(),
                    u.as_ptr(),
                    theta.as_ptr(),
                    x_next_bar.as_ptr(),
                    y_bar.as_ptr(),
                    x_bar.as_mut_ptr(),
                    u_bar.as_mut_ptr(),
                    theta_bar.as_mut_ptr(),
                    data,
                )
            }
        })?;
        if all_finite(x_bar) & all_finite(u_bar) & all_finite(theta_bar) {
            return Ok(());
        }
        let names = &self.description.names;
        self.check_written("step_vjp", "x_bar", x_bar, &names.states)?;
        self.check_written("step_vjp", "u_bar", u_bar, &names.inputs)?;
        self.check_written("step_vjp", "theta_bar", theta_bar, &names.parameters)
    }

    fn step_jvp(
        &mut self,
        x: &[f64],
        u: &[f64],
        theta: &[f64],
        x_dot: &[f64],
        u_dot: &[f64],
        theta_dot: &[f64],
        x_next_dot: &mut [f64],
        y_dot: &mut [f64],
    ) -> Result<()> {
        let Some(step_jvp) = self.callbacks.step_jvp else {
            return Err(Error::Unsupported(
                "this callback plant has no step_jvp (forward-mode) callback".into(),
            ));
        };
        x_next_dot.fill(f64::NAN);
        y_dot.fill(f64::NAN);
        self.invoke("step_jvp", |data| {
            // SAFETY: as in `step`.
            unsafe {
                step_jvp(
                    x.as_ptr(),
                    u.as_ptr(),
                    theta.as_ptr(),
                    x_dot.as_ptr(),
                    u_dot.as_ptr(),
                    theta_dot.as_ptr(),
                    x_next_dot.as_mut_ptr(),
                    y_dot.as_mut_ptr(),
                    data,
                )
            }
        })?;
        if all_finite(x_next_dot) & all_finite(y_dot) {
            return Ok(());
        }
        let names = &self.description.names;
        self.check_written("step_jvp", "x_next_dot", x_next_dot, &names.states)?;
        self.check_written("step_jvp", "y_dot", y_dot, &names.outputs)
    }

    fn clone_box(&self) -> Box<dyn Plant> {
        let user_data = match (&self.user_data, self.callbacks.clone_user_data) {
            (Ok(data), Some(clone)) => {
                let copy = {
                    let _busy = data.lock.lock().unwrap_or_else(|e| e.into_inner());
                    // SAFETY: the creator's promise; no callback runs on `data` while we hold
                    // its lock.
                    unsafe { clone(data.pointer) }
                };
                if copy.is_null() {
                    Err("clone_user_data returned NULL when this plant was copied".to_string())
                } else {
                    Ok(Arc::new(UserData {
                        pointer: copy,
                        free: self.callbacks.free_user_data,
                        lock: Mutex::new(()),
                        owner: AtomicUsize::new(0),
                    }))
                }
            }
            (shared, _) => shared.clone(),
        };
        Box::new(CallbackPlant {
            callbacks: self.callbacks,
            description: Arc::clone(&self.description),
            user_data,
            progress: self.progress.clone(),
        })
    }

    fn set_progress(&mut self, progress: Option<Progress>) {
        self.progress = progress;
    }

    fn state_layout(&self) -> String {
        let states = &self.description.names.states;
        if states.is_empty() {
            return format!("{} user-defined state values", self.description.dims.nx);
        }
        states
            .iter()
            .enumerate()
            .map(|(i, name)| format!("x[{i}]: {name}"))
            .collect::<Vec<_>>()
            .join(", ")
    }
}
