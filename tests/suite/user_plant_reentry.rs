//! Plant callbacks run under the C boundary's re-entry guard: two callback plants on two threads
//! whose step callbacks each call into the other's busy handle get an error at once, where
//! waiting for the lock would deadlock both. Runs under a watchdog so a regression fails instead
//! of hanging.

use std::ffi::{c_int, c_void};
use std::ptr::null_mut;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{mpsc, Arc, Barrier};
use std::time::Duration;

use diffmpc::ffi::boundary::last_error;
use diffmpc::ffi::plant::*;
use diffmpc::ffi::status::*;
use diffmpc::ffi::user_plant::*;
use DmpcStatus::*;

/// What one plant's step callback does on its first call: meet the other thread's callback,
/// call the other plant (busy in that thread's rollout), record the status, meet again.
struct Crossing {
    other: AtomicUsize,
    meet: Arc<Barrier>,
    crossed: AtomicBool,
    inner_status: AtomicUsize,
}

unsafe extern "C" fn crossing_step(
    x: *const f64,
    u: *const f64,
    _theta: *const f64,
    x_next: *mut f64,
    y: *mut f64,
    user_data: *mut c_void,
) -> c_int {
    let c = unsafe { &*(user_data as *const Crossing) };
    if !c.crossed.swap(true, Ordering::SeqCst) {
        c.meet.wait();
        let other = c.other.load(Ordering::SeqCst) as *const DmpcPlant;
        let (u0, mut y0) = ([0.0], [0.0]);
        let status = unsafe {
            dmpc_rollout(
                other,
                [0.0].as_ptr(),
                1,
                u0.as_ptr(),
                1,
                std::ptr::null(),
                0,
                y0.as_mut_ptr(),
                1,
                null_mut(),
                0,
            )
        };
        c.inner_status.store(status as usize, Ordering::SeqCst);
        // Both attempts happen while both rollouts hold their handles.
        c.meet.wait();
    }
    unsafe {
        *x_next = 0.5 * *x + *u;
        *y = *x_next;
    }
    0
}

unsafe extern "C" fn crossing_vjp(
    _x: *const f64,
    _u: *const f64,
    _theta: *const f64,
    x_next_bar: *const f64,
    y_bar: *const f64,
    x_bar: *mut f64,
    u_bar: *mut f64,
    _theta_bar: *mut f64,
    _user_data: *mut c_void,
) -> c_int {
    unsafe {
        let g = *x_next_bar + *y_bar;
        *x_bar = 0.5 * g;
        *u_bar = g;
    }
    0
}

fn plant(data: &Crossing) -> usize {
    let mut cb = std::mem::MaybeUninit::<DmpcPlantCallbacks>::uninit();
    assert_eq!(
        unsafe { dmpc_plant_callbacks_default(cb.as_mut_ptr()) },
        DMPC_OK
    );
    let mut cb = unsafe { cb.assume_init() };
    cb.nx = 1;
    cb.nu = 1;
    cb.ny = 1;
    cb.step = Some(crossing_step);
    cb.step_vjp = Some(crossing_vjp);
    cb.user_data = data as *const Crossing as *mut c_void;
    let mut p = null_mut();
    assert_eq!(
        unsafe { dmpc_plant_create_callbacks(&cb, &mut p) },
        DMPC_OK,
        "{}",
        last_error()
    );
    p as usize
}

fn rollout(p: usize) -> (DmpcStatus, String) {
    let (x0, u, mut y) = ([1.0], [0.1; 5], [0.0; 5]);
    let status = unsafe {
        dmpc_rollout(
            p as *const DmpcPlant,
            x0.as_ptr(),
            1,
            u.as_ptr(),
            5,
            std::ptr::null(),
            0,
            y.as_mut_ptr(),
            5,
            null_mut(),
            0,
        )
    };
    (status, last_error())
}

#[test]
fn plant_callbacks_calling_into_each_others_busy_handles_fail_instead_of_deadlocking() {
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        let meet = Arc::new(Barrier::new(2));
        let data: Vec<Arc<Crossing>> = (0..2)
            .map(|_| {
                Arc::new(Crossing {
                    other: AtomicUsize::new(0),
                    meet: Arc::clone(&meet),
                    crossed: AtomicBool::new(false),
                    inner_status: AtomicUsize::new(usize::MAX),
                })
            })
            .collect();
        let plants = [plant(&data[0]), plant(&data[1])];
        data[0].other.store(plants[1], Ordering::SeqCst);
        data[1].other.store(plants[0], Ordering::SeqCst);
        let threads: Vec<_> = plants
            .iter()
            .map(|&p| std::thread::spawn(move || rollout(p)))
            .collect();
        let outer: Vec<(DmpcStatus, String)> =
            threads.into_iter().map(|t| t.join().unwrap()).collect();
        let inner: Vec<usize> = data
            .iter()
            .map(|d| d.inner_status.load(Ordering::SeqCst))
            .collect();
        for p in plants {
            unsafe { dmpc_plant_free(p as *mut DmpcPlant) };
        }
        let _ = tx.send((outer, inner));
    });
    let (outer, inner) = rx
        .recv_timeout(Duration::from_secs(30))
        .expect("no answer within 30 s: the two plant callbacks deadlock");
    for (status, message) in &outer {
        assert_eq!(*status, DMPC_OK, "{message}");
    }
    for status in inner {
        assert_eq!(status, DMPC_ERROR_INVALID_ARGUMENT as usize);
    }
}
