//! Offline datasets in D4RL's layout, turned into Q-learning transitions (§7 of the spec).
//!
//! `observations [N, S]`, `actions [N, A]`, `rewards [N]`, `terminals [N]`, `timeouts [N]`
//! (and optionally `next_observations`, which upstream ignores): transition i is
//! `(obs[i], act[i], r[i], obs[i+1], terminals[i])`, transitions whose `timeouts[i]` is set are
//! skipped and the last row is dropped — D4RL's `qlearning_dataset` with `terminate_on_end =
//! False`, so a time-limit truncation is never terminal and never bootstraps into the next
//! episode. Rewards are then scaled as upstream's `iql_locomotion` / `iql_antmaze`.

pub mod bandit;
mod hdf5;
mod npz;
mod sampler;

pub use hdf5::read_hdf5;
pub use npz::{parse_npy, read_npz, write_npz};
pub use sampler::Sampler;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// A dense array read from a dataset file, converted to f32 (booleans become 0/1).
#[derive(Debug, Clone, PartialEq)]
pub struct Array {
    /// Dimensions.
    pub shape: Vec<usize>,
    /// Row-major values.
    pub data: Vec<f32>,
}

/// Why a dataset cannot be used; every variant names the file and, where there is one, the key.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// The file could not be opened or read.
    #[error("{}: {error}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        error: std::io::Error,
    },
    /// The container is malformed.
    #[error("{}: {reason}", path.display())]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// A key is missing, ragged, of the wrong rank or holds NaN/inf.
    #[error("{}: `{key}` {reason}", path.display())]
    Key {
        /// The file.
        path: PathBuf,
        /// The array.
        key: String,
        /// What is wrong.
        reason: String,
    },
    /// The data as a whole is unusable (empty, no complete episode for reward scaling, …).
    #[error("{}: {reason}", path.display())]
    Content {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
}

/// How rewards are rescaled before training (upstream `reward_tune`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum RewardScale {
    /// `r · 1000 / (max episode return − min episode return)` (upstream `iql_locomotion`).
    Locomotion,
    /// `r − 1` (upstream `iql_antmaze`).
    Antmaze,
    /// `r / (p99 − p1)` of the per-step rewards, so one step's rewards span about one unit
    /// whatever the file holds: upstream's locomotion rule gives that on D4RL's wide sets
    /// (halfcheetah-medium-v2: ×0.178; this rule ×0.168 on `halfcheetah-medium.npz`, where the
    /// locomotion rule, fed one policy's narrow returns, gives ×2.91).
    Spread,
    /// Rewards as stored.
    None,
}

impl RewardScale {
    /// AntMaze by name (upstream's rule); the per-step spread for everything else.
    pub fn for_task(task: &str) -> Self {
        if task.contains("antmaze") {
            RewardScale::Antmaze
        } else {
            RewardScale::Spread
        }
    }
}

/// Q-learning transitions, row-major per sample, f32.
#[derive(Debug, Clone, PartialEq)]
pub struct Dataset {
    /// Where it came from (file path or generator name).
    pub name: String,
    /// Observation width S.
    pub obs_dim: usize,
    /// Action width A.
    pub act_dim: usize,
    /// `[n, S]`.
    pub obs: Vec<f32>,
    /// `[n, A]`, divided by [`Dataset::action_scale`].
    pub act: Vec<f32>,
    /// `[n]`, after reward scaling.
    pub rew: Vec<f32>,
    /// `[n, S]`.
    pub next_obs: Vec<f32>,
    /// `[n]`, 1.0 for a true termination.
    pub done: Vec<f32>,
    /// Dataset actions were divided by this to fit the policy's tanh range (−1, 1); a served
    /// action is multiplied back by it.
    pub action_scale: f32,
    /// The factor rewards were multiplied by (locomotion scaling), for the record.
    pub reward_factor: f32,
}

impl Dataset {
    /// Number of transitions.
    pub fn len(&self) -> usize {
        self.rew.len()
    }

    /// Whether there are no transitions.
    pub fn is_empty(&self) -> bool {
        self.rew.is_empty()
    }

    /// Loads a `.npz` or `.hdf5`/`.h5` file in D4RL layout and applies §7.
    pub fn load(
        path: &Path,
        scale: RewardScale,
        action_scale: Option<f32>,
    ) -> Result<Self, DataError> {
        let arrays = read_arrays(path)?;
        Self::from_arrays(path, &arrays, scale, action_scale)
    }

