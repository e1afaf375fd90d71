//! Large batches split over helper threads, the calling thread taking the first share.
//!
//! One core runs a batch of 64 at about 80 % of its FMA peak already (one product per layer,
//! see [`Policy::act_batch`]); only a second core takes the cost per observation further. The
//! helpers are `srpo-compute`'s [`Team`]: polled, then a condvar, no allocation per request once
//! the shares' buffers have grown to the largest batch, no CPU while idle, and the caller works
//! instead of waiting for a pool.
//!
//! A batch is split only when the previous one ended less than [`SPIN`] ago, while the helpers
//! still poll: waking a sleeping helper costs about as much as half a batch of 64 saves, so
//! batches at a control rate's spacing (a millisecond apart) stay on the calling thread and cost
//! what they cost there, and back-to-back batches (a planner's rollouts) take both cores.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use srpo_compute::team::{Job, Panicked, SPIN, Team, lock};

use crate::{ActError, Policy, Scratch};

/// Batches smaller than this stay on the calling thread: waking a helper costs more than it
/// saves on a few rows.
pub const SPLIT_MIN_ROWS: usize = 16;

/// Why a split batch failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum SplitError {
    /// The buffers do not fit the policy.
    #[error(transparent)]
    Act(#[from] ActError),
    /// A helper's share panicked (a bug; reported instead of a hang).
    #[error(transparent)]
    Panicked(#[from] Panicked),
}

/// One thread's share of a batch: its rows in, its actions out.
struct Share {
    policy: Arc<Policy>,
    scratch: Scratch,
    obs: Vec<f32>,
    actions: Vec<f32>,
    result: Result<(), ActError>,
}

impl Job for Share {
    fn run(&mut self) {
        self.result = self
            .policy
            .act_batch_with(&mut self.scratch, &self.obs, &mut self.actions);
    }
}

/// The helpers and when the last batch that could have used them ended.
struct Warm {
    team: Team<Share>,
    last: Option<Instant>,
}

/// A [`Policy`] whose back-to-back batches of [`SPLIT_MIN_ROWS`] or more are split over
/// `threads` threads, the caller's included. `Send + Sync`; two callers at once are correct (the
/// second runs its batch on its own thread while the helpers serve the first).
pub struct SplitPolicy {
    policy: Arc<Policy>,
    /// `None` with one thread.
    team: Option<Mutex<Warm>>,
    /// How soon after the last batch the helpers are taken to poll still: [`SPIN`].
    window: Duration,
}

impl std::fmt::Debug for SplitPolicy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SplitPolicy")
            .field("kernel", &self.policy.kernel())
            .field("threads", &self.threads())
            .finish()
    }
}

impl SplitPolicy {
    /// `policy` with `threads - 1` helper threads (none for 0 or 1), named `name-i`; at most
    /// as many threads as this process may run on at once (a second thread on the caller's
    /// only core would add its hand-off and save nothing).
    pub fn new(policy: Policy, threads: usize, name: &str) -> std::io::Result<Self> {
        let cores = std::thread::available_parallelism().map_or(1, usize::from);
        let threads = threads.min(cores);
        let policy = Arc::new(policy);
        let team = if threads > 1 {
            let shares = (0..threads)
                .map(|_| Share {
                    policy: policy.clone(),
                    scratch: Scratch::for_policy(&policy),
                    obs: Vec::new(),
                    actions: Vec::new(),
                    result: Ok(()),
                })
                .collect();
            Some(Mutex::new(Warm {
                team: Team::new(shares, name)?,
                last: None,
            }))
        } else {
            None
        };
        Ok(SplitPolicy {
            policy,
            team,
            window: SPIN,
        })
    }

    /// The policy itself (one observation, the kernel, the widths).
    pub fn policy(&self) -> &Policy {
        &self.policy
    }

    /// Threads a large batch is split over, the caller's included.
    pub fn threads(&self) -> usize {
        self.team.as_ref().map_or(1, |t| lock(t).team.jobs().len())
    }

