//! A fixed set of worker threads for the parallel phases of a solve (std only).
//!
//! [`Pool::new`] starts `threads - 1` workers once; [`Pool::run`] runs one job on every lane
//! (lane 0 on the calling thread, lane k on worker k) and returns when all lanes are done, so
//! a job may borrow the caller's data. Nothing is allocated per run. A waiting thread (a
//! worker between runs, the caller at the end of a run) spins briefly, since the next phase of
//! a solve follows within microseconds, then parks until it is woken: an idle solver costs no
//! CPU, and a waiting thread never holds up the one it waits for when the scheduler puts both
//! on one core (a client on the same machine, other processes).
//!
//! Results never depend on the number of lanes: callers give every lane a fixed share of
//! the work and combine the lanes' results in a fixed order.

use std::cell::UnsafeCell;
use std::marker::PhantomData;
use std::panic::{self, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;
use std::thread::{self, JoinHandle, Thread};
use std::time::{Duration, Instant};

/// The job of a run: called once per lane with the lane's index.
type Job<'a> = dyn Fn(usize) + Sync + 'a;

/// How long a waiting thread spins before it parks. Short: when the scheduler puts two lanes
/// on one core, a spinning lane holds up the one it waits for (measured with a spin of 200 us
/// and a yield phase of 2 ms: solves 2 - 4x slower at 2 - 9 agents with the simulator on the
/// same machine; `sched_yield` does not hand the core over reliably).
const SPIN: Duration = Duration::from_micros(50);

/// State shared by the caller and the workers.
struct Shared {
    /// Incremented by every run; a worker runs the job when it sees a new value.
    epoch: AtomicUsize,
    /// Workers done with the current run.
    done: AtomicUsize,
    /// The current job (valid while a run is in progress).
    job: UnsafeCell<Option<*const Job<'static>>>,
    /// A worker's job panicked during the current run.
    panicked: AtomicBool,
    /// Set when the pool is dropped.
    stop: AtomicBool,
    /// Worker k is parked or about to park (the caller then unparks it).
    sleeping: Vec<AtomicBool>,
    /// The caller of the current run, while it is parked or about to park waiting for the
    /// workers (the last worker to finish then unparks it).
    caller: UnsafeCell<Option<Thread>>,
    caller_sleeping: AtomicBool,
}

// SAFETY: `job` is written only by the caller of `run` before it publishes a new epoch (release)
// and read by workers only after they observe that epoch (acquire) and before they report done;
// `run` does not return (and so the job it points to stays alive) until every worker is done.
unsafe impl Sync for Shared {}
// SAFETY: as above; the raw job pointer is only dereferenced during a run.
unsafe impl Send for Shared {}

/// Worker threads for [`Pool::run`]; see the module docs.
pub struct Pool {
    shared: Arc<Shared>,
    workers: Vec<JoinHandle<()>>,
}

/// Waits with backoff: spins for [`SPIN`], then says it is time to park.
struct Backoff {
    start: Option<Instant>,
    polls: u32,
}

impl Backoff {
    fn new() -> Backoff {
        Backoff {
            start: None,
            polls: 0,
        }
    }

    /// One wait; returns true once the spin is over (time to park).
    fn wait(&mut self) -> bool {
        self.polls = self.polls.wrapping_add(1);
        if self.polls % 64 != 0 {
            std::hint::spin_loop();
            return false;
        }
        let start = *self.start.get_or_insert_with(Instant::now);
        if start.elapsed() < SPIN {
            std::hint::spin_loop();
            false
        } else {
            true
        }
    }
}

impl Pool {
    /// A pool of `threads` lanes (`threads - 1` workers; 0 or 1: run everything on the
    /// caller). Returns an error if the system cannot start a thread.
    pub fn new(threads: usize) -> Result<Pool, &'static str> {
        let workers = threads.max(1) - 1;
        let shared = Arc::new(Shared {
            epoch: AtomicUsize::new(0),
            done: AtomicUsize::new(0),
            job: UnsafeCell::new(None),
            panicked: AtomicBool::new(false),
            stop: AtomicBool::new(false),
            sleeping: (0..workers).map(|_| AtomicBool::new(false)).collect(),
            caller: UnsafeCell::new(None),
            caller_sleeping: AtomicBool::new(false),
        });
        let mut pool = Pool {
            shared: Arc::clone(&shared),
            workers: Vec::with_capacity(workers),
        };
        for k in 0..workers {
            let sh = Arc::clone(&shared);
            let handle = thread::Builder::new()
                .name(format!("cnmpc-lane-{}", k + 1))
                .spawn(move || worker(&sh, k))
                .map_err(|_| "cannot start a solver thread")?;
            pool.workers.push(handle);
        }
        Ok(pool)
    }

    /// Number of lanes (the caller plus the workers).
    pub fn lanes(&self) -> usize {
        self.workers.len() + 1
    }

    /// Run `job(lane)` for every lane, lane 0 on this thread, and wait for all of them. A
    /// panic in any lane is re-raised here after every lane has finished.
    pub fn run<'a>(&mut self, job: &'a Job<'a>) {
        if self.workers.is_empty() {
            job(0);
            return;
        }
        let sh = &*self.shared;
        // SAFETY: no run is in progress (`run` takes &mut self and waits for its workers), so
        // no worker reads `job` now; the lifetime is erased only for the duration of this run.
        unsafe {
            let erased: *const Job<'static> =
                std::mem::transmute::<&'a Job<'a>, &'static Job<'static>>(job);
            *sh.job.get() = Some(erased);
            // A handle of this thread (a reference count, not an allocation) for the worker
            // that finishes last; replaced only when another thread calls.
            let caller = &mut *sh.caller.get();
            let me = thread::current();
            if caller.as_ref().map(Thread::id) != Some(me.id()) {
                *caller = Some(me);
            }
        }
        sh.done.store(0, Ordering::Relaxed);
        sh.epoch.fetch_add(1, Ordering::SeqCst);
        for (k, handle) in self.workers.iter().enumerate() {
            if sh.sleeping[k].load(Ordering::SeqCst) {
                handle.thread().unpark();
            }
        }
        let mine = panic::catch_unwind(AssertUnwindSafe(|| job(0)));
        let n = self.workers.len();
        let mut backoff = Backoff::new();
        while sh.done.load(Ordering::Acquire) < n {
            if backoff.wait() {
                sh.caller_sleeping.store(true, Ordering::SeqCst);
                if sh.done.load(Ordering::SeqCst) < n {
                    thread::park();
                }
                sh.caller_sleeping.store(false, Ordering::SeqCst);
            }
        }
        // SAFETY: every worker is done with this run.
        unsafe { *sh.job.get() = None };
        let theirs = sh.panicked.swap(false, Ordering::Relaxed);
        match mine {
            Err(payload) => panic::resume_unwind(payload),
            Ok(()) if theirs => panic!("a solver thread panicked"),
            Ok(()) => {}
        }
    }
}

