//! Parsing and validating a model file. Every check finishes before a [`ModelFile`] exists.

use std::collections::{BTreeMap, HashMap};
use std::fmt;
use std::io::Read;
use std::path::Path;

use safetensors::{Dtype, SafeTensors};
use serde::de::{Deserializer, IgnoredAny, MapAccess, Visitor};
use sha2::{Digest, Sha256};

use crate::error::{FormatError, ParseError};
use crate::schema::{
    self, ARCH_DIRAC_MLP, Activation, BEHAVIOR_PREFIX, BehaviorSpec, CRITIC_PREFIX, CriticSpec,
    FORMAT_NAME, FORMAT_VERSION, Limits, MIN_FORMAT_VERSION, ModelInfo, SRPO_POLICY_PREFIX, keys,
};
use crate::weights::{ComponentWeights, Linear, ObsNorm, PolicyWeights, Tensor};

/// A validated model: the policy and, optionally, the behaviour model and critic that the
/// diffusion baselines need.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelFile {
    /// Format version the file was written with.
    pub format_version: u32,
    /// Version and provenance.
    pub info: ModelInfo,
    /// The deterministic policy.
    pub policy: PolicyWeights,
    /// The diffusion behaviour model, if stored.
    pub behavior: Option<ComponentWeights<BehaviorSpec>>,
    /// The IQL critic, if stored.
    pub critic: Option<ComponentWeights<CriticSpec>>,
    /// The sha256 of the data buffer as recorded in the file (already verified), if any.
    pub data_sha256: Option<String>,
}

impl ModelFile {
    /// A model holding only a policy, at the current format version.
    pub fn new(info: ModelInfo, policy: PolicyWeights) -> Self {
        ModelFile {
            format_version: FORMAT_VERSION,
            info,
            policy,
            behavior: None,
            critic: None,
            data_sha256: None,
        }
    }

    /// Reads and validates a file with the default [`Limits`].
    pub fn read(path: impl AsRef<Path>) -> Result<Self, FormatError> {
        Self::read_with_limits(path, &Limits::default())
    }

    /// Reads and validates a file. Oversized files are rejected from their length, before
    /// anything is read.
    pub fn read_with_limits(path: impl AsRef<Path>, limits: &Limits) -> Result<Self, FormatError> {
        let path = path.as_ref();
        let file = std::fs::File::open(path).map_err(|error| FormatError::Io {
            path: path.to_path_buf(),
            error,
        })?;
        Self::read_open_file(file, path, limits)
    }

    /// Reads and validates a file the caller has opened (after its own checks on the open
    /// handle, e.g. owner and mode: checking the handle, not the path, leaves no window for a
    /// swap); `path` names it in errors.
    pub fn read_open_file(
        file: std::fs::File,
        path: &Path,
        limits: &Limits,
    ) -> Result<Self, FormatError> {
        let io = |error| FormatError::Io {
            path: path.to_path_buf(),
            error,
        };
        let invalid = |error| FormatError::Invalid {
            path: path.to_path_buf(),
            error,
        };
        let len = file.metadata().map_err(io)?.len();
        if len > limits.max_file_bytes {
            return Err(invalid(ParseError::FileTooLarge {
                got: len,
                limit: limits.max_file_bytes,
            }));
        }
        let mut bytes = Vec::with_capacity(len as usize);
        // `take` bounds the read even if the file grows after the length check
        file.take(limits.max_file_bytes + 1)
            .read_to_end(&mut bytes)
            .map_err(io)?;
        Self::parse_with_limits(&bytes, limits).map_err(invalid)
    }

    /// Validates a buffer with the default [`Limits`].
    pub fn parse(bytes: &[u8]) -> Result<Self, ParseError> {
        Self::parse_with_limits(bytes, &Limits::default())
    }

