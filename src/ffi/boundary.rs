//! The panic boundary, the thread-local last error, handle locking and the pointer/length checks
//! every entry point shares. Nothing here knows about plants or controllers.
//!
//! Every `dmpc_*` function that can fail runs its body through [`call`]: the body returns
//! `Result<(), Failure>`, a panic is caught and becomes `DMPC_ERROR_PANIC`, and the message of
//! whatever went wrong is stored for `dmpc_last_error_message` on the calling thread. A handle owns
//! its object behind a `Mutex`, so a `const` handle can be shared between threads; a panic while
//! the lock is held poisons that mutex, and every later call on that handle fails with
//! `DMPC_ERROR_POISONED` (no other handle is affected).

use std::cell::{Cell, RefCell};
use std::ffi::{c_char, CStr};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Mutex, MutexGuard, OnceLock, TryLockError};

use crate::error::Error;
use crate::ffi::status::DmpcStatus;

/// Why a call failed: the status to return and the message for `dmpc_last_error_message`.
#[derive(Debug, Clone, PartialEq)]
pub struct Failure {
    pub status: DmpcStatus,
    pub message: String,
}

impl Failure {
    pub fn new(status: DmpcStatus, message: impl Into<String>) -> Failure {
        Failure {
            status,
            message: message.into(),
        }
    }

    pub fn null(what: &str) -> Failure {
        Failure::new(
            DmpcStatus::DMPC_ERROR_NULL_POINTER,
            format!("{what} is NULL"),
        )
    }

    pub fn invalid(message: impl Into<String>) -> Failure {
        Failure::new(DmpcStatus::DMPC_ERROR_INVALID_ARGUMENT, message)
    }
}

impl From<Error> for Failure {
    fn from(error: Error) -> Failure {
        Failure {
            status: DmpcStatus::from(&error),
            message: error.to_string(),
        }
    }
}

pub type FfiResult<T> = std::result::Result<T, Failure>;

thread_local! {
    /// The message of the last failed call on this thread; emptied by every successful call.
    static LAST_ERROR: RefCell<String> = const { RefCell::new(String::new()) };
    /// The entry point running on this thread, named in poisoned-handle messages.
    static CURRENT_CALL: Cell<&'static str> = const { Cell::new("") };
    /// Its address identifies the thread (non-zero, unique among live threads).
    static THREAD_MARKER: u8 = const { 0 };
    /// How many caller callbacks (progress, custom terms) are running on this thread. A callback
    /// may run on a worker thread of the plant (the swimmer's), where the owner check cannot see
    /// that the handle it would lock is the one waiting for it.
    static CALLBACK_DEPTH: Cell<usize> = const { Cell::new(0) };
}

/// Runs a caller's callback. While it runs, any `dmpc_*` call it makes on a handle that is busy
/// (the one that invoked it, or one in use on another thread) fails at once instead of waiting,
/// so a callback can never deadlock the library, whichever thread it runs on.
pub fn in_callback<R>(callback: impl FnOnce() -> R) -> R {
    struct Leave;
    impl Drop for Leave {
        fn drop(&mut self) {
            CALLBACK_DEPTH.with(|d| d.set(d.get() - 1));
        }
    }
    CALLBACK_DEPTH.with(|d| d.set(d.get() + 1));
    let _leave = Leave;
    callback()
}

fn inside_callback() -> bool {
    CALLBACK_DEPTH.with(|d| d.get() > 0)
}

fn thread_marker() -> usize {
    THREAD_MARKER.with(|m| m as *const u8 as usize)
}

fn panic_text(payload: &(dyn std::any::Any + Send)) -> String {
    if let Some(s) = payload.downcast_ref::<&str>() {
        s.to_string()
    } else if let Some(s) = payload.downcast_ref::<String>() {
        s.clone()
    } else {
        "a panic without a message".to_string()
    }
}

/// The panic boundary every fallible entry point goes through. `name` is the C function's name,
/// which prefixes every message (`"dmpc_rollout: length mismatch: ..."`).
pub fn call(name: &'static str, body: impl FnOnce() -> FfiResult<()>) -> DmpcStatus {
    run(name, "the handle used is now poisoned", body)
}

/// [`call`] for the `*_create*` and `*_clone` entry points: a panic there leaves no new handle
/// to poison, which its message says.
pub fn call_create(name: &'static str, body: impl FnOnce() -> FfiResult<()>) -> DmpcStatus {
    run(
        name,
        "no handle was created; a handle it was reading from at that moment is now poisoned",
        body,
    )
}

