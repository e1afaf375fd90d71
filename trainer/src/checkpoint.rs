//! Stage files: a finished stage's weights under upstream names (reusable by a later run, a
//! β sweep, or PyTorch), and a resumable snapshot of a running stage (weights, Adam moments,
//! RNG and sampler state, step). Both are safetensors files written atomically.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use srpo_model_format::import::read_safetensors_with_metadata;
use srpo_model_format::{Tensor, state_dict_to_bytes, write_atomic};
use srpo_nn::optim::Adam;
use srpo_nn::rng::Rng;
use srpo_nn::tensor::Mat;

use crate::TrainError;
use crate::data::Sampler;

/// Tensors and string metadata of a stage file.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StageFile {
    /// Tensors by name.
    pub tensors: BTreeMap<String, Tensor>,
    /// Metadata.
    pub meta: BTreeMap<String, String>,
}

/// The stage directory inside an output directory (the server does not look into it).
pub fn stage_dir(out: &Path) -> PathBuf {
    out.join("stages")
}

/// `stages/<stage>.safetensors`: the finished stage.
pub fn finished_path(out: &Path, stage: &str) -> PathBuf {
    stage_dir(out).join(format!("{stage}.safetensors"))
}

/// Takes `stages/<stage>.lock` (an advisory lock the kernel drops when the process ends, however
/// it ends) for as long as the returned file lives, so two runs never train the same stage of one
/// output directory at once. (Model versions are numbered under the directory's own
/// [`srpo_model_format::VersionLock`], which `srpo-model import` takes too.)
pub fn lock_stage(out: &Path, stage: &str) -> Result<std::fs::File, TrainError> {
    let dir = stage_dir(out);
    std::fs::create_dir_all(&dir).map_err(|e| TrainError::io(&dir, e))?;
    let path = dir.join(format!("{stage}.lock"));
    let file = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&path)
        .map_err(|e| TrainError::io(&path, e))?;
    match file.try_lock() {
        Ok(()) => Ok(file),
        Err(std::fs::TryLockError::WouldBlock) => Err(TrainError::Stage(format!(
            "{}: another srpo-train is training the {stage} stage in {}; wait for it, or use another --out",
            path.display(),
            out.display()
        ))),
        Err(std::fs::TryLockError::Error(e)) => Err(TrainError::io(&path, e)),
    }
}

/// `stages/<stage>.resume.safetensors`: the snapshot of an unfinished stage.
pub fn resume_path(out: &Path, stage: &str) -> PathBuf {
    stage_dir(out).join(format!("{stage}.resume.safetensors"))
}

impl StageFile {
    /// Writes the file atomically (a crash leaves the previous file or the new one).
    pub fn save(&self, path: &Path) -> Result<(), TrainError> {
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(|e| TrainError::io(dir, e))?;
        }
        let bytes = state_dict_to_bytes(&self.tensors, &self.meta)?;
        Ok(write_atomic(path, &bytes)?)
    }

    /// Reads a file written by [`StageFile::save`].
    pub fn load(path: &Path) -> Result<Self, TrainError> {
        let bytes = std::fs::read(path).map_err(|e| TrainError::io(path, e))?;
        let (tensors, meta) = read_safetensors_with_metadata(path, &bytes)
            .map_err(|e| TrainError::Stage(e.to_string()))?;
        Ok(StageFile { tensors, meta })
    }

    /// A metadata value, or an error naming the file and key.
    pub fn meta(&self, path: &Path, key: &str) -> Result<&str, TrainError> {
        self.meta.get(key).map(String::as_str).ok_or_else(|| {
            TrainError::Stage(format!("{}: metadata `{key}` is missing", path.display()))
        })
    }

    /// A parsed metadata value.
    pub fn meta_parse<T: std::str::FromStr>(
        &self,
        path: &Path,
        key: &str,
    ) -> Result<T, TrainError> {
        let v = self.meta(path, key)?;
        v.parse().map_err(|_| {
            TrainError::Stage(format!(
                "{}: metadata `{key}` = `{v}` does not parse",
                path.display()
            ))
        })
    }

    /// Stores an optimiser's moments as `{prefix}.m.{i}` / `{prefix}.v.{i}` and its step.
    pub fn put_adam(&mut self, prefix: &str, opt: &Adam) {
        for (kind, mats) in [("m", &opt.m), ("v", &opt.v)] {
            for (i, m) in mats.iter().enumerate() {
                self.tensors.insert(
                    format!("{prefix}.{kind}.{i}"),
                    Tensor {
                        shape: vec![m.nrows(), m.ncols()],
                        data: m.as_slice().to_vec(),
                    },
                );
            }
        }
        self.meta
            .insert(format!("{prefix}.step"), opt.step.to_string());
    }

    /// Restores moments stored by [`StageFile::put_adam`] into `opt` (same parameter shapes).
    pub fn take_adam(&self, path: &Path, prefix: &str, opt: &mut Adam) -> Result<(), TrainError> {
        let bad = |name: &str| {
            TrainError::Stage(format!(
                "{}: optimiser tensor `{name}` is missing or misshapen",
                path.display()
            ))
        };
        for (kind, mats) in [("m", &mut opt.m), ("v", &mut opt.v)] {
            for (i, m) in mats.iter_mut().enumerate() {
                let name = format!("{prefix}.{kind}.{i}");
                let t = self.tensors.get(&name).ok_or_else(|| bad(&name))?;
                if t.shape != [m.nrows(), m.ncols()] {
                    return Err(bad(&name));
                }
                *m = Mat::from_column_slice(m.nrows(), m.ncols(), &t.data);
            }
        }
        opt.step = self.meta_parse(path, &format!("{prefix}.step"))?;
        Ok(())
    }

    /// Stores the RNG and the sampler.
    pub fn put_stream(&mut self, rng: &Rng, sampler: &Sampler) {
        let s = rng.state();
        self.meta.insert(
            "rng".into(),
            format!("{:x},{:x},{:x},{:x}", s[0], s[1], s[2], s[3]),
        );
        let (pos, perm) = sampler.state();
        self.meta.insert("sampler.pos".into(), pos.to_string());
        self.meta
            .insert("sampler.batch".into(), sampler.batch().to_string());
        // indices are exact in f32 below 2^24 transitions; larger datasets restart the pass
        if perm.len() < (1 << 24) {
            self.tensors.insert(
                "sampler.perm".into(),
                Tensor {
                    shape: vec![perm.len()],
                    data: perm.iter().map(|&i| i as f32).collect(),
                },
            );
        }
    }

    /// Restores the RNG and the sampler (for a dataset of `n` transitions).
    pub fn take_stream(&self, path: &Path, n: usize) -> Result<(Rng, Option<Sampler>), TrainError> {
        let words: Vec<u64> = self
            .meta(path, "rng")?
            .split(',')
            .map(|w| u64::from_str_radix(w, 16))
            .collect::<Result<_, _>>()
            .map_err(|_| {
                TrainError::Stage(format!("{}: metadata `rng` does not parse", path.display()))
            })?;
        let state: [u64; 4] = words.try_into().map_err(|_| {
            TrainError::Stage(format!("{}: metadata `rng` needs 4 words", path.display()))
        })?;
        let rng = Rng::from_state(state);
        let sampler = match self.tensors.get("sampler.perm") {
            Some(t) if t.data.len() == n => Sampler::restore(
                self.meta_parse(path, "sampler.pos")?,
                t.data.iter().map(|&v| v as u32).collect(),
                self.meta_parse(path, "sampler.batch")?,
            ),
            _ => None,
        };
        Ok((rng, sampler))
    }
}