    /// Builds transitions from D4RL-layout arrays (see the module docs).
    pub fn from_arrays(
        path: &Path,
        arrays: &BTreeMap<String, Array>,
        scale: RewardScale,
        action_scale: Option<f32>,
    ) -> Result<Self, DataError> {
        let key_err = |key: &str, reason: String| DataError::Key {
            path: path.to_path_buf(),
            key: key.to_string(),
            reason,
        };
        let get = |key: &str| {
            arrays
                .get(key)
                .ok_or_else(|| key_err(key, "is missing".into()))
        };
        let obs = get("observations")?;
        let act = get("actions")?;
        let rew = get("rewards")?;
        let term = get("terminals")?;
        let tout = get("timeouts")?;
        let n = obs.shape.first().copied().unwrap_or(0);
        if n < 2 {
            return Err(DataError::Content {
                path: path.to_path_buf(),
                reason: format!("{n} rows; at least 2 are needed for one transition"),
            });
        }
        let width = |key: &str, a: &Array| match a.shape[..] {
            [rows, w] if rows == n && w > 0 => Ok(w),
            _ => Err(key_err(
                key,
                format!("has shape {:?}, expected [{n}, width]", a.shape),
            )),
        };
        let s = width("observations", obs)?;
        let a = width("actions", act)?;
        for (key, arr) in [("rewards", rew), ("terminals", term), ("timeouts", tout)] {
            let ok = match arr.shape[..] {
                [rows] => rows == n,
                [rows, 1] => rows == n,
                _ => false,
            };
            if !ok {
                return Err(key_err(
                    key,
                    format!(
                        "has shape {:?}, expected [{n}] like observations",
                        arr.shape
                    ),
                ));
            }
        }
        if let Some(next) = arrays.get("next_observations") {
            width("next_observations", next)?;
        }
        for (key, arr) in [("observations", obs), ("actions", act), ("rewards", rew)] {
            if let Some(i) = arr.data.iter().position(|v| !v.is_finite()) {
                return Err(key_err(
                    key,
                    format!("holds a non-finite value at flat index {i}"),
                ));
            }
        }
        let max_abs = act.data.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        let action_scale = action_scale.unwrap_or(if max_abs > 1.0 { max_abs } else { 1.0 });
        if !(action_scale.is_finite() && action_scale > 0.0) {
            return Err(key_err(
                "actions",
                format!("action scale {action_scale} must be positive"),
            ));
        }
        let mut d = Dataset {
            name: path.display().to_string(),
            obs_dim: s,
            act_dim: a,
            obs: Vec::new(),
            act: Vec::new(),
            rew: Vec::new(),
            next_obs: Vec::new(),
            done: Vec::new(),
            action_scale,
            reward_factor: 1.0,
        };
        for i in 0..n - 1 {
            if tout.data[i] != 0.0 {
                continue;
            }
            d.obs.extend_from_slice(&obs.data[i * s..(i + 1) * s]);
            d.next_obs
                .extend_from_slice(&obs.data[(i + 1) * s..(i + 2) * s]);
            d.act.extend(
                act.data[i * a..(i + 1) * a]
                    .iter()
                    .map(|v| v / action_scale),
            );
            d.rew.push(rew.data[i]);
            d.done.push(if term.data[i] != 0.0 { 1.0 } else { 0.0 });
        }
        if d.is_empty() {
            return Err(DataError::Content {
                path: path.to_path_buf(),
                reason: "every transition is a timeout; nothing to train on".into(),
            });
        }
        d.scale_rewards(path, scale)?;
        Ok(d)
    }

    /// Multiplies every reward by `factor` (on top of any scaling already applied), for a
    /// user who knows the scale their critic should see (`srpo-train --reward-factor`).
    pub fn multiply_rewards(&mut self, factor: f32) {
        self.rew.iter_mut().for_each(|r| *r *= factor);
        self.reward_factor *= factor;
    }