fn run(name: &'static str, after_panic: &str, body: impl FnOnce() -> FfiResult<()>) -> DmpcStatus {
    let outer = CURRENT_CALL.with(|c| c.replace(name));
    let outcome = catch_unwind(AssertUnwindSafe(body));
    CURRENT_CALL.with(|c| c.set(outer));
    let failure = match outcome {
        Ok(Ok(())) => {
            LAST_ERROR.with(|e| e.borrow_mut().clear());
            return DmpcStatus::DMPC_OK;
        }
        Ok(Err(failure)) => failure,
        Err(payload) => Failure::new(
            DmpcStatus::DMPC_ERROR_PANIC,
            format!(
                "internal panic (a bug in diffmpc; {after_panic}): {}",
                panic_text(payload.as_ref())
            ),
        ),
    };
    LAST_ERROR.with(|e| *e.borrow_mut() = format!("{name}: {}", failure.message));
    failure.status
}

/// For the `void` entry points (`*_free`): a panic is swallowed (it cannot be reported) but never
/// crosses into C.
pub fn call_void(body: impl FnOnce()) {
    let _ = catch_unwind(AssertUnwindSafe(body));
}

/// The last error message of the calling thread, as a Rust string (for the bindings' tests).
pub fn last_error() -> String {
    LAST_ERROR.with(|e| e.borrow().clone())
}

/// Copies the message of the last failed `dmpc_*` call made on the calling thread into `buf`
/// (at most `len - 1` bytes, truncated at a UTF-8 character boundary, always NUL-terminated when
/// `len > 0`) and returns the full message length in bytes, not counting the NUL. A successful
/// call empties the message (length 0). `buf` may be NULL when `len` is 0, to ask for the length:
/// allocate the result + 1 bytes. Thread-safe: each thread has its own last error.
///
/// # Safety
/// `buf` must be NULL or point to `len` writable bytes.
#[no_mangle]
pub unsafe extern "C" fn dmpc_last_error_message(buf: *mut c_char, len: usize) -> usize {
    LAST_ERROR.with(|e| unsafe { write_string(&e.borrow(), buf, len) })
}

/// A Rust object owned by a C handle, behind a lock.
pub struct Handle<T> {
    inner: Mutex<T>,
    /// The entry point that panicked while holding the lock, for the poisoned-handle message.
    poisoned_by: OnceLock<&'static str>,
    /// `"plant"`, `"mpc"`, `"estimator"`: names the handle in messages.
    kind: &'static str,
    /// The thread holding the lock (0 if none): a callback calling back into the handle it was
    /// called from would deadlock on the mutex, so that is refused instead.
    owner: AtomicUsize,
}

/// A locked handle; records which call poisoned it if a panic unwinds through it.
pub struct Locked<'a, T> {
    guard: MutexGuard<'a, T>,
    poisoned_by: &'a OnceLock<&'static str>,
    owner: &'a AtomicUsize,
}

impl<T> Drop for Locked<'_, T> {
    fn drop(&mut self) {
        if std::thread::panicking() {
            let _ = self.poisoned_by.set(CURRENT_CALL.with(|c| c.get()));
        }
        self.owner.store(0, Ordering::Release);
    }
}

impl<T> std::ops::Deref for Locked<'_, T> {
    type Target = T;
    fn deref(&self) -> &T {
        &self.guard
    }
}

impl<T> std::ops::DerefMut for Locked<'_, T> {
    fn deref_mut(&mut self) -> &mut T {
        &mut self.guard
    }
}

impl<T> Handle<T> {
    pub fn new(kind: &'static str, value: T) -> Handle<T> {
        Handle {
            inner: Mutex::new(value),
            poisoned_by: OnceLock::new(),
            kind,
            owner: AtomicUsize::new(0),
        }
    }

