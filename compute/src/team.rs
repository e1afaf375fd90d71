//! Helper threads that each run one share of a request's work (a sampler's candidates, a
//! policy batch's rows), the caller running the first. Hand-off is a mutex and condvar per
//! helper, so a request allocates nothing (a thread pool's job queue would, now and then), an
//! idle team costs no CPU, and the serving thread works instead of waiting for a pool.

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;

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

type Control = Arc<(Mutex<Signal>, Condvar)>;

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
            let (m, cv) = &*h.control;
            lock(m).job += 1;
            cv.notify_all();
        }
        let mut ok = match self.jobs.first() {
            Some(j) => catch_unwind(AssertUnwindSafe(|| lock(j).run())).is_ok(),
            None => true,
        };
        for h in &self.helpers {
            let (m, cv) = &*h.control;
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
    let (m, cv) = &**control;
    let mut seen = 0;
    loop {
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
        cv.notify_all();
    }
}

impl<J: Job> Drop for Team<J> {
    fn drop(&mut self) {
        for h in &self.helpers {
            let (m, cv) = &*h.control;
            lock(m).exit = true;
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
        for _ in 0..100 {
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
