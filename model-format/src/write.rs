//! Serialising a [`ModelFile`] and replacing files atomically.

use std::collections::HashMap;
use std::io::Write;
use std::path::Path;

use safetensors::Dtype;
use safetensors::tensor::TensorView;

use crate::error::WriteError;
use crate::read::{ModelFile, hex_sha256};
use crate::schema::{ARCH_DIRAC_MLP, BEHAVIOR_PREFIX, CRITIC_PREFIX, FORMAT_NAME, keys};
use crate::weights::Tensor;

/// The conventional file name of a model version in a model directory.
pub fn default_file_name(model_version: u64) -> String {
    format!("model-v{model_version:08}.safetensors")
}

impl ModelFile {
    /// Serialises to safetensors bytes, always at the current format version and with the
    /// `sha256` of the data buffer in the metadata.
    pub fn to_bytes(&self) -> Result<Vec<u8>, WriteError> {
        let tensors = self.named_tensors();
        let mut meta = self.metadata()?;
        // the data buffer does not depend on the metadata, so hash a first pass
        let first = serialize(&tensors, meta.clone())?;
        let data_start = 8 + header_len(&first)?;
        meta.insert(keys::SHA256.into(), hex_sha256(&first[data_start..]));
        canonical_header(serialize(&tensors, meta)?)
    }

    /// [`to_bytes`](Self::to_bytes), then every check [`ModelFile::parse`] makes: the bytes
    /// a reader would refuse are [`WriteError::Refused`], so nothing unloadable is written.
    pub fn to_checked_bytes(&self) -> Result<Vec<u8>, WriteError> {
        let bytes = self.to_bytes()?;
        ModelFile::parse(&bytes).map_err(WriteError::Refused)?;
        Ok(bytes)
    }

    /// Serialises, checks ([`to_checked_bytes`](Self::to_checked_bytes)) and writes to `path`
    /// with [`write_atomic`].
    pub fn write_atomic(&self, path: impl AsRef<Path>) -> Result<(), WriteError> {
        write_atomic(path.as_ref(), &self.to_checked_bytes()?)
    }

    fn metadata(&self) -> Result<HashMap<String, String>, WriteError> {
        let p = &self.policy;
        let mut m = HashMap::new();
        let mut put = |k: &str, v: String| m.insert(k.to_string(), v);
        put(keys::FORMAT, FORMAT_NAME.into());
        put(
            keys::FORMAT_VERSION,
            crate::schema::FORMAT_VERSION.to_string(),
        );
        put(keys::MODEL_VERSION, self.info.model_version.to_string());
        put(keys::ARCH, ARCH_DIRAC_MLP.into());
        put(keys::OBS_DIM, p.obs_dim().to_string());
        put(keys::ACT_DIM, p.act_dim().to_string());
        put(keys::HIDDEN, join(&p.hidden()));
        put(keys::ACTIVATION, p.activation().to_string());
        put(keys::OUTPUT_ACTIVATION, p.output_activation().to_string());
        put(
            keys::OBS_NORM,
            if p.obs_norm().is_some() {
                "tensors"
            } else {
                "none"
            }
            .into(),
        );
        let mut components = Vec::new();
        if let Some(b) = &self.behavior {
            let s = b.spec();
            put(keys::BEHAVIOR_FOURIER, s.fourier.to_string());
            put(keys::BEHAVIOR_COND, s.cond.to_string());
            put(keys::BEHAVIOR_HIDDEN, s.hidden.to_string());
            put(keys::BEHAVIOR_BLOCKS, s.blocks.to_string());
            put(keys::BEHAVIOR_FF, s.ff.to_string());
            components.push("behavior");
        }
        if let Some(c) = &self.critic {
            put(keys::CRITIC_HIDDEN, c.spec().hidden.to_string());
            put(keys::CRITIC_LAYERS, c.spec().layers.to_string());
            components.push("critic");
        }
        if !components.is_empty() {
            put(keys::COMPONENTS, components.join(","));
        }
        for (k, v) in [
            (keys::CREATED_AT, &self.info.created_at),
            (keys::DATASET, &self.info.dataset),
            (keys::PROVENANCE, &self.info.provenance),
        ] {
            if let Some(v) = v {
                put(k, v.clone());
            }
        }
        for (k, v) in &self.info.extra {
            if keys::RESERVED.contains(&k.as_str()) {
                return Err(WriteError::Metadata {
                    key: k.clone(),
                    reason: "reserved by the schema; set it through the typed fields".into(),
                });
            }
            m.insert(k.clone(), v.clone());
        }
        Ok(m)
    }