    /// Validates a buffer: container, schema, exact tensor set and shapes, checksum, finiteness.
    pub fn parse_with_limits(bytes: &[u8], limits: &Limits) -> Result<Self, ParseError> {
        let header_len = check_framing(bytes, limits)?;
        let (_, st_meta) = SafeTensors::read_metadata(bytes).map_err(|e| {
            container_error(e, &bytes[8..8 + header_len], bytes.len() - 8 - header_len)
        })?;
        let raw = st_meta.metadata().as_ref().ok_or(ParseError::NoMetadata)?;
        let meta = Meta::parse(raw, limits)?;
        let st =
            SafeTensors::deserialize(bytes).map_err(|e| ParseError::Container(e.to_string()))?;

        // canonical name -> view; `SRPO_policy.` is stripped so both spellings load
        let mut views = BTreeMap::new();
        for (name, view) in st.iter() {
            let canonical = name.strip_prefix(SRPO_POLICY_PREFIX).unwrap_or(name);
            if views.insert(canonical.to_string(), view).is_some() {
                return Err(ParseError::DuplicateTensor {
                    tensor: canonical.to_string(),
                });
            }
        }
        let table = meta.expected_tensors();
        if let Some(name) = views.keys().find(|n| !table.contains_key(*n)) {
            return Err(ParseError::UnexpectedTensor {
                tensor: name.clone(),
            });
        }
        for (name, shape) in &table {
            let view = views.get(name).ok_or_else(|| ParseError::MissingTensor {
                tensor: name.clone(),
            })?;
            if view.dtype() != Dtype::F32 {
                return Err(ParseError::WrongDtype {
                    tensor: name.clone(),
                    found: view.dtype().to_string(),
                });
            }
            if view.shape() != shape.as_slice() {
                return Err(ParseError::ShapeMismatch {
                    tensor: name.clone(),
                    expected: shape.clone(),
                    found: view.shape().to_vec(),
                });
            }
        }
        if let Some(expected) = &meta.sha256 {
            let found = hex_sha256(&bytes[8 + header_len..]);
            if &found != expected {
                return Err(ParseError::ChecksumMismatch {
                    expected: expected.clone(),
                    found,
                });
            }
        }
        // decode only now: every size involved has been checked against the buffer
        let mut tensors = BTreeMap::new();
        for (name, view) in views {
            let data = decode_finite(&name, view.data())?;
            tensors.insert(
                name,
                Tensor {
                    shape: view.shape().to_vec(),
                    data,
                },
            );
        }
        meta.build(tensors, limits)
    }
}

/// Checks the size limits and the header-length prefix; returns the header length.
fn check_framing(bytes: &[u8], limits: &Limits) -> Result<usize, ParseError> {
    let len = bytes.len() as u64;
    if len > limits.max_file_bytes {
        return Err(ParseError::FileTooLarge {
            got: len,
            limit: limits.max_file_bytes,
        });
    }
    let prefix: [u8; 8] = bytes
        .get(..8)
        .and_then(|p| p.try_into().ok())
        .ok_or(ParseError::TooShort { got: len })?;
    let n = u64::from_le_bytes(prefix);
    if n > limits.max_header_bytes {
        return Err(ParseError::HeaderTooLarge {
            got: n,
            limit: limits.max_header_bytes,
        });
    }
    if n > len - 8 {
        return Err(ParseError::HeaderTruncated {
            claimed: n,
            available: len - 8,
        });
    }
    let header = &bytes[8..8 + n as usize];
    if let Some(dup) = duplicate_top_level_key(header)? {
        return Err(ParseError::DuplicateTensor { tensor: dup });
    }
    Ok(n as usize)
}

/// Names the commonest container failure, a truncated data buffer, in plain words.
fn container_error(e: safetensors::SafeTensorError, header: &[u8], available: usize) -> ParseError {
    let claimed = serde_json::from_slice::<serde_json::Value>(header)
        .ok()
        .and_then(|v| {
            v.as_object()?
                .values()
                .filter_map(|t| t.get("data_offsets")?.get(1)?.as_u64())
                .max()
        });
    match claimed {
        Some(end) if end > available as u64 => ParseError::DataTruncated {
            claimed: end,
            available: available as u64,
        },
        _ => ParseError::Container(e.to_string()),
    }
}