    /// Exclusive access for the duration of one call (callers on other threads wait, except
    /// from inside a callback: see [`in_callback`]).
    pub fn lock(&self) -> FfiResult<Locked<'_, T>> {
        let me = thread_marker();
        if self.owner.load(Ordering::Acquire) == me {
            return Err(Failure::invalid(format!(
                "re-entrant call: the {} handle is busy in a call on this thread (a callback \
                 must not call back into the handle that invoked it)",
                self.kind
            )));
        }
        let locked = if inside_callback() {
            match self.inner.try_lock() {
                Ok(guard) => Ok(guard),
                Err(TryLockError::Poisoned(e)) => Err(e),
                Err(TryLockError::WouldBlock) => {
                    return Err(Failure::invalid(format!(
                        "re-entrant call: the {} handle is busy (a callback must not call back \
                         into the handle that invoked it; from inside a callback a busy handle \
                         is refused instead of waited for)",
                        self.kind
                    )))
                }
            }
        } else {
            self.inner.lock()
        };
        match locked {
            Ok(guard) => {
                self.owner.store(me, Ordering::Release);
                Ok(Locked {
                    guard,
                    poisoned_by: &self.poisoned_by,
                    owner: &self.owner,
                })
            }
            Err(_) => Err(Failure::new(
                DmpcStatus::DMPC_ERROR_POISONED,
                format!(
                    "the {} handle is poisoned: an earlier call ({}) panicked while using it; \
                     free it with dmpc_{}_free and create a new one",
                    self.kind,
                    self.poisoned_by.get().copied().unwrap_or("unknown"),
                    self.kind
                ),
            )),
        }
    }
}

/// Moves a new object to the heap for C and stores the pointer in `*out`.
///
/// # Safety
/// `out` must have been checked non-NULL and point to writable storage for a pointer.
pub unsafe fn give<H>(out: *mut *mut H, handle: H) {
    // SAFETY: checked by the caller.
    unsafe { *out = Box::into_raw(Box::new(handle)) };
}

/// Frees a handle made by [`give`]; NULL is a no-op.
///
/// # Safety
/// `ptr` must be NULL or a pointer from [`give`] not freed before.
pub unsafe fn take<H>(ptr: *mut H) {
    if !ptr.is_null() {
        // SAFETY: the caller passes a pointer from Box::into_raw, exactly once.
        drop(unsafe { Box::from_raw(ptr) });
    }
}

/// The object behind a handle pointer; names the handle (`"plant"`) in the NULL message.
///
/// # Safety
/// `ptr` must be NULL or a live handle of type `H`.
pub unsafe fn handle_ref<'a, H>(ptr: *const H, what: &str) -> FfiResult<&'a H> {
    // SAFETY: checked by the caller.
    unsafe { ptr.as_ref() }.ok_or_else(|| {
        Failure::new(
            DmpcStatus::DMPC_ERROR_NULL_POINTER,
            format!(
                "the {what} handle is NULL (a failed create leaves it NULL: check the status it \
                 returned)"
            ),
        )
    })
}

/// Resets an out-pointer to NULL first, so a failed create never leaves garbage behind.
///
/// # Safety
/// `out` must be NULL or point to writable storage for a pointer.
pub unsafe fn out_handle<H>(out: *mut *mut H, what: &str) -> FfiResult<*mut *mut H> {
    if out.is_null() {
        return Err(Failure::null(what));
    }
    // SAFETY: non-NULL and writable per the caller's contract.
    unsafe { *out = std::ptr::null_mut() };
    Ok(out)
}

fn check_pointer<T>(what: &str, ptr: *const T, len: usize) -> FfiResult<bool> {
    if ptr.is_null() {
        if len == 0 {
            return Ok(false);
        }
        return Err(Failure::new(
            DmpcStatus::DMPC_ERROR_NULL_POINTER,
            format!("{what} is NULL but its length is {len} (pass NULL only with length 0)"),
        ));
    }
    if (ptr as usize) % std::mem::align_of::<T>() != 0 {
        return Err(Failure::invalid(format!(
            "{what} is not aligned to {} bytes",
            std::mem::align_of::<T>()
        )));
    }
    if len > isize::MAX as usize / std::mem::size_of::<T>().max(1) {
        return Err(Failure::invalid(format!(
            "{what}: length {len} is impossibly large"
        )));
    }
    Ok(true)
}

/// An input array `(ptr, len)`; `(NULL, 0)` is the empty array.
///
/// # Safety
/// A non-NULL `ptr` must point to `len` readable values that stay unchanged during the call.
pub unsafe fn input<'a, T>(what: &str, ptr: *const T, len: usize) -> FfiResult<&'a [T]> {
    if check_pointer(what, ptr, len)? {
        // SAFETY: non-NULL, aligned, and `len` readable values per the caller's contract.
        Ok(unsafe { std::slice::from_raw_parts(ptr, len) })
    } else {
        Ok(&[])
    }
}