    fn named_tensors(&self) -> Vec<(String, Vec<usize>, Vec<u8>)> {
        let mut out = Vec::new();
        let mut push = |name: String, shape: Vec<usize>, data: &[f32]| {
            out.push((
                name,
                shape,
                data.iter().flat_map(|v| v.to_le_bytes()).collect(),
            ));
        };
        for (i, l) in self.policy.layers().iter().enumerate() {
            let (w, b) = crate::schema::policy_layer_names(i);
            push(w, vec![l.out_dim, l.in_dim], &l.weight);
            push(b, vec![l.out_dim], &l.bias);
        }
        if let Some(n) = self.policy.obs_norm() {
            push("obs_mean".into(), vec![n.mean.len()], &n.mean);
            push("obs_std".into(), vec![n.std.len()], &n.std);
        }
        let components: [(&str, Option<&std::collections::BTreeMap<String, Tensor>>); 2] = [
            (BEHAVIOR_PREFIX, self.behavior.as_ref().map(|b| b.tensors())),
            (CRITIC_PREFIX, self.critic.as_ref().map(|c| c.tensors())),
        ];
        for (prefix, tensors) in components {
            for (name, t) in tensors.into_iter().flatten() {
                push(format!("{prefix}{name}"), t.shape.clone(), &t.data);
            }
        }
        out
    }
}

/// Serialises a plain state_dict (F32 tensors by name) with free-form metadata as a
/// safetensors file with a canonical header: what PyTorch's `safetensors.torch.load_file`
/// reads, and what the trainer's stage checkpoints are.
pub fn state_dict_to_bytes(
    tensors: &std::collections::BTreeMap<String, Tensor>,
    meta: &std::collections::BTreeMap<String, String>,
) -> Result<Vec<u8>, WriteError> {
    let raw: Vec<(String, Vec<usize>, Vec<u8>)> = tensors
        .iter()
        .map(|(name, t)| {
            let bytes = t.data.iter().flat_map(|v| v.to_le_bytes()).collect();
            (name.clone(), t.shape.clone(), bytes)
        })
        .collect();
    let meta: HashMap<String, String> = meta.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
    canonical_header(serialize(&raw, meta)?)
}

fn join(widths: &[usize]) -> String {
    widths
        .iter()
        .map(usize::to_string)
        .collect::<Vec<_>>()
        .join(",")
}

fn serialize(
    tensors: &[(String, Vec<usize>, Vec<u8>)],
    meta: HashMap<String, String>,
) -> Result<Vec<u8>, WriteError> {
    let views = tensors
        .iter()
        .map(|(name, shape, bytes)| {
            TensorView::new(Dtype::F32, shape.clone(), bytes)
                .map(|v| (name.as_str(), v))
                .map_err(|e| WriteError::Serialize(format!("tensor `{name}`: {e}")))
        })
        .collect::<Result<Vec<_>, _>>()?;
    safetensors::serialize(views, Some(meta)).map_err(|e| WriteError::Serialize(e.to_string()))
}