/// serde_json keeps the last of two equal keys; a model file must not say two things at once.
pub(crate) fn duplicate_top_level_key(header: &[u8]) -> Result<Option<String>, ParseError> {
    struct Keys;
    impl<'de> Visitor<'de> for Keys {
        type Value = Option<String>;
        fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
            f.write_str("a JSON object")
        }
        fn visit_map<M: MapAccess<'de>>(self, mut map: M) -> Result<Self::Value, M::Error> {
            let mut seen = std::collections::HashSet::new();
            let mut dup = None;
            while let Some(k) = map.next_key::<String>()? {
                map.next_value::<IgnoredAny>()?;
                if !seen.insert(k.clone()) && dup.is_none() {
                    dup = Some(k);
                }
            }
            Ok(dup)
        }
    }
    let text = std::str::from_utf8(header)
        .map_err(|e| ParseError::HeaderJson(format!("not UTF-8: {e}")))?;
    let mut de = serde_json::Deserializer::from_str(text);
    let dup = (&mut de)
        .deserialize_map(Keys)
        .map_err(|e| ParseError::HeaderJson(e.to_string()))?;
    // trailing spaces are how writers pad to 8 bytes; anything else is garbage
    de.end()
        .map_err(|e| ParseError::HeaderJson(e.to_string()))?;
    Ok(dup)
}

fn decode_finite(name: &str, bytes: &[u8]) -> Result<Vec<f32>, ParseError> {
    let data: Vec<f32> = bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    if let Some((index, v)) = data.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        return Err(ParseError::NonFinite {
            tensor: name.to_string(),
            index,
            value: v.to_string(),
        });
    }
    Ok(data)
}

/// Lower-case hex sha256 of `bytes` (the form the `sha256` metadata key holds).
pub fn hex_sha256(bytes: &[u8]) -> String {
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// The metadata map, parsed and range-checked.
struct Meta {
    format_version: u32,
    info: ModelInfo,
    obs_dim: usize,
    act_dim: usize,
    hidden: Vec<usize>,
    activation: Activation,
    output_activation: Activation,
    obs_norm: bool,
    behavior: Option<BehaviorSpec>,
    critic: Option<CriticSpec>,
    sha256: Option<String>,
}

fn invalid(key: &'static str, value: &str, reason: impl Into<String>) -> ParseError {
    ParseError::InvalidValue {
        key,
        value: value.chars().take(80).collect(),
        reason: reason.into(),
    }
}

struct Fields<'a> {
    raw: &'a HashMap<String, String>,
    limits: &'a Limits,
}

impl Fields<'_> {
    fn required(&self, key: &'static str) -> Result<&str, ParseError> {
        self.raw
            .get(key)
            .map(String::as_str)
            .ok_or(ParseError::MissingKey { key })
    }
    fn optional(&self, key: &'static str) -> Option<&str> {
        self.raw.get(key).map(String::as_str)
    }
    fn dim(&self, key: &'static str, v: &str) -> Result<usize, ParseError> {
        let max = self.limits.max_dim;
        match v.trim().parse::<usize>() {
            Ok(d) if (1..=max).contains(&d) => Ok(d),
            Ok(_) => Err(invalid(key, v, format!("must be in 1..={max}"))),
            Err(e) => Err(invalid(key, v, format!("not a whole number: {e}"))),
        }
    }
    fn dim_or(&self, key: &'static str, default: usize) -> Result<usize, ParseError> {
        self.optional(key).map_or(Ok(default), |v| self.dim(key, v))
    }
    fn activation(&self, key: &'static str) -> Result<Activation, ParseError> {
        let v = self.required(key)?;
        v.parse().map_err(|reason: String| invalid(key, v, reason))
    }
}