/// An optional input array: `None` for NULL (with length 0).
///
/// # Safety
/// As [`input`].
pub unsafe fn optional_input<'a, T>(
    what: &str,
    ptr: *const T,
    len: usize,
) -> FfiResult<Option<&'a [T]>> {
    if ptr.is_null() && len == 0 {
        return Ok(None);
    }
    // SAFETY: as the caller's.
    unsafe { input(what, ptr, len) }.map(Some)
}

/// A caller-allocated output array. The library checks its length up front and writes it only
/// once the whole computation has succeeded (with `memmove`, so it may alias an input).
pub struct Output {
    what: &'static str,
    ptr: *mut f64,
    len: usize,
}

impl Output {
    /// A required output: `(NULL, 0)` is accepted only as the empty array.
    pub fn new(what: &'static str, ptr: *mut f64, len: usize) -> FfiResult<Output> {
        check_pointer(what, ptr.cast_const(), len)?;
        Ok(Output { what, ptr, len })
    }

    /// An output the caller may decline with `(NULL, 0)`.
    pub fn optional(what: &'static str, ptr: *mut f64, len: usize) -> FfiResult<Option<Output>> {
        if check_pointer(what, ptr.cast_const(), len)? {
            Ok(Some(Output { what, ptr, len }))
        } else {
            Ok(None)
        }
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Fails with a length mismatch unless the buffer holds exactly `expected` values.
    pub fn expect(&self, expected: usize, why: &str) -> FfiResult<()> {
        if self.len != expected {
            return Err(Failure::new(
                DmpcStatus::DMPC_ERROR_LENGTH_MISMATCH,
                format!(
                    "{} has length {}, expected {expected} ({why})",
                    self.what, self.len
                ),
            ));
        }
        Ok(())
    }

    /// Copies `values` (at most `len` of them) into the caller's buffer.
    ///
    /// # Safety
    /// The pointer given to the constructor must point to `len` writable values.
    pub unsafe fn write(&self, values: &[f64]) {
        let n = values.len().min(self.len);
        if n > 0 {
            // SAFETY: `ptr` holds `len >= n` writable f64 (caller's contract); memmove tolerates
            // overlap with an input.
            unsafe { std::ptr::copy(values.as_ptr(), self.ptr, n) };
        }
    }
}

/// Refuses to report success with a non-finite output: `DMPC_ERROR_NUMERICAL` naming the output
/// and the first bad entry. Called on every output before any is written.
pub fn require_finite(what: &str, values: &[f64]) -> FfiResult<()> {
    match values.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(i) => Err(Failure::new(
            DmpcStatus::DMPC_ERROR_NUMERICAL,
            format!(
                "numerical failure: {what}[{i}] is {} (the result overflowed or is undefined)",
                values[i]
            ),
        )),
    }
}

/// A NUL-terminated UTF-8 string argument.
///
/// # Safety
/// A non-NULL `ptr` must point to a NUL-terminated string.
pub unsafe fn string<'a>(what: &str, ptr: *const c_char) -> FfiResult<&'a str> {
    if ptr.is_null() {
        return Err(Failure::null(what));
    }
    // SAFETY: non-NULL and NUL-terminated per the caller's contract.
    unsafe { CStr::from_ptr(ptr) }
        .to_str()
        .map_err(|e| Failure::invalid(format!("{what} is not valid UTF-8: {e}")))
}

/// Copies a string into a caller buffer like `dmpc_last_error_message` (truncated, always
/// NUL-terminated when `len > 0`) and returns its full length.
///
/// # Safety
/// `buf` must be NULL or point to `len` writable bytes.
pub unsafe fn write_string(text: &str, buf: *mut c_char, len: usize) -> usize {
    if !buf.is_null() && len > 0 {
        let mut n = text.len().min(len - 1);
        while !text.is_char_boundary(n) {
            n -= 1;
        }
        // SAFETY: `len` writable bytes at `buf`, n + 1 <= len.
        unsafe {
            std::ptr::copy_nonoverlapping(text.as_ptr().cast::<c_char>(), buf, n);
            *buf.add(n) = 0;
        }
    }
    text.len()
}

/// Checks the `struct_size` of a struct the caller fills in full (`DmpcSolveInfo`).
pub fn check_struct_size(
    what: &str,
    got: usize,
    expected: usize,
    default_fn: &str,
) -> FfiResult<()> {
    if got != expected {
        return Err(Failure::invalid(format!(
            "{what}.struct_size is {got}, expected {expected} (sizeof in this library's header): \
             fill the struct with {default_fn} first"
        )));
    }
    Ok(())
}