    fn scale_rewards(&mut self, path: &Path, scale: RewardScale) -> Result<(), DataError> {
        match scale {
            RewardScale::None => {}
            RewardScale::Antmaze => self.rew.iter_mut().for_each(|r| *r -= 1.0),
            RewardScale::Spread => {
                // constant rewards make Q constant: any factor trains the same
                let spread = step_spread(&self.rew);
                self.multiply_rewards(if spread > 0.0 { 1.0 / spread } else { 1.0 });
            }
            RewardScale::Locomotion => {
                let (lo, hi) = return_range(&self.rew, &self.done, 1000).ok_or_else(|| {
                    DataError::Content {
                        path: path.to_path_buf(),
                        reason:
                            "no complete episode (terminal or 1000 steps) to scale rewards by; \
                             use --reward-scale none"
                                .into(),
                    }
                })?;
                if hi - lo <= 0.0 {
                    return Err(DataError::Content {
                        path: path.to_path_buf(),
                        reason: format!(
                            "every episode returns {hi}; locomotion scaling divides by the \
                             return range, use --reward-scale none"
                        ),
                    });
                }
                self.multiply_rewards((1000.0 / (hi - lo)) as f32);
            }
        }
        Ok(())
    }
}

/// The 1st-to-99th percentile range of per-step rewards, or the full range when that is zero
/// (sparse rewards: fewer than 1 % of steps pay).
pub fn step_spread(rew: &[f32]) -> f32 {
    let mut sorted = rew.to_vec();
    sorted.sort_by(f32::total_cmp);
    let at = |q: f64| sorted[((sorted.len() - 1) as f64 * q).round() as usize];
    match sorted.len() {
        0 => 0.0,
        _ if at(0.99) > at(0.01) => at(0.99) - at(0.01),
        n => sorted[n - 1] - sorted[0],
    }
}

/// Upstream's `return_range` over Q-learning transitions: an episode closes at a terminal or
/// when it reaches `max_len` steps; the trailing incomplete episode is not counted. Returns
/// `(min, max)` of the closed episodes' returns, `None` if there is none.
pub fn return_range(rew: &[f32], done: &[f32], max_len: usize) -> Option<(f64, f64)> {
    let (mut ret, mut len) = (0.0f64, 0usize);
    let mut range: Option<(f64, f64)> = None;
    for (r, d) in rew.iter().zip(done) {
        ret += f64::from(*r);
        len += 1;
        if *d != 0.0 || len == max_len {
            range = Some(range.map_or((ret, ret), |(lo, hi)| (lo.min(ret), hi.max(ret))));
            ret = 0.0;
            len = 0;
        }
    }
    range
}