impl Meta {
    fn parse(raw: &HashMap<String, String>, limits: &Limits) -> Result<Self, ParseError> {
        let f = Fields { raw, limits };
        let format = f.required(keys::FORMAT)?;
        if format != FORMAT_NAME {
            return Err(ParseError::WrongFormat {
                found: format.chars().take(80).collect(),
            });
        }
        let v = f.required(keys::FORMAT_VERSION)?;
        let format_version: u32 = v
            .parse()
            .map_err(|e| invalid(keys::FORMAT_VERSION, v, format!("not an integer: {e}")))?;
        if !(MIN_FORMAT_VERSION..=FORMAT_VERSION).contains(&format_version) {
            return Err(ParseError::UnsupportedFormatVersion {
                found: format_version,
                min: MIN_FORMAT_VERSION,
                max: FORMAT_VERSION,
            });
        }
        let v = f.required(keys::MODEL_VERSION)?;
        let model_version: u64 = v
            .parse()
            .map_err(|e| invalid(keys::MODEL_VERSION, v, format!("not a u64: {e}")))?;
        let arch = f.required(keys::ARCH)?;
        if arch != ARCH_DIRAC_MLP {
            return Err(invalid(
                keys::ARCH,
                arch,
                format!("expected {ARCH_DIRAC_MLP:?}"),
            ));
        }
        let obs_dim = f.dim(keys::OBS_DIM, f.required(keys::OBS_DIM)?)?;
        let act_dim = f.dim(keys::ACT_DIM, f.required(keys::ACT_DIM)?)?;
        let h = f.required(keys::HIDDEN)?;
        let hidden = if h.trim().is_empty() {
            Vec::new()
        } else {
            // count before parsing so a huge list is refused without building it
            if h.split(',').count() > limits.max_hidden_layers {
                return Err(invalid(
                    keys::HIDDEN,
                    h,
                    format!("more than {} hidden layers", limits.max_hidden_layers),
                ));
            }
            h.split(',')
                .map(|w| f.dim(keys::HIDDEN, w))
                .collect::<Result<_, _>>()?
        };
        let activation = f.activation(keys::ACTIVATION)?;
        let output_activation = f.activation(keys::OUTPUT_ACTIVATION)?;
        let obs_norm = match f.optional(keys::OBS_NORM).unwrap_or("none") {
            "none" => false,
            "tensors" => true,
            other => {
                return Err(invalid(
                    keys::OBS_NORM,
                    other,
                    "expected \"none\" or \"tensors\"",
                ));
            }
        };
        let (mut behavior, mut critic) = (None, None);
        for c in f
            .optional(keys::COMPONENTS)
            .unwrap_or("")
            .split(',')
            .map(str::trim)
            .filter(|c| !c.is_empty())
        {
            match c {
                "behavior" if behavior.is_none() => {
                    let d = BehaviorSpec::default();
                    behavior = Some(BehaviorSpec {
                        fourier: f.dim_or(keys::BEHAVIOR_FOURIER, d.fourier)?,
                        cond: f.dim_or(keys::BEHAVIOR_COND, d.cond)?,
                        hidden: f.dim_or(keys::BEHAVIOR_HIDDEN, d.hidden)?,
                        blocks: f.dim_or(keys::BEHAVIOR_BLOCKS, d.blocks)?,
                        ff: f.dim_or(keys::BEHAVIOR_FF, d.ff)?,
                    });
                }
                "critic" if critic.is_none() => {
                    let d = CriticSpec::default();
                    critic = Some(CriticSpec {
                        hidden: f.dim_or(keys::CRITIC_HIDDEN, d.hidden)?,
                        layers: f.dim_or(keys::CRITIC_LAYERS, d.layers)?,
                    });
                }
                _ => {
                    return Err(invalid(
                        keys::COMPONENTS,
                        f.optional(keys::COMPONENTS).unwrap_or(""),
                        format!("unknown or repeated component {c:?}"),
                    ));
                }
            }
        }
        // a component's hyperparameters without the component would be silently ignored
        for (key, present) in [
            (keys::BEHAVIOR_FOURIER, behavior.is_some()),
            (keys::BEHAVIOR_COND, behavior.is_some()),
            (keys::BEHAVIOR_HIDDEN, behavior.is_some()),
            (keys::BEHAVIOR_BLOCKS, behavior.is_some()),
            (keys::BEHAVIOR_FF, behavior.is_some()),
            (keys::CRITIC_HIDDEN, critic.is_some()),
            (keys::CRITIC_LAYERS, critic.is_some()),
        ] {
            if let Some(v) = f.optional(key).filter(|_| !present) {
                return Err(invalid(
                    key,
                    v,
                    "set, but `components` does not list its component",
                ));
            }
        }
        if behavior.is_some_and(|b| b.blocks > limits.max_hidden_layers) {
            return Err(invalid(
                keys::BEHAVIOR_BLOCKS,
                f.optional(keys::BEHAVIOR_BLOCKS).unwrap_or(""),
                format!("more than {} blocks", limits.max_hidden_layers),
            ));
        }
        if critic.is_some_and(|c| c.layers > limits.max_hidden_layers) {
            return Err(invalid(
                keys::CRITIC_LAYERS,
                f.optional(keys::CRITIC_LAYERS).unwrap_or(""),
                format!("more than {} layers", limits.max_hidden_layers),
            ));
        }
        let sha256 = match f.optional(keys::SHA256) {
            None => None,
            Some(s) if s.len() == 64 && s.bytes().all(|b| b.is_ascii_hexdigit()) => {
                Some(s.to_ascii_lowercase())
            }
            Some(s) => return Err(invalid(keys::SHA256, s, "expected 64 hex digits")),
        };
        let extra = raw
            .iter()
            .filter(|(k, _)| !keys::RESERVED.contains(&k.as_str()))
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        Ok(Meta {
            format_version,
            info: ModelInfo {
                model_version,
                created_at: f.optional(keys::CREATED_AT).map(str::to_string),
                dataset: f.optional(keys::DATASET).map(str::to_string),
                provenance: f.optional(keys::PROVENANCE).map(str::to_string),
                extra,
            },
            obs_dim,
            act_dim,
            hidden,
            activation,
            output_activation,
            obs_norm,
            behavior,
            critic,
            sha256,
        })
    }