/// Worker `k` (lane k + 1): wait for a new epoch, run the job, report done.
fn worker(sh: &Shared, k: usize) {
    let mut seen = 0;
    loop {
        let mut backoff = Backoff::new();
        loop {
            if sh.stop.load(Ordering::Acquire) {
                return;
            }
            let epoch = sh.epoch.load(Ordering::Acquire);
            if epoch != seen {
                seen = epoch;
                break;
            }
            if backoff.wait() {
                sh.sleeping[k].store(true, Ordering::SeqCst);
                if sh.epoch.load(Ordering::SeqCst) == seen && !sh.stop.load(Ordering::SeqCst) {
                    thread::park();
                }
                sh.sleeping[k].store(false, Ordering::SeqCst);
            }
        }
        // SAFETY: the epoch was published after the job was written and the caller waits for
        // `done` before touching it again.
        let job = unsafe { (*sh.job.get()).map(|j| &*j) };
        if let Some(job) = job {
            if panic::catch_unwind(AssertUnwindSafe(|| job(k + 1))).is_err() {
                sh.panicked.store(true, Ordering::Relaxed);
            }
        }
        // The caller's handle is read before `done` is published: after that the caller may
        // return and start the next run, which may replace it.
        // SAFETY: written by the caller before it published this run's epoch.
        let caller = unsafe { (*sh.caller.get()).clone() };
        let last = sh.done.fetch_add(1, Ordering::SeqCst) + 1 == sh.sleeping.len();
        if last && sh.caller_sleeping.load(Ordering::SeqCst) {
            if let Some(t) = caller {
                t.unpark();
            }
        }
    }
}

impl Drop for Pool {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::SeqCst);
        for handle in self.workers.drain(..) {
            handle.thread().unpark();
            let _ = handle.join();
        }
    }
}

/// A raw view of a buffer that several lanes write at disjoint indices during one run.
#[derive(Clone, Copy)]
pub(crate) struct Lanes<'a, T> {
    ptr: *mut T,
    len: usize,
    _buf: PhantomData<&'a mut [T]>,
}

// SAFETY: a `Lanes` is only used inside a run, by lanes that touch disjoint elements.
unsafe impl<T: Send> Sync for Lanes<'_, T> {}
// SAFETY: as above.
unsafe impl<T: Send> Send for Lanes<'_, T> {}

