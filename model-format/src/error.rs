//! Typed errors. Every variant names the field (metadata key or tensor) it is about; the
//! file-level wrappers add the path.

use std::path::PathBuf;

/// Why a byte buffer is not a valid model file. Each variant names the offending field.
#[derive(Debug, thiserror::Error, PartialEq)]
#[non_exhaustive]
pub enum ParseError {
    /// The buffer is larger than [`crate::Limits::max_file_bytes`].
    #[error("file is {got} bytes, over the limit of {limit} bytes")]
    FileTooLarge {
        /// Bytes in the buffer.
        got: u64,
        /// Configured limit.
        limit: u64,
    },
    /// Fewer than 8 bytes: not even the header length is present.
    #[error("file is {got} bytes, too short to hold the 8-byte header length")]
    TooShort {
        /// Bytes in the buffer.
        got: u64,
    },
    /// The header length prefix claims more than the limit allows.
    #[error("header length field claims {got} bytes, over the limit of {limit} bytes")]
    HeaderTooLarge {
        /// Claimed header length.
        got: u64,
        /// Configured limit.
        limit: u64,
    },
    /// The header length prefix points past the end of the buffer.
    #[error(
        "header length field claims {claimed} bytes but only {available} follow (truncated file?)"
    )]
    HeaderTruncated {
        /// Claimed header length.
        claimed: u64,
        /// Bytes after the prefix.
        available: u64,
    },
    /// The header describes more tensor data than the file holds.
    #[error(
        "the header describes {claimed} bytes of tensor data but only {available} follow it (truncated file?)"
    )]
    DataTruncated {
        /// End of the last tensor according to the header.
        claimed: u64,
        /// Bytes after the header.
        available: u64,
    },
    /// The header is not a UTF-8 JSON object.
    #[error("header is not valid JSON: {0}")]
    HeaderJson(String),
    /// The same tensor name appears twice (possibly after stripping the `SRPO_policy.` prefix).
    #[error("tensor `{tensor}` appears more than once")]
    DuplicateTensor {
        /// Tensor name.
        tensor: String,
    },
    /// The safetensors container itself is inconsistent (offsets, holes, sizes).
    #[error("safetensors container: {0}")]
    Container(String),
    /// No `__metadata__` map at all: a plain state_dict, not an srpo model file.
    #[error(
        "no `__metadata__` in the header: a plain state_dict, not an srpo model file (use `srpo-model import`)"
    )]
    NoMetadata,
    /// A required metadata key is absent.
    #[error("metadata key `{key}` is missing")]
    MissingKey {
        /// Metadata key.
        key: &'static str,
    },
    /// A metadata value does not parse or is out of range.
    #[error("metadata key `{key}` = {value:?}: {reason}")]
    InvalidValue {
        /// Metadata key.
        key: &'static str,
        /// The value found (truncated to 80 characters).
        value: String,
        /// What is wrong with it.
        reason: String,
    },
    /// `format` is not `srpo-policy`.
    #[error("metadata key `format` = {found:?}, expected \"srpo-policy\"")]
    WrongFormat {
        /// The value found.
        found: String,
    },
    /// `format_version` is newer (or older) than this reader supports.
    #[error("metadata key `format_version` = {found}: this reader supports {min}..={max}")]
    UnsupportedFormatVersion {
        /// Version found.
        found: u32,
        /// Oldest supported.
        min: u32,
        /// Newest supported.
        max: u32,
    },
    /// An expected tensor is absent.
    #[error("tensor `{tensor}` is missing")]
    MissingTensor {
        /// Tensor name.
        tensor: String,
    },
    /// A tensor that the schema does not know.
    #[error("tensor `{tensor}` is not part of the schema (unknown or of an absent component)")]
    UnexpectedTensor {
        /// Tensor name.
        tensor: String,
    },
    /// A tensor is not F32.
    #[error("tensor `{tensor}` has dtype {found}, expected F32")]
    WrongDtype {
        /// Tensor name.
        tensor: String,
        /// Dtype found.
        found: String,
    },
    /// A tensor's shape disagrees with the metadata.
    #[error("tensor `{tensor}` has shape {found:?}, expected {expected:?} from the metadata")]
    ShapeMismatch {
        /// Tensor name.
        tensor: String,
        /// Shape the metadata implies.
        expected: Vec<usize>,
        /// Shape in the file.
        found: Vec<usize>,
    },
    /// A NaN or infinity in a tensor.
    #[error("tensor `{tensor}` holds a non-finite value ({value}) at flat index {index}")]
    NonFinite {
        /// Tensor name.
        tensor: String,
        /// Flat index of the first bad value.
        index: usize,
        /// The value, printed.
        value: String,
    },
    /// `sha256` does not match the data buffer.
    #[error("metadata key `sha256` = {expected}, but the data buffer hashes to {found}")]
    ChecksumMismatch {
        /// Hash recorded in the file.
        expected: String,
        /// Hash of the bytes.
        found: String,
    },
    /// The weights violate an invariant beyond shapes (e.g. `obs_std` not positive).
    #[error(transparent)]
    Weights(#[from] WeightsError),
}