/// Reads an options struct of any released layout (SPEC §2: "fields can be added without
/// breaking old callers"). `layouts` are the sizes of the released layouts, oldest first, the
/// last being this header's `sizeof(T)`; a caller built against an older header passes a smaller
/// `struct_size`, and the fields it does not know keep their values in `defaults`. Any other
/// size (an unknown, newer or corrupted layout) is refused.
///
/// # Safety
/// `ptr` must be non-NULL and point to at least `struct_size` readable bytes, `struct_size`
/// being its first field.
pub unsafe fn read_versioned<T: Copy>(
    what: &str,
    ptr: *const T,
    layouts: &[usize],
    defaults: T,
    default_fn: &str,
) -> FfiResult<T> {
    // SAFETY: `struct_size` (a usize) is the first field of every layout.
    let size = unsafe { ptr.cast::<usize>().read_unaligned() };
    if !layouts.contains(&size) {
        let known: Vec<String> = layouts
            .iter()
            .enumerate()
            .map(|(v, n)| format!("{n} (v{})", v + 1))
            .collect();
        return Err(Failure::invalid(format!(
            "{what}.struct_size is {size}, which is no released layout of this struct (known: \
             {}; the last is this library's header): fill the struct with {default_fn} first",
            known.join(", ")
        )));
    }
    debug_assert_eq!(layouts.last(), Some(&std::mem::size_of::<T>()));
    let mut value = defaults;
    // SAFETY: the caller's struct holds `size` ≤ sizeof(T) bytes of the same prefix layout; the
    // fields are plain data (integers, doubles, enums checked after the read).
    unsafe {
        std::ptr::copy_nonoverlapping(ptr.cast::<u8>(), (&mut value as *mut T).cast::<u8>(), size)
    };
    Ok(value)
}

/// A time limit from C: 0 or +INFINITY = none, otherwise finite seconds > 0.
pub fn time_limit(what: &str, seconds: f64) -> FfiResult<Option<f64>> {
    if seconds.is_nan() || seconds < 0.0 {
        return Err(Failure::invalid(format!(
            "{what} must be ≥ 0 seconds (0 or INFINITY: no limit), got {seconds}"
        )));
    }
    Ok((seconds > 0.0 && seconds.is_finite()).then_some(seconds))
}

/// Writes a value through an out-pointer argument.
///
/// # Safety
/// `out` must be NULL or point to writable storage for a `T`.
pub unsafe fn write_out<T>(what: &str, out: *mut T, value: T) -> FfiResult<()> {
    if out.is_null() {
        return Err(Failure::null(what));
    }
    // SAFETY: non-NULL and writable per the caller's contract; `ptr::write` drops nothing.
    unsafe { out.write(value) };
    Ok(())
}

/// Copies a byte blob (a snapshot) into a caller's buffer of `capacity` bytes and stores its
/// size in `*written`. `(NULL, 0)` asks for the size (`DMPC_OK`, nothing copied); a buffer
/// smaller than the blob is `DMPC_ERROR_LENGTH_MISMATCH` naming the size needed, with nothing
/// written (a truncated blob would be useless).
///
/// # Safety
/// `buf` must be NULL or point to `capacity` writable bytes; `written` NULL or writable.
pub unsafe fn write_blob(
    blob: &[u8],
    buf: *mut u8,
    capacity: usize,
    written: *mut usize,
) -> FfiResult<()> {
    let wanted = check_pointer("buf", buf.cast_const(), capacity)?;
    if written.is_null() {
        return Err(Failure::null("written"));
    }
    if wanted {
        if capacity < blob.len() {
            return Err(Failure::new(
                DmpcStatus::DMPC_ERROR_LENGTH_MISMATCH,
                format!(
                    "buf holds {capacity} bytes, the snapshot needs {} (pass (NULL, 0) to ask \
                     for the size)",
                    blob.len()
                ),
            ));
        }
        // SAFETY: `capacity >= blob.len()` writable bytes at `buf` per the caller's contract.
        unsafe { std::ptr::copy_nonoverlapping(blob.as_ptr(), buf, blob.len()) };
    }
    // SAFETY: non-NULL and writable per the caller's contract.
    unsafe { write_out("written", written, blob.len()) }
}