/// Rewrites the header with sorted keys: safetensors writes the metadata map in hash order,
/// and the same model should always give the same bytes.
fn canonical_header(bytes: Vec<u8>) -> Result<Vec<u8>, WriteError> {
    let n = header_len(&bytes)?;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n])
        .map_err(|e| WriteError::Serialize(format!("re-reading the header: {e}")))?;
    let mut text = serde_json::to_string(&sort_keys(header))
        .map_err(|e| WriteError::Serialize(e.to_string()))?;
    // the data buffer stays 8-byte aligned, as safetensors pads
    while !text.len().is_multiple_of(8) {
        text.push(' ');
    }
    let mut out = Vec::with_capacity(8 + text.len() + bytes.len() - 8 - n);
    out.extend((text.len() as u64).to_le_bytes());
    out.extend(text.as_bytes());
    out.extend(&bytes[8 + n..]);
    Ok(out)
}

fn sort_keys(v: serde_json::Value) -> serde_json::Value {
    match v {
        serde_json::Value::Object(map) => {
            let sorted: std::collections::BTreeMap<String, serde_json::Value> =
                map.into_iter().map(|(k, v)| (k, sort_keys(v))).collect();
            serde_json::Value::Object(sorted.into_iter().collect())
        }
        other => other,
    }
}

fn header_len(bytes: &[u8]) -> Result<usize, WriteError> {
    let prefix: [u8; 8] = bytes
        .get(..8)
        .and_then(|p| p.try_into().ok())
        .ok_or_else(|| WriteError::Serialize("serialised buffer shorter than 8 bytes".into()))?;
    Ok(u64::from_le_bytes(prefix) as usize)
}

/// Replaces `path` with `bytes` so that a reader sees the old file or the new one, never a mix:
/// a hidden temp file (`.NAME.XXXX.tmp`) in the same directory, written, set to mode 0644,
/// fsynced, renamed over `path`, then the directory fsynced so the rename survives a crash.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), WriteError> {
    let io = WriteError::at;
    let name = path.file_name().ok_or_else(|| WriteError::Io {
        path: path.to_path_buf(),
        error: std::io::Error::new(std::io::ErrorKind::InvalidInput, "not a file path"),
    })?;
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    let mut tmp = tempfile::Builder::new()
        .prefix(&format!(".{}.", name.to_string_lossy()))
        .suffix(".tmp")
        .tempfile_in(dir)
        .map_err(io(dir))?;
    tmp.write_all(bytes).map_err(io(tmp.path()))?;
    set_mode_0644(tmp.as_file()).map_err(io(tmp.path()))?;
    tmp.as_file().sync_all().map_err(io(tmp.path()))?;
    tmp.persist(path).map_err(|e| WriteError::Io {
        path: path.to_path_buf(),
        error: e.error,
    })?;
    std::fs::File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(io(dir))
}

#[cfg(unix)]
fn set_mode_0644(f: &std::fs::File) -> std::io::Result<()> {
    use std::os::unix::fs::PermissionsExt;
    f.set_permissions(std::fs::Permissions::from_mode(0o644))
}

#[cfg(not(unix))]
fn set_mode_0644(_: &std::fs::File) -> std::io::Result<()> {
    Ok(())
}

/// `time` as an RFC 3339 UTC timestamp (`2026-12-14T18:30:00Z`), for the `created_at` key.
pub fn rfc3339_utc(time: std::time::SystemTime) -> String {
    let secs = time
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let (days, rem) = (secs / 86_400, secs % 86_400);
    // civil-from-days (H. Hinnant), valid for every date after 1970
    let z = days as i64 + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1_460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}-{month:02}-{day:02}T{:02}:{:02}:{:02}Z",
        rem / 3600,
        rem / 60 % 60,
        rem % 60
    )
}

#[cfg(test)]
mod tests {
    use std::time::{Duration, UNIX_EPOCH};

    use super::rfc3339_utc;

    #[test]
    fn timestamps_match_known_dates() {
        assert_eq!(rfc3339_utc(UNIX_EPOCH), "1970-01-01T00:00:00Z");
        let at = |s| rfc3339_utc(UNIX_EPOCH + Duration::from_secs(s));
        assert_eq!(at(951_782_400), "2000-02-29T00:00:00Z");
        assert_eq!(at(1_797_359_400), "2026-12-15T18:30:00Z");
        assert_eq!(at(4_102_444_799), "2099-12-31T23:59:59Z");
    }
}