/// Inconsistent weights handed to a constructor (or found in a file).
#[derive(Debug, thiserror::Error, PartialEq)]
#[non_exhaustive]
pub enum WeightsError {
    /// A policy needs at least one layer.
    #[error("the policy has no layers")]
    NoLayers,
    /// Consecutive layers do not chain.
    #[error(
        "tensor `{tensor}`: layer input {found} does not match the previous layer's output {expected}"
    )]
    Chain {
        /// Tensor name of the offending weight.
        tensor: String,
        /// Previous output width.
        expected: usize,
        /// This layer's input width.
        found: usize,
    },
    /// `weight.len() != out * in` or `bias.len() != out`.
    #[error("tensor `{tensor}`: {found} values, expected {expected}")]
    Len {
        /// Tensor name.
        tensor: String,
        /// Expected element count.
        expected: usize,
        /// Element count found.
        found: usize,
    },
    /// A dimension outside [`crate::Limits`].
    #[error("`{field}` = {value} is outside 1..={max}")]
    DimOutOfRange {
        /// Field name.
        field: &'static str,
        /// The value.
        value: usize,
        /// The limit.
        max: usize,
    },
    /// `obs_std` must be finite and > 0.
    #[error("tensor `obs_std` has a non-positive value {value} at index {index}")]
    NonPositiveStd {
        /// Index of the offending entry.
        index: usize,
        /// The value, printed.
        value: String,
    },
    /// A component tensor is missing, extra or mis-shaped.
    #[error("component `{component}`: {reason}")]
    Component {
        /// `behavior` or `critic`.
        component: &'static str,
        /// What is wrong.
        reason: String,
    },
}

/// A model file could not be read: I/O or validation, with the path.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum FormatError {
    /// The file could not be opened or read.
    #[error("model file {}: {error}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        error: std::io::Error,
    },
    /// The bytes are not a valid model file.
    #[error("model file {}: {error}", path.display())]
    Invalid {
        /// The file.
        path: PathBuf,
        /// What is wrong, naming the field.
        error: ParseError,
    },
}

impl FormatError {
    /// The validation error, if this is one.
    pub fn parse_error(&self) -> Option<&ParseError> {
        match self {
            FormatError::Invalid { error, .. } => Some(error),
            FormatError::Io { .. } => None,
        }
    }
}

/// A model file could not be written.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum WriteError {
    /// Serialising the container failed.
    #[error("serialising the model: {0}")]
    Serialize(String),
    /// A metadata value would not survive a round trip (e.g. a key that the schema owns).
    #[error("metadata key `{key}`: {reason}")]
    Metadata {
        /// Metadata key.
        key: String,
        /// What is wrong.
        reason: String,
    },
    /// The serialised model fails the reader's own checks (a NaN or infinite weight, say): it
    /// is not written, since no reader would load it.
    #[error("the model would not load, so it is not written: {0}")]
    Refused(ParseError),
    /// Creating, writing, syncing or renaming failed.
    #[error("writing {}: {error}", path.display())]
    Io {
        /// The destination (or temp file) path.
        path: PathBuf,
        /// The I/O error.
        error: std::io::Error,
    },
}

impl WriteError {
    /// `map_err` adapter: an I/O error at `path`.
    pub(crate) fn at(path: &std::path::Path) -> impl FnOnce(std::io::Error) -> WriteError + use<> {
        let path = path.to_path_buf();
        move |error| WriteError::Io { path, error }
    }
}