/// Reads the arrays of a dataset file, by extension.
pub fn read_arrays(path: &Path) -> Result<BTreeMap<String, Array>, DataError> {
    match path.extension().and_then(|e| e.to_str()) {
        Some("npz") => read_npz(path),
        Some("hdf5" | "h5") => read_hdf5(path),
        _ => Err(DataError::Format {
            path: path.to_path_buf(),
            reason: "unknown dataset type; expected a .npz or .hdf5/.h5 file in D4RL layout".into(),
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn arrays(n: usize, timeouts: &[usize], terminals: &[usize]) -> BTreeMap<String, Array> {
        let col = |f: &dyn Fn(usize) -> f32| Array {
            shape: vec![n],
            data: (0..n).map(f).collect(),
        };
        let mut m = BTreeMap::new();
        m.insert(
            "observations".into(),
            Array {
                shape: vec![n, 2],
                data: (0..2 * n).map(|i| i as f32).collect(),
            },
        );
        m.insert(
            "actions".into(),
            Array {
                shape: vec![n, 1],
                data: (0..n).map(|i| i as f32 * 0.5 - 1.0).collect(),
            },
        );
        m.insert("rewards".into(), col(&|i| i as f32));
        m.insert(
            "terminals".into(),
            col(&|i| f32::from(terminals.contains(&i))),
        );
        m.insert(
            "timeouts".into(),
            col(&|i| f32::from(timeouts.contains(&i))),
        );
        m
    }

    #[test]
    fn timeouts_are_skipped_never_terminal_and_the_last_row_is_dropped() {
        let p = Path::new("t.npz");
        let d = Dataset::from_arrays(p, &arrays(6, &[2], &[4]), RewardScale::None, None)
            .expect("valid");
        // rows 0,1,3,4 (2 is a timeout, 5 is the last)
        assert_eq!(d.len(), 4);
        assert_eq!(d.rew, vec![0.0, 1.0, 3.0, 4.0]);
        assert_eq!(d.done, vec![0.0, 0.0, 0.0, 1.0]);
        assert_eq!(&d.next_obs[4..6], &[8.0, 9.0], "s' of row 3 is obs[4]");
        // actions up to 1.5 in magnitude are scaled into (−1, 1]
        assert_eq!(d.action_scale, 1.5);
    }

    #[test]
    fn locomotion_scaling_follows_upstream_return_range() {
        // rewards 0..5 with a terminal at 1 and at 4: episodes [0,1] → 1, [3,4] → 7 (row 2 is
        // a timeout), so the factor is 1000 / 6
        let p = Path::new("t.npz");
        let d = Dataset::from_arrays(p, &arrays(6, &[2], &[1, 4]), RewardScale::Locomotion, None)
            .expect("valid");
        assert!((d.reward_factor - 1000.0 / 6.0).abs() < 1e-3);
        assert!((d.rew[1] - 1000.0 / 6.0).abs() < 1e-3);
        assert_eq!(
            return_range(&[1.0; 2500], &[0.0; 2500], 1000),
            Some((1000.0, 1000.0))
        );
        let a = Dataset::from_arrays(p, &arrays(6, &[], &[]), RewardScale::Antmaze, Some(1.0))
            .expect("valid");
        assert_eq!(a.rew[0], -1.0);
    }

    #[test]
    fn spread_scaling_maps_the_per_step_percentile_range_to_one() {
        let p = Path::new("t.npz");
        let mut m = arrays(201, &[], &[]);
        // rewards 0..199 (the last row is dropped): p1 = 2, p99 = 197
        let d = Dataset::from_arrays(p, &m, RewardScale::Spread, None).expect("valid");
        assert!(
            (d.reward_factor - 1.0 / 195.0).abs() < 1e-6,
            "{}",
            d.reward_factor
        );
        // sparse: one step in 200 pays 5, so the percentiles agree and the full range is used
        m.get_mut("rewards").expect("rewards").data =
            (0..201).map(|i| if i == 7 { 5.0 } else { 0.0 }).collect();
        let d = Dataset::from_arrays(p, &m, RewardScale::Spread, None).expect("valid");
        assert_eq!(d.reward_factor, 0.2);
        // constant rewards are left alone
        m.get_mut("rewards").expect("rewards").data = vec![3.0; 201];
        let d = Dataset::from_arrays(p, &m, RewardScale::Spread, None).expect("valid");
        assert_eq!((d.reward_factor, d.rew[0]), (1.0, 3.0));
        assert_eq!(step_spread(&[]), 0.0);
    }

    #[test]
    fn a_reward_factor_multiplies_every_reward_and_is_recorded() {
        let p = Path::new("t.npz");
        let mut d = Dataset::from_arrays(p, &arrays(6, &[2], &[4]), RewardScale::None, None)
            .expect("valid");
        d.multiply_rewards(0.25);
        assert_eq!(d.rew, vec![0.0, 0.25, 0.75, 1.0]);
        assert_eq!(d.reward_factor, 0.25);
    }

    #[test]
    fn bad_arrays_are_named() {
        let p = Path::new("bad.npz");
        let mut m = arrays(6, &[], &[]);
        m.remove("timeouts");
        let e = Dataset::from_arrays(p, &m, RewardScale::None, None)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("bad.npz") && e.contains("`timeouts` is missing"),
            "{e}"
        );
        let mut m = arrays(6, &[], &[]);
        m.get_mut("rewards").expect("present").data.pop();
        m.get_mut("rewards").expect("present").shape = vec![5];
        let e = Dataset::from_arrays(p, &m, RewardScale::None, None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("`rewards` has shape [5]"), "{e}");
        let mut m = arrays(6, &[], &[]);
        m.get_mut("observations").expect("present").data[3] = f32::NAN;
        let e = Dataset::from_arrays(p, &m, RewardScale::None, None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("non-finite"), "{e}");
        let e = Dataset::from_arrays(p, &arrays(1, &[], &[]), RewardScale::None, None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("at least 2"), "{e}");
        let e = Dataset::from_arrays(
            p,
            &arrays(6, &[0, 1, 2, 3, 4], &[]),
            RewardScale::None,
            None,
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("every transition is a timeout"), "{e}");
        let e = Dataset::from_arrays(p, &arrays(6, &[], &[]), RewardScale::Locomotion, None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("no complete episode"), "{e}");
    }
}