impl<'a, T> Lanes<'a, T> {
    /// A view of `buf` (borrowed for as long as the view lives).
    pub(crate) fn new(buf: &'a mut [T]) -> Lanes<'a, T> {
        Lanes {
            ptr: buf.as_mut_ptr(),
            len: buf.len(),
            _buf: PhantomData,
        }
    }

    /// Elements `start..start + len`.
    ///
    /// # Safety
    /// No other lane may access any of these elements while the returned slice lives (this
    /// holds inside a run when every lane keeps to its own disjoint part).
    #[inline(always)]
    #[allow(clippy::mut_from_ref)]
    pub(crate) unsafe fn part(&self, start: usize, len: usize) -> &'a mut [T] {
        assert!(start + len <= self.len, "lane view out of range");
        std::slice::from_raw_parts_mut(self.ptr.add(start), len)
    }
}

/// The share `part` of `0..n` when it is split into `parts` contiguous ranges.
#[inline]
pub(crate) fn share(n: usize, parts: usize, part: usize) -> std::ops::Range<usize> {
    (part * n / parts)..((part + 1) * n / parts)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::AtomicU64;

    #[test]
    fn every_lane_runs_once_per_run() {
        for threads in 1..=4 {
            let mut pool = Pool::new(threads).unwrap();
            assert_eq!(pool.lanes(), threads);
            let hits: Vec<AtomicU64> = (0..threads).map(|_| AtomicU64::new(0)).collect();
            for _ in 0..1000 {
                pool.run(&|lane| {
                    hits[lane].fetch_add(1, Ordering::Relaxed);
                });
            }
            assert!(hits.iter().all(|h| h.load(Ordering::Relaxed) == 1000));
        }
    }

    #[test]
    fn lanes_write_disjoint_parts() {
        let mut pool = Pool::new(3).unwrap();
        let mut buf = vec![0usize; 100];
        let view = Lanes::new(&mut buf);
        pool.run(&|lane| {
            let r = share(100, 3, lane);
            // SAFETY: the shares of different lanes are disjoint.
            let part = unsafe { view.part(r.start, r.len()) };
            for (k, v) in part.iter_mut().enumerate() {
                *v = lane * 1000 + r.start + k;
            }
        });
        for (k, v) in buf.iter().enumerate() {
            assert_eq!(v % 1000, k);
        }
    }

    #[test]
    fn a_worker_panic_reaches_the_caller_and_the_pool_survives() {
        let mut pool = Pool::new(2).unwrap();
        let r = panic::catch_unwind(AssertUnwindSafe(|| {
            pool.run(&|lane| assert!(lane != 1, "lane 1 fails"));
        }));
        assert!(r.is_err());
        let n = AtomicU64::new(0);
        pool.run(&|_| {
            n.fetch_add(1, Ordering::Relaxed);
        });
        assert_eq!(n.load(Ordering::Relaxed), 2);
    }

    #[test]
    fn parked_workers_wake_up() {
        let mut pool = Pool::new(2).unwrap();
        let n = AtomicU64::new(0);
        for _ in 0..3 {
            thread::sleep(SPIN + Duration::from_millis(5));
            pool.run(&|_| {
                n.fetch_add(1, Ordering::Relaxed);
            });
        }
        assert_eq!(n.load(Ordering::Relaxed), 6);
    }

    #[test]
    fn a_parked_caller_is_woken_by_the_last_worker() {
        let mut pool = Pool::new(3).unwrap();
        let n = AtomicU64::new(0);
        for _ in 0..5 {
            // The workers take far longer than the spin: the caller parks.
            pool.run(&|lane| {
                if lane > 0 {
                    thread::sleep(SPIN * 20);
                }
                n.fetch_add(1, Ordering::Relaxed);
            });
        }
        assert_eq!(n.load(Ordering::Relaxed), 15);
    }

    #[test]
    fn runs_from_different_caller_threads() {
        let pool = std::sync::Mutex::new(Pool::new(2).unwrap());
        let n = AtomicU64::new(0);
        thread::scope(|s| {
            for _ in 0..3 {
                s.spawn(|| {
                    for _ in 0..50 {
                        pool.lock().unwrap().run(&|lane| {
                            if lane == 1 && n.load(Ordering::Relaxed) % 7 == 0 {
                                thread::sleep(SPIN * 4);
                            }
                            n.fetch_add(1, Ordering::Relaxed);
                        });
                    }
                });
            }
        });
        assert_eq!(n.load(Ordering::Relaxed), 300);
    }

    #[test]
    fn share_covers_the_range() {
        for n in 0..20 {
            for parts in 1..6 {
                let total: usize = (0..parts).map(|p| share(n, parts, p).len()).sum();
                assert_eq!(total, n);
                assert_eq!(share(n, parts, 0).start, 0);
                assert_eq!(share(n, parts, parts - 1).end, n);
            }
        }
    }
}
