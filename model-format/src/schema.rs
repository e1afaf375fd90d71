//! The srpo schema on top of safetensors: metadata keys, limits, and the expected tensor table.

use std::collections::BTreeMap;
use std::fmt;
use std::str::FromStr;

/// Value of the `format` metadata key.
pub const FORMAT_NAME: &str = "srpo-policy";
/// The format version this crate writes.
pub const FORMAT_VERSION: u32 = 1;
/// Oldest format version this crate reads.
pub const MIN_FORMAT_VERSION: u32 = 1;
/// Value of the `arch` key for SRPO's deterministic tanh-MLP policy.
pub const ARCH_DIRAC_MLP: &str = "dirac-mlp";
/// Prefix that `SRPO.state_dict()` puts before the policy's tensors; accepted and stripped.
pub const SRPO_POLICY_PREFIX: &str = "SRPO_policy.";
/// Prefix of the diffusion behaviour model's tensors (upstream name of the module).
pub const BEHAVIOR_PREFIX: &str = "diffusion_behavior.";
/// Prefix of the IQL critic's tensors.
pub const CRITIC_PREFIX: &str = "critic.";

/// Metadata keys (all values are strings, as safetensors requires).
pub mod keys {
    /// Must be [`super::FORMAT_NAME`].
    pub const FORMAT: &str = "format";
    /// Integer; see [`super::FORMAT_VERSION`].
    pub const FORMAT_VERSION: &str = "format_version";
    /// Monotonic u64 chosen by the producer; the server serves the highest valid one.
    pub const MODEL_VERSION: &str = "model_version";
    /// Architecture, [`super::ARCH_DIRAC_MLP`].
    pub const ARCH: &str = "arch";
    /// Observation width S.
    pub const OBS_DIM: &str = "obs_dim";
    /// Action width A.
    pub const ACT_DIM: &str = "act_dim";
    /// Comma-separated hidden widths, e.g. `256,256`.
    pub const HIDDEN: &str = "hidden";
    /// Activation after every hidden layer.
    pub const ACTIVATION: &str = "activation";
    /// Activation after the last layer.
    pub const OUTPUT_ACTIVATION: &str = "output_activation";
    /// `none` or `tensors` (then `obs_mean`, `obs_std` are present).
    pub const OBS_NORM: &str = "obs_norm";
    /// Comma-separated optional components present: `behavior`, `critic`.
    pub const COMPONENTS: &str = "components";
    /// Lower-case hex sha256 of the data buffer (optional, verified when present).
    pub const SHA256: &str = "sha256";
    /// RFC 3339 UTC creation time (informational).
    pub const CREATED_AT: &str = "created_at";
    /// Dataset the model was trained on (informational).
    pub const DATASET: &str = "dataset";
    /// Free-form provenance: tool, stage steps, seed, git revision (informational).
    pub const PROVENANCE: &str = "provenance";
    /// Behaviour model: number of Gaussian Fourier frequencies (default 32).
    pub const BEHAVIOR_FOURIER: &str = "behavior_fourier";
    /// Behaviour model: time-conditioning width (default 128).
    pub const BEHAVIOR_COND: &str = "behavior_cond";
    /// Behaviour model: residual width (default 256).
    pub const BEHAVIOR_HIDDEN: &str = "behavior_hidden";
    /// Behaviour model: number of residual blocks (default 3).
    pub const BEHAVIOR_BLOCKS: &str = "behavior_blocks";
    /// Behaviour model: feed-forward width inside a block (default 1024).
    pub const BEHAVIOR_FF: &str = "behavior_ff";
    /// Critic: hidden width (default 256).
    pub const CRITIC_HIDDEN: &str = "critic_hidden";
    /// Critic: number of hidden layers (default 2).
    pub const CRITIC_LAYERS: &str = "critic_layers";

    /// Keys the schema owns; anything else is preserved as an extra.
    pub const RESERVED: &[&str] = &[
        FORMAT,
        FORMAT_VERSION,
        MODEL_VERSION,
        ARCH,
        OBS_DIM,
        ACT_DIM,
        HIDDEN,
        ACTIVATION,
        OUTPUT_ACTIVATION,
        OBS_NORM,
        COMPONENTS,
        SHA256,
        CREATED_AT,
        DATASET,
        PROVENANCE,
        BEHAVIOR_FOURIER,
        BEHAVIOR_COND,
        BEHAVIOR_HIDDEN,
        BEHAVIOR_BLOCKS,
        BEHAVIOR_FF,
        CRITIC_HIDDEN,
        CRITIC_LAYERS,
    ];
}

/// Size limits enforced before anything is allocated from a claimed size.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    /// Largest accepted file.
    pub max_file_bytes: u64,
    /// Largest accepted JSON header.
    pub max_header_bytes: u64,
    /// Largest observation, action or hidden width.
    pub max_dim: usize,
    /// Most hidden layers.
    pub max_hidden_layers: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_file_bytes: 256 << 20,
            max_header_bytes: 1 << 20,
            max_dim: 65_536,
            max_hidden_layers: 16,
        }
    }
}

/// A layer activation (closed set; unknown names are rejected).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Activation {
    /// max(x, 0)
    Relu,
    /// tanh(x)
    Tanh,
    /// x · tanh(softplus(x))
    Mish,
    /// x
    Identity,
}

