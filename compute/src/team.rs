//! Helper threads that each run one share of a request's work (a sampler's candidates, a
//! policy batch's rows), the caller running the first. After each request a helper polls for
//! [`SPIN`] before it sleeps on its mutex and condvar, so back-to-back requests never pay a
//! sleeping thread's wake-up (20–55 µs on the developers' VMs, more than half a batch of 64
//! observations), while an idle team costs no CPU. A request allocates nothing (a thread pool's
//! job queue would, now and then) and the serving thread works instead of waiting for a pool.

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// How long a helper (and the caller, for its helpers' shares) polls before sleeping: long
/// enough that back-to-back requests never pay a sleeping thread's wake-up, short enough that
/// an idle team sleeps within a fraction of a millisecond.
pub const SPIN: Duration = Duration::from_micros(100);

/// Work a helper thread runs once per request.
pub trait Job: Send + 'static {
    /// Runs one request's share.
    fn run(&mut self);
}

/// A job panicked (a bug; the caller reports it instead of hanging or dying).
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("a helper thread's job panicked")]
pub struct Panicked;

#[derive(Debug, Default)]
struct Signal {
    /// Requests handed out so far.
    job: u64,
    /// Requests finished so far.
    done: u64,
    failed: bool,
    exit: bool,
}

/// `Signal`'s counters, readable without the lock while polling.
#[derive(Debug, Default)]
struct Mirror {
    job: AtomicU64,
    done: AtomicU64,
}

type Control = Arc<(Mutex<Signal>, Condvar, Mirror)>;

#[derive(Debug)]
struct Helper {
    control: Control,
    handle: Option<JoinHandle<()>>,
}

/// Jobs and the threads that run all but the first.
#[derive(Debug)]
pub struct Team<J: Job> {
    jobs: Vec<Arc<Mutex<J>>>,
    helpers: Vec<Helper>,
}

/// A mutex whose holder panicked still holds plain buffers: keep using it.
pub fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// Polls `ready` for up to [`SPIN`]; the caller then sleeps on the condvar if it is not.
fn spin_until(ready: impl Fn() -> bool) {
    let start = Instant::now();
    loop {
        for _ in 0..64 {
            if ready() {
                return;
            }
            std::hint::spin_loop();
        }
        if start.elapsed() > SPIN {
            return;
        }
        // a thread that shares this core (a busy machine's) gets it now and then
        std::thread::yield_now();
    }
}

impl<J: Job> Team<J> {
    /// Starts one helper thread for every job but the first.
    pub fn new(jobs: Vec<J>, name: &str) -> std::io::Result<Self> {
        let jobs: Vec<Arc<Mutex<J>>> = jobs.into_iter().map(|j| Arc::new(Mutex::new(j))).collect();
        let mut helpers = Vec::new();
        for (i, job) in jobs.iter().enumerate().skip(1) {
            let control: Control = Arc::default();
            let (c, j) = (control.clone(), job.clone());
            let handle = std::thread::Builder::new()
                .name(format!("{name}-{i}"))
                .spawn(move || helper_loop(&c, &j))?;
            helpers.push(Helper {
                control,
                handle: Some(handle),
            });
        }
        Ok(Team { jobs, helpers })
    }

    /// The jobs, in order (the caller fills their inputs before [`Team::run`] and reads their
    /// outputs after).
    pub fn jobs(&self) -> &[Arc<Mutex<J>>] {
        &self.jobs
    }

    /// Runs every job once: the first on the calling thread, the others on their helpers;
    /// returns when all are done.
    pub fn run(&self) -> Result<(), Panicked> {
        for h in &self.helpers {
            let (m, cv, mirror) = &*h.control;
            let mut s = lock(m);
            s.job += 1;
            mirror.job.store(s.job, Ordering::Release);
            drop(s);
            cv.notify_all();
        }
        let mut ok = match self.jobs.first() {
            Some(j) => catch_unwind(AssertUnwindSafe(|| lock(j).run())).is_ok(),
            None => true,
        };
        for h in &self.helpers {
            let (m, cv, mirror) = &*h.control;
            let posted = mirror.job.load(Ordering::Relaxed);
            spin_until(|| mirror.done.load(Ordering::Acquire) == posted);
            let mut s = lock(m);
            while s.done != s.job {
                s = cv.wait(s).unwrap_or_else(|e| e.into_inner());
            }
            ok &= !std::mem::take(&mut s.failed);
        }
        if ok { Ok(()) } else { Err(Panicked) }
    }
}

fn helper_loop<J: Job>(control: &Control, job: &Mutex<J>) {
    let (m, cv, mirror) = &**control;
    let mut seen = 0;
    loop {
        spin_until(|| mirror.job.load(Ordering::Acquire) != seen);
        {
            let mut s = lock(m);
            while s.job == seen && !s.exit {
                s = cv.wait(s).unwrap_or_else(|e| e.into_inner());
            }
            if s.exit {
                return;
            }
            seen = s.job;
        }
        let ok = catch_unwind(AssertUnwindSafe(|| lock(job).run())).is_ok();
        let mut s = lock(m);
        s.done = seen;
        s.failed |= !ok;
        mirror.done.store(seen, Ordering::Release);
        drop(s);
        cv.notify_all();
    }
}

impl<J: Job> Drop for Team<J> {
    fn drop(&mut self) {
        for h in &self.helpers {
            let (m, cv, mirror) = &*h.control;
            lock(m).exit = true;
            // ends a polling helper's wait now rather than after its spin
            mirror.job.fetch_add(1, Ordering::Release);
            cv.notify_all();
        }
        for h in &mut self.helpers {
            if let Some(t) = h.handle.take() {
                // a helper that panicked outside its job has nothing left to clean up
                let _ = t.join();
            }
        }
    }
}
#[cfg(test)]
mod tests {
    use super::*;

    struct Count(u64, bool);
    impl Job for Count {
        fn run(&mut self) {
            self.0 += 1;
            assert!(!self.1, "asked to fail");
        }
    }

    #[test]
    fn every_job_runs_once_per_request_and_panics_are_reported() {
        let team = Team::new((0..3).map(|_| Count(0, false)).collect(), "test").expect("spawn");
        for i in 0..100 {
            if i % 10 == 0 {
                // past the poll: the helpers sleep on the condvar and are woken from it
                std::thread::sleep(SPIN * 3);
            }
            team.run().expect("no panic");
        }
        assert!(team.jobs().iter().all(|j| lock(j).0 == 100));
        lock(&team.jobs()[2]).1 = true;
        assert_eq!(team.run(), Err(Panicked));
        lock(&team.jobs()[2]).1 = false;
        team.run().expect("recovers");
        assert!(team.jobs().iter().all(|j| lock(j).0 == 102));
    }
}