    /// Canonical tensor name -> shape, for everything the metadata says is in the file.
    fn expected_tensors(&self) -> BTreeMap<String, Vec<usize>> {
        let mut t = BTreeMap::new();
        let mut fan_in = self.obs_dim;
        for (i, &out) in self.hidden.iter().chain([&self.act_dim]).enumerate() {
            let (w, b) = schema::policy_layer_names(i);
            t.insert(w, vec![out, fan_in]);
            t.insert(b, vec![out]);
            fan_in = out;
        }
        if self.obs_norm {
            t.insert("obs_mean".into(), vec![self.obs_dim]);
            t.insert("obs_std".into(), vec![self.obs_dim]);
        }
        if let Some(b) = &self.behavior {
            for (n, s) in b.tensors(self.obs_dim, self.act_dim) {
                t.insert(format!("{BEHAVIOR_PREFIX}{n}"), s);
            }
        }
        if let Some(c) = &self.critic {
            for (n, s) in c.tensors(self.obs_dim, self.act_dim) {
                t.insert(format!("{CRITIC_PREFIX}{n}"), s);
            }
        }
        t
    }

    fn build(
        self,
        mut tensors: BTreeMap<String, Tensor>,
        limits: &Limits,
    ) -> Result<ModelFile, ParseError> {
        // the table check guarantees presence; a miss here would be a bug, reported not panicked
        let mut take = |name: &str| {
            tensors
                .remove(name)
                .ok_or_else(|| ParseError::MissingTensor {
                    tensor: name.to_string(),
                })
        };
        let mut layers = Vec::with_capacity(self.hidden.len() + 1);
        for i in 0..=self.hidden.len() {
            let (w, b) = schema::policy_layer_names(i);
            let w = take(&w)?;
            let b = take(&b)?;
            layers.push(Linear {
                out_dim: w.shape[0],
                in_dim: w.shape[1],
                weight: w.data,
                bias: b.data,
            });
        }
        let obs_norm = if self.obs_norm {
            Some(ObsNorm {
                mean: take("obs_mean")?.data,
                std: take("obs_std")?.data,
            })
        } else {
            None
        };
        let policy = PolicyWeights::new(
            layers,
            self.activation,
            self.output_activation,
            obs_norm,
            limits,
        )?;
        let mut split = |prefix: &str| -> BTreeMap<String, Tensor> {
            let names: Vec<String> = tensors
                .keys()
                .filter(|k| k.starts_with(prefix))
                .cloned()
                .collect();
            names
                .into_iter()
                .filter_map(|k| {
                    let t = tensors.remove(&k)?;
                    Some((k[prefix.len()..].to_string(), t))
                })
                .collect()
        };
        let behavior = match self.behavior {
            Some(spec) => Some(ComponentWeights::new(
                "behavior",
                spec,
                &spec.tensors(self.obs_dim, self.act_dim),
                split(BEHAVIOR_PREFIX),
            )?),
            None => None,
        };
        let critic = match self.critic {
            Some(spec) => Some(ComponentWeights::new(
                "critic",
                spec,
                &spec.tensors(self.obs_dim, self.act_dim),
                split(CRITIC_PREFIX),
            )?),
            None => None,
        };
        Ok(ModelFile {
            format_version: self.format_version,
            info: self.info,
            policy,
            behavior,
            critic,
            data_sha256: self.sha256,
        })
    }
}