    /// [`Policy::act_batch`], split over the threads when the batch has at least
    /// [`SPLIT_MIN_ROWS`] rows, the previous one ended less than [`SPIN`] ago and no other
    /// caller is using the threads. Equal to it row by row up to the order of summation.
    pub fn act_batch(&self, obs: &[f32], actions: &mut [f32]) -> Result<(), SplitError> {
        let o = self.policy.obs_dim();
        let rows = obs.len() / o.max(1);
        let warm = match &self.team {
            Some(t) if rows >= SPLIT_MIN_ROWS && obs.len() == rows * o => t.try_lock().ok(),
            _ => None,
        };
        let Some(mut warm) = warm else {
            return Ok(self.policy.act_batch(obs, actions)?);
        };
        let polling = warm.last.is_some_and(|t| t.elapsed() < self.window);
        let result = if polling {
            self.split(&warm.team, obs, actions)
        } else {
            self.policy
                .act_batch(obs, actions)
                .map_err(SplitError::from)
        };
        warm.last = Some(Instant::now());
        result
    }

    /// Runs `obs` as one share per thread.
    fn split(
        &self,
        team: &Team<Share>,
        obs: &[f32],
        actions: &mut [f32],
    ) -> Result<(), SplitError> {
        let (o, a) = (self.policy.obs_dim(), self.policy.act_dim());
        let rows = obs.len() / o;
        if actions.len() != rows * a {
            return Err(ActError::ActLen {
                expected: rows * a,
                found: actions.len(),
            }
            .into());
        }
        let per = rows.div_ceil(team.jobs().len());
        for (i, job) in team.jobs().iter().enumerate() {
            let mut s = lock(job);
            let r = (i * per).min(rows)..((i + 1) * per).min(rows);
            s.obs.clear();
            s.obs.extend_from_slice(&obs[r.start * o..r.end * o]);
            s.actions.resize(r.len() * a, 0.0);
        }
        team.run()?;
        for (i, job) in team.jobs().iter().enumerate() {
            let s = lock(job);
            s.result?;
            let start = (i * per).min(rows) * a;
            actions[start..start + s.actions.len()].copy_from_slice(&s.actions);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn policy() -> Policy {
        let w = srpo_test_kit::random_policy(&[5, 32, 32, 3], &mut srpo_test_kit::Rng(3), true);
        Policy::new(&w)
    }

    #[test]
    fn split_batches_equal_the_whole_batch_on_one_thread() {
        let p = policy();
        let cores = std::thread::available_parallelism().map_or(1, usize::from);
        // the default window, then one no busy machine's delay outlasts: every path is taken
        for window in [SPIN, Duration::from_secs(3600)] {
            let mut split = SplitPolicy::new(p.clone(), 3, "test").expect("spawn");
            split.window = window;
            assert_eq!(split.threads(), cores.min(3));
            for rows in [1, 2, SPLIT_MIN_ROWS - 1, SPLIT_MIN_ROWS, 17, 64, 100, 64] {
                let obs: Vec<f32> = (0..rows * 5).map(|i| (i as f32 * 0.37).sin()).collect();
                let mut whole = vec![0.0; rows * 3];
                p.act_batch(&obs, &mut whole).expect("fits");
                for _ in 0..2 {
                    let mut parts = vec![f32::NAN; rows * 3];
                    split.act_batch(&obs, &mut parts).expect("fits");
                    for (x, y) in whole.iter().zip(&parts) {
                        assert!((x - y).abs() <= 1e-6, "{rows} rows: {x} against {y}");
                    }
                }
            }
        }
    }

    #[test]
    fn wrong_buffers_are_errors_on_every_path() {
        let mut split = SplitPolicy::new(policy(), 2, "test").expect("spawn");
        split.window = Duration::from_secs(3600);
        let obs = vec![0.1; 64 * 5];
        let mut out = vec![0.0; 64 * 3];
        split.act_batch(&obs, &mut out).expect("fits");
        let mut short = vec![0.0; 64 * 3 - 1];
        assert!(matches!(
            split.act_batch(&obs, &mut short),
            Err(SplitError::Act(ActError::ActLen { .. }))
        ));
        assert!(matches!(
            split.act_batch(&obs[1..], &mut out),
            Err(SplitError::Act(ActError::Ragged { .. }))
        ));
    }
}