impl Activation {
    /// The metadata spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            Activation::Relu => "relu",
            Activation::Tanh => "tanh",
            Activation::Mish => "mish",
            Activation::Identity => "identity",
        }
    }

    /// Applies the activation to one value (the reference definition every kernel matches).
    pub fn apply(self, x: f32) -> f32 {
        match self {
            Activation::Relu => x.max(0.0),
            Activation::Tanh => x.tanh(),
            // softplus with PyTorch's threshold of 20 to avoid exp overflow
            Activation::Mish => {
                let sp = if x > 20.0 { x } else { x.exp().ln_1p() };
                x * sp.tanh()
            }
            Activation::Identity => x,
        }
    }
}

#[cfg(feature = "clap")]
impl clap::ValueEnum for Activation {
    fn value_variants<'a>() -> &'a [Self] {
        &[
            Activation::Relu,
            Activation::Tanh,
            Activation::Mish,
            Activation::Identity,
        ]
    }
    fn to_possible_value(&self) -> Option<clap::builder::PossibleValue> {
        Some(clap::builder::PossibleValue::new(self.as_str()))
    }
}

impl fmt::Display for Activation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for Activation {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "relu" => Ok(Activation::Relu),
            "tanh" => Ok(Activation::Tanh),
            "mish" => Ok(Activation::Mish),
            "identity" => Ok(Activation::Identity),
            _ => Err("expected one of relu, tanh, mish, identity".into()),
        }
    }
}

/// What a producer says about a model; the derived fields (dims, activations) come from the
/// weights themselves.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct ModelInfo {
    /// Monotonic version; higher wins in the server.
    pub model_version: u64,
    /// RFC 3339 creation time.
    pub created_at: Option<String>,
    /// Dataset name or path.
    pub dataset: Option<String>,
    /// Tool, steps, seed, git revision.
    pub provenance: Option<String>,
    /// Metadata keys outside the schema, preserved as they are.
    pub extra: BTreeMap<String, String>,
}

/// Hyperparameters of the diffusion behaviour model (SRPO's `ScoreNet_IDQL`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BehaviorSpec {
    /// Gaussian Fourier frequencies (the embedding is twice as wide).
    pub fourier: usize,
    /// Time-conditioning width.
    pub cond: usize,
    /// Residual width.
    pub hidden: usize,
    /// Residual blocks.
    pub blocks: usize,
    /// Feed-forward width in a block.
    pub ff: usize,
}

impl Default for BehaviorSpec {
    fn default() -> Self {
        BehaviorSpec {
            fourier: 32,
            cond: 128,
            hidden: 256,
            blocks: 3,
            ff: 1024,
        }
    }
}

impl BehaviorSpec {
    /// Every tensor of the component (names without [`BEHAVIOR_PREFIX`]) and its shape.
    pub fn tensors(&self, obs_dim: usize, act_dim: usize) -> Vec<(String, Vec<usize>)> {
        let (h, c) = (self.hidden, self.cond);
        let mut t = vec![
            ("embed.0.W".to_string(), vec![self.fourier]),
            ("cond_model.0.weight".into(), vec![c, 2 * self.fourier]),
            ("cond_model.0.bias".into(), vec![c]),
            ("cond_model.2.weight".into(), vec![c, c]),
            ("cond_model.2.bias".into(), vec![c]),
            ("main.fc.weight".into(), vec![h, act_dim + obs_dim + c]),
            ("main.fc.bias".into(), vec![h]),
        ];
        for b in 0..self.blocks {
            let p = format!("main.blocks.{b}.");
            t.push((format!("{p}layer_norm.weight"), vec![h]));
            t.push((format!("{p}layer_norm.bias"), vec![h]));
            t.push((format!("{p}fc1.weight"), vec![self.ff, h]));
            t.push((format!("{p}fc1.bias"), vec![self.ff]));
            t.push((format!("{p}fc2.weight"), vec![h, self.ff]));
            t.push((format!("{p}fc2.bias"), vec![h]));
            // present in upstream checkpoints, unused by the forward pass
            t.push((format!("{p}residual.weight"), vec![h, h]));
            t.push((format!("{p}residual.bias"), vec![h]));
        }
        t.push(("main.out_fc.weight".into(), vec![act_dim, h]));
        t.push(("main.out_fc.bias".into(), vec![act_dim]));
        t
    }
}

/// Hyperparameters of the IQL critic (twin Q, its Polyak target, and V).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CriticSpec {
    /// Hidden width.
    pub hidden: usize,
    /// Hidden layers.
    pub layers: usize,
}

impl Default for CriticSpec {
    fn default() -> Self {
        CriticSpec {
            hidden: 256,
            layers: 2,
        }
    }
}

impl CriticSpec {
    /// Every tensor of the component (names without [`CRITIC_PREFIX`]) and its shape.
    /// Q networks take `[a, s]`, V takes `s`.
    pub fn tensors(&self, obs_dim: usize, act_dim: usize) -> Vec<(String, Vec<usize>)> {
        let mut t = Vec::new();
        let nets = [
            ("q0.q1", act_dim + obs_dim),
            ("q0.q2", act_dim + obs_dim),
            ("q0_target.q1", act_dim + obs_dim),
            ("q0_target.q2", act_dim + obs_dim),
            ("vf.v", obs_dim),
        ];
        for (net, input) in nets {
            let mut fan_in = input;
            for l in 0..=self.layers {
                let out = if l == self.layers { 1 } else { self.hidden };
                t.push((format!("{net}.{}.weight", 2 * l), vec![out, fan_in]));
                t.push((format!("{net}.{}.bias", 2 * l), vec![out]));
                fan_in = out;
            }
        }
        t
    }
}

/// Tensor names of policy layer `i` (`net.{2i}.weight`, `net.{2i}.bias`).
pub fn policy_layer_names(i: usize) -> (String, String) {
    (
        format!("net.{}.weight", 2 * i),
        format!("net.{}.bias", 2 * i),
    )
}
