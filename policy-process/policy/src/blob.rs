//! Parameter blobs: safetensors files a PyTorch user can load into the
//! equivalent module, validated strictly on the way in.
//!
//! Tensors (f32, little-endian): the network's state_dict (`Architecture::layout`)
//! plus `obs_norm.mean` [11] and `obs_norm.std` [11]. Metadata: `format`,
//! `format_version`, `arch`, `channels`, `gating` (CNN only), and optionally
//! `action_filter_hz`, `obs_clip`, `training_step`, `parent`.

use std::collections::HashMap;
use std::fmt;
use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};

use safetensors::tensor::{Dtype, SafeTensorError, SafeTensors};
use sha2::{Digest, Sha256};

use crate::arch::{Architecture, CnnSpec, MlpSpec, join};
use crate::normalizer::{Normalizer, NormalizerError};
use crate::params::{PolicyParams, Provenance};
use crate::probe::{ProbeError, probe};
use crate::robot::OBS_LEN;

/// Value of the `format` metadata key.
pub const FORMAT_NAME: &str = "rally-policy";
/// Value of the `format_version` metadata key this library reads and writes.
pub const FORMAT_VERSION: &str = "1";
/// Largest blob accepted: the contract's limit, the size of the shared-memory slice blobs
/// travel in.
pub const MAX_BLOB_BYTES: usize = rally_contract::MAX_PARAM_BLOB_BYTES;
/// Name of the tensor holding the observation normalizer's per-feature mean, shape [11].
pub const NORMALIZER_MEAN: &str = "obs_norm.mean";
/// Name of the tensor holding the observation normalizer's per-feature standard deviation, shape
/// [11], every value > 0.
pub const NORMALIZER_STD: &str = "obs_norm.std";

const KEY_FORMAT: &str = "format";
const KEY_VERSION: &str = "format_version";
const KEY_ARCH: &str = "arch";
const KEY_CHANNELS: &str = "channels";
const KEY_GATING: &str = "gating";
const KEY_FILTER: &str = "action_filter_hz";
const KEY_CLIP: &str = "obs_clip";
const KEY_STEP: &str = "training_step";
const KEY_PARENT: &str = "parent";
/// The metadata keys of one network (a single blob's keys but `format` and `format_version`).
pub(crate) const NETWORK_KEYS: [&str; 7] = [
    KEY_ARCH,
    KEY_CHANNELS,
    KEY_GATING,
    KEY_FILTER,
    KEY_CLIP,
    KEY_STEP,
    KEY_PARENT,
];

/// Whether `key` is a single blob's metadata key.
fn is_known_key(key: &str) -> bool {
    key == KEY_FORMAT || key == KEY_VERSION || NETWORK_KEYS.contains(&key)
}

/// SHA-256 over the tensors in canonical order: the network's layout order,
/// then `obs_norm.mean`, `obs_norm.std`; for each, the name, the shape and the
/// little-endian f32 bytes, each preceded by its length as a u64 LE. Metadata
/// is not hashed, so the same weights always have the same hash.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct ContentHash([u8; 32]);

impl ContentHash {
    /// The hash from its 32 raw SHA-256 bytes.
    pub fn from_bytes(bytes: [u8; 32]) -> Self {
        Self(bytes)
    }

    /// The 32 raw SHA-256 bytes.
    pub fn as_bytes(&self) -> &[u8; 32] {
        &self.0
    }

    /// First 8 bytes, big-endian, so `{:016x}` of it is the hex form's prefix.
    /// This is the identifier carried in frames.
    pub fn as_u64(&self) -> u64 {
        let mut prefix = [0; 8];
        prefix.copy_from_slice(&self.0[..8]);
        u64::from_be_bytes(prefix)
    }

    /// 64 lowercase or uppercase hex digits.
    pub fn from_hex(text: &str) -> Option<Self> {
        if text.len() != 64 || !text.is_ascii() {
            return None;
        }
        let mut bytes = [0; 32];
        for (byte, pair) in bytes.iter_mut().zip(text.as_bytes().chunks_exact(2)) {
            let pair = std::str::from_utf8(pair).ok()?;
            *byte = u8::from_str_radix(pair, 16).ok()?;
        }
        Some(Self(bytes))
    }
}

impl fmt::Display for ContentHash {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for byte in self.0 {
            write!(f, "{byte:02x}")?;
        }
        Ok(())
    }
}

/// Why a blob was refused.
#[derive(Clone, Debug, PartialEq)]
pub enum BlobError {
    /// The file could not be read or inspected (also a path that is not a regular file).
    Io {
        /// The file that was read.
        path: PathBuf,
        /// The operating system's error, or which kind of non-regular file it is.
        message: String,
    },
    /// The blob is over [`MAX_BLOB_BYTES`].
    TooLarge {
        /// Size of the blob (bytes).
        size: u64,
        /// The largest size accepted (bytes).
        limit: usize,
    },
    /// The file ends before the data its header declares.
    Truncated {
        /// Total size the header declares: 8 length bytes, the header, the data (bytes).
        expected: u64,
        /// Size of the blob as given (bytes).
        found: usize,
    },
    /// The file goes on after the data its header declares.
    TrailingBytes {
        /// Total size the header declares: 8 length bytes, the header, the data (bytes).
        expected: u64,
        /// Size of the blob as given (bytes).
        found: usize,
    },
    /// Not a safetensors file (bad header length, JSON, offsets).
    Malformed {
        /// What is wrong, in safetensors' words or ours.
        reason: String,
    },
    /// A required metadata key is absent.
    MissingMetadataKey {
        /// The missing key.
        key: &'static str,
    },
    /// The metadata has a key this format does not define.
    UnknownMetadataKey {
        /// The unknown key.
        key: String,
    },
    /// The `format` metadata is neither this library's single nor its hierarchical format.
    UnknownFormat {
        /// The `format` value found.
        found: String,
    },
    /// The `format_version` metadata is not the one this build reads.
    UnsupportedVersion {
        /// The `format_version` value found.
        found: String,
    },
    /// The `arch` metadata is neither `cnn` nor `mlp`.
    UnknownArchitecture {
        /// The `arch` value found.
        found: String,
    },
    /// A metadata value does not parse or is out of range.
    InvalidMetadata {
        /// The key whose value is refused.
        key: &'static str,
        /// The value as found.
        value: String,
        /// Why it is refused.
        reason: String,
    },
    /// A tensor the architecture needs is absent.
    MissingTensor {
        /// Name of the missing tensor (with its prefix in a hierarchical blob).
        name: String,
    },
    /// The blob has a tensor the architecture does not have.
    UnexpectedTensor {
        /// Name of the extra tensor (the first in name order).
        name: String,
    },
    /// A tensor is not F32.
    WrongDtype {
        /// Name of the tensor.
        name: String,
        /// Its dtype, as safetensors names it (e.g. `F16`).
        found: String,
    },
    /// A tensor's shape is not the one the architecture gives it.
    WrongShape {
        /// Name of the tensor.
        name: String,
        /// The shape the architecture gives it.
        expected: Vec<usize>,
        /// The shape in the blob.
        found: Vec<usize>,
    },
    /// A tensor holds a NaN or an infinity.
    NonFinite {
        /// Name of the tensor.
        name: String,
        /// Index of the first non-finite element in the flattened (row-major) tensor.
        index: usize,
        /// That element's value.
        value: f32,
    },
    /// `obs_norm.std` has a value <= 0.
    NonPositiveStd {
        /// Index of the observation feature, 0 to 10.
        feature: usize,
        /// Its standard deviation as stored.
        value: f32,
    },
    /// Every value is finite but the policy does not run: a probe forward pass gives a
    /// non-finite action (crate::probe).
    ProbeFailed(ProbeError),
    /// A sub-network of a hierarchical blob (`crate::hierarchical`) is refused.
    SubNetwork {
        /// The sub-network's prefix: `forehand` or `backhand`.
        name: &'static str,
        /// Why that sub-network was refused.
        error: Box<BlobError>,
    },
}

impl fmt::Display for BlobError {
    /// One line whatever the blob holds: the names, keys and values it supplies are shown
    /// with their control characters (a newline, a NUL) escaped.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Io { path, message } => write!(f, "cannot read {}: {message}", path.display()),
            Self::TooLarge { size, limit } => {
                write!(f, "blob is {size} bytes, the limit is {limit}")
            }
            Self::Truncated { expected, found } => write!(
                f,
                "blob is truncated: {found} bytes, its header declares {expected}"
            ),
            Self::TrailingBytes { expected, found } => write!(
                f,
                "blob has trailing bytes: {found} bytes, its header declares {expected}"
            ),
            Self::Malformed { reason } => {
                write!(f, "not a safetensors blob: {}", reason.escape_debug())
            }
            Self::MissingMetadataKey { key } => {
                write!(f, "metadata key `{}` is missing", key.escape_debug())
            }
            Self::UnknownMetadataKey { key } => {
                write!(f, "unknown metadata key `{}`", key.escape_debug())
            }
            Self::UnknownFormat { found } => write!(
                f,
                "metadata format is `{}`, expected `{FORMAT_NAME}` or `{}`",
                found.escape_debug(),
                crate::hierarchical::FORMAT_NAME
            ),
            Self::UnsupportedVersion { found } => write!(
                f,
                "format version `{}` is not supported (this build reads {FORMAT_VERSION})",
                found.escape_debug()
            ),
            Self::UnknownArchitecture { found } => write!(
                f,
                "unknown architecture `{}`, expected cnn or mlp",
                found.escape_debug()
            ),
            Self::InvalidMetadata { key, value, reason } => write!(
                f,
                "metadata `{}` = `{}`: {}",
                key.escape_debug(),
                value.escape_debug(),
                reason.escape_debug()
            ),
            Self::MissingTensor { name } => {
                write!(f, "tensor `{}` is missing", name.escape_debug())
            }
            Self::UnexpectedTensor { name } => write!(
                f,
                "tensor `{}` does not belong to this architecture",
                name.escape_debug()
            ),
            Self::WrongDtype { name, found } => write!(
                f,
                "tensor `{}` has dtype {}, expected F32",
                name.escape_debug(),
                found.escape_debug()
            ),
            Self::WrongShape {
                name,
                expected,
                found,
            } => write!(
                f,
                "tensor `{}` has shape {found:?}, expected {expected:?}",
                name.escape_debug()
            ),
            Self::NonFinite { name, index, value } => write!(
                f,
                "tensor `{}` element {index} is {value}",
                name.escape_debug()
            ),
            Self::NonPositiveStd { feature, value } => {
                write!(
                    f,
                    "`{NORMALIZER_STD}` element {feature} is {value}, expected > 0"
                )
            }
            Self::ProbeFailed(error) => write!(f, "{error}"),
            Self::SubNetwork { name, error } => write!(f, "sub-network `{name}`: {error}"),
        }
    }
}

impl std::error::Error for BlobError {}

/// Why a blob could not be written.
#[derive(Clone, Debug, PartialEq)]
pub enum SaveError {
    /// The file or its temporary sibling could not be written or renamed.
    Io {
        /// The path the blob was to be written to.
        path: PathBuf,
        /// The operating system's error.
        message: String,
    },
}

impl fmt::Display for SaveError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Io { path, message } => write!(f, "cannot write {}: {message}", path.display()),
        }
    }
}

impl std::error::Error for SaveError {}

/// Tells a truncated file from one with trailing bytes, which safetensors
/// reports alike, by reading the largest data offset its header declares.
fn size_mismatch(bytes: &[u8]) -> BlobError {
    let declared = || -> Option<u64> {
        let header_len = u64::from_le_bytes(bytes.get(..8)?.try_into().ok()?);
        let header_end = usize::try_from(header_len).ok()?.checked_add(8)?;
        let header = bytes.get(8..header_end)?;
        let header: HashMap<String, serde_json::Value> = serde_json::from_slice(header).ok()?;
        let data_end = header
            .iter()
            .filter(|(name, _)| name.as_str() != "__metadata__")
            .filter_map(|(_, info)| info.get("data_offsets")?.get(1)?.as_u64())
            .max()
            .unwrap_or(0);
        header_len.checked_add(8)?.checked_add(data_end)
    };
    match declared() {
        Some(expected) if expected > bytes.len() as u64 => BlobError::Truncated {
            expected,
            found: bytes.len(),
        },
        Some(expected) => BlobError::TrailingBytes {
            expected,
            found: bytes.len(),
        },
        None => BlobError::Malformed {
            reason: "header does not cover the file".into(),
        },
    }
}

fn map_safetensors_error(error: SafeTensorError, bytes: &[u8]) -> BlobError {
    match error {
        SafeTensorError::MetadataIncompleteBuffer => size_mismatch(bytes),
        SafeTensorError::HeaderTooSmall => BlobError::Truncated {
            expected: 8,
            found: bytes.len(),
        },
        SafeTensorError::InvalidHeaderLength => {
            let declared = u64::from_le_bytes(bytes[..8].try_into().unwrap_or([0; 8]));
            BlobError::Truncated {
                expected: declared.saturating_add(8),
                found: bytes.len(),
            }
        }
        other => BlobError::Malformed {
            reason: other.to_string(),
        },
    }
}

fn invalid(key: &'static str, value: &str, reason: impl fmt::Display) -> BlobError {
    BlobError::InvalidMetadata {
        key,
        value: value.to_string(),
        reason: reason.to_string(),
    }
}

fn parse_list<T: std::str::FromStr>(key: &'static str, value: &str) -> Result<Vec<T>, BlobError> {
    value
        .split(',')
        .map(|item| {
            item.trim()
                .parse()
                .map_err(|_| invalid(key, value, format!("`{item}` is not a valid entry")))
        })
        .collect()
}

fn parse_gating(value: &str) -> Result<Vec<bool>, BlobError> {
    value
        .split(',')
        .map(|item| match item.trim() {
            "1" => Ok(true),
            "0" => Ok(false),
            other => Err(invalid(
                KEY_GATING,
                value,
                format!("`{other}` is not 0 or 1"),
            )),
        })
        .collect()
}

fn parse_architecture(metadata: &HashMap<String, String>) -> Result<Architecture, BlobError> {
    let required = |key: &'static str| {
        metadata
            .get(key)
            .ok_or(BlobError::MissingMetadataKey { key })
    };
    let kind = required(KEY_ARCH)?;
    let channels_text = required(KEY_CHANNELS)?;
    let channels: Vec<usize> = parse_list(KEY_CHANNELS, channels_text)?;
    match kind.as_str() {
        "cnn" => {
            let gating = parse_gating(required(KEY_GATING)?)?;
            CnnSpec::new(&channels, &gating)
                .map(Architecture::Cnn)
                .map_err(|e| invalid(KEY_CHANNELS, channels_text, e))
        }
        "mlp" => {
            if let Some(gating) = metadata.get(KEY_GATING) {
                return Err(invalid(KEY_GATING, gating, "an MLP has no gating"));
            }
            MlpSpec::new(&channels)
                .map(Architecture::Mlp)
                .map_err(|e| invalid(KEY_CHANNELS, channels_text, e))
        }
        other => Err(BlobError::UnknownArchitecture {
            found: other.to_string(),
        }),
    }
}

struct Options {
    action_filter_hz: Option<f64>,
    obs_clip: Option<f32>,
    provenance: Provenance,
}

fn parse_options(metadata: &HashMap<String, String>) -> Result<Options, BlobError> {
    let action_filter_hz = match metadata.get(KEY_FILTER) {
        None => None,
        Some(text) => {
            let hz: f64 = text
                .parse()
                .map_err(|_| invalid(KEY_FILTER, text, "not a number"))?;
            crate::filter::ActionFilter::new(hz).map_err(|e| invalid(KEY_FILTER, text, e))?;
            Some(hz)
        }
    };
    let obs_clip = match metadata.get(KEY_CLIP) {
        None => None,
        Some(text) => {
            let clip: f32 = text
                .parse()
                .map_err(|_| invalid(KEY_CLIP, text, "not a number"))?;
            if !(clip.is_finite() && clip > 0.0) {
                return Err(invalid(KEY_CLIP, text, "expected finite and > 0"));
            }
            Some(clip)
        }
    };
    let training_step = metadata
        .get(KEY_STEP)
        .map(|text| {
            text.parse::<u64>()
                .map_err(|_| invalid(KEY_STEP, text, "not an unsigned integer"))
        })
        .transpose()?;
    let parent = metadata
        .get(KEY_PARENT)
        .map(|text| {
            ContentHash::from_hex(text)
                .ok_or_else(|| invalid(KEY_PARENT, text, "not a 64-digit hex content hash"))
        })
        .transpose()?;
    Ok(Options {
        action_filter_hz,
        obs_clip,
        provenance: Provenance {
            training_step,
            parent,
        },
    })
}

/// Reads one tensor: exact dtype and shape, finite values.
fn read_tensor(
    tensors: &SafeTensors<'_>,
    name: &str,
    shape: &[usize],
    out: &mut [f32],
) -> Result<(), BlobError> {
    let view = tensors
        .tensor(name)
        .map_err(|_| BlobError::MissingTensor { name: name.into() })?;
    if view.dtype() != Dtype::F32 {
        return Err(BlobError::WrongDtype {
            name: name.into(),
            found: view.dtype().to_string(),
        });
    }
    if view.shape() != shape {
        return Err(BlobError::WrongShape {
            name: name.into(),
            expected: shape.to_vec(),
            found: view.shape().to_vec(),
        });
    }
    for (index, (value, bytes)) in out.iter_mut().zip(view.data().chunks_exact(4)).enumerate() {
        *value = f32::from_le_bytes([bytes[0], bytes[1], bytes[2], bytes[3]]);
        if !value.is_finite() {
            return Err(BlobError::NonFinite {
                name: name.into(),
                index,
                value: *value,
            });
        }
    }
    Ok(())
}

/// Checks the size and the safetensors framing; the tensors and the metadata map.
pub(crate) fn open_safetensors(
    bytes: &[u8],
) -> Result<(SafeTensors<'_>, HashMap<String, String>), BlobError> {
    if bytes.len() > MAX_BLOB_BYTES {
        return Err(BlobError::TooLarge {
            size: bytes.len() as u64,
            limit: MAX_BLOB_BYTES,
        });
    }
    let (_, header) =
        SafeTensors::read_metadata(bytes).map_err(|e| map_safetensors_error(e, bytes))?;
    let tensors = SafeTensors::deserialize(bytes).map_err(|e| map_safetensors_error(e, bytes))?;
    let metadata = header.metadata().clone().unwrap_or_default();
    Ok((tensors, metadata))
}

/// The metadata `format` of a safetensors blob (`None` without one).
pub(crate) fn format_of(metadata: &HashMap<String, String>) -> Option<&str> {
    metadata.get(KEY_FORMAT).map(String::as_str)
}

/// Checks `format` and `format_version` against the expected pair.
pub(crate) fn check_format(
    metadata: &HashMap<String, String>,
    name: &str,
    version: &str,
) -> Result<(), BlobError> {
    let format = metadata
        .get(KEY_FORMAT)
        .ok_or(BlobError::MissingMetadataKey { key: KEY_FORMAT })?;
    if format != name {
        return Err(BlobError::UnknownFormat {
            found: format.clone(),
        });
    }
    let found = metadata
        .get(KEY_VERSION)
        .ok_or(BlobError::MissingMetadataKey { key: KEY_VERSION })?;
    if found != version {
        return Err(BlobError::UnsupportedVersion {
            found: found.clone(),
        });
    }
    Ok(())
}

/// The tensor names of a network of `architecture` (layout, then the normalizer's).
pub(crate) fn network_tensor_names(architecture: &Architecture) -> Vec<String> {
    let mut names: Vec<String> = architecture.layout().into_iter().map(|t| t.name).collect();
    names.push(NORMALIZER_MEAN.into());
    names.push(NORMALIZER_STD.into());
    names
}

/// One network from its metadata (`metadata`, keys without the prefix) and its tensors
/// (`prefix` + name), validated and probed.
pub(crate) fn parse_network(
    tensors: &SafeTensors<'_>,
    metadata: &HashMap<String, String>,
    prefix: &str,
) -> Result<PolicyParams, BlobError> {
    let architecture = parse_architecture(metadata)?;
    let options = parse_options(metadata)?;

    let layout = architecture.layout();
    let mut weights = vec![0.0; architecture.num_params()];
    for tensor in &layout {
        read_tensor(
            tensors,
            &format!("{prefix}{}", tensor.name),
            &tensor.shape,
            &mut weights[tensor.offset..tensor.offset + tensor.len()],
        )?;
    }
    let mut mean = [0.0; OBS_LEN];
    read_tensor(
        tensors,
        &format!("{prefix}{NORMALIZER_MEAN}"),
        &[OBS_LEN],
        &mut mean,
    )?;
    let mut std = [0.0; OBS_LEN];
    read_tensor(
        tensors,
        &format!("{prefix}{NORMALIZER_STD}"),
        &[OBS_LEN],
        &mut std,
    )?;

    let normalizer = Normalizer::new(mean, std, options.obs_clip).map_err(|e| match e {
        NormalizerError::InvalidStd { feature, value } => {
            BlobError::NonPositiveStd { feature, value }
        }
        other => BlobError::Malformed {
            reason: other.to_string(),
        },
    })?;
    let mut params =
        PolicyParams::new(architecture, weights, normalizer).map_err(|e| BlobError::Malformed {
            reason: e.to_string(),
        })?;
    params
        .set_action_filter_hz(options.action_filter_hz)
        .map_err(|e| BlobError::Malformed {
            reason: e.to_string(),
        })?;
    params.set_provenance(options.provenance);
    probe(&params).map_err(BlobError::ProbeFailed)?;
    Ok(params)
}

/// The first tensor (in name order) that is not among `expected`.
pub(crate) fn unexpected_tensor(
    tensors: &SafeTensors<'_>,
    expected: &[String],
) -> Result<(), BlobError> {
    let mut names = tensors.names();
    names.sort();
    match names
        .iter()
        .find(|name| !expected.iter().any(|e| e == **name))
    {
        Some(name) => Err(BlobError::UnexpectedTensor {
            name: name.to_string(),
        }),
        None => Ok(()),
    }
}

/// Parses and validates a blob held in memory (e.g. received over shared memory).
pub fn parse_blob(bytes: &[u8]) -> Result<PolicyParams, BlobError> {
    let (tensors, metadata) = open_safetensors(bytes)?;
    let mut keys: Vec<&String> = metadata.keys().collect();
    keys.sort();
    if let Some(key) = keys.iter().find(|key| !is_known_key(key)) {
        return Err(BlobError::UnknownMetadataKey {
            key: key.to_string(),
        });
    }
    check_format(&metadata, FORMAT_NAME, FORMAT_VERSION)?;
    let params = parse_network(&tensors, &metadata, "")?;
    unexpected_tensor(&tensors, &network_tensor_names(params.architecture()))?;
    Ok(params)
}

/// Reads a blob file's bytes, refusing one over MAX_BLOB_BYTES before reading it, and what
/// is not a regular file (a FIFO, a device, a directory) before opening it, so that a FIFO
/// does not block and a device is not read without end.
pub fn read_file(path: &Path) -> Result<Vec<u8>, BlobError> {
    let io_error = |e: std::io::Error| BlobError::Io {
        path: path.to_path_buf(),
        message: e.to_string(),
    };
    let not_regular = |kind: &str| BlobError::Io {
        path: path.to_path_buf(),
        message: format!("not a regular file ({kind})"),
    };
    if let Some(kind) = not_a_regular_file(&std::fs::metadata(path).map_err(io_error)?) {
        return Err(not_regular(kind));
    }
    let file = File::open(path).map_err(io_error)?;
    let metadata = file.metadata().map_err(io_error)?;
    // Replaced between the two looks: refused all the same.
    if let Some(kind) = not_a_regular_file(&metadata) {
        return Err(not_regular(kind));
    }
    let size = metadata.len();
    if size > MAX_BLOB_BYTES as u64 {
        return Err(BlobError::TooLarge {
            size,
            limit: MAX_BLOB_BYTES,
        });
    }
    // The file may grow between the size check and the read: read one byte
    // past the limit so parse_blob still refuses it.
    let mut bytes = Vec::with_capacity(size as usize);
    file.take(MAX_BLOB_BYTES as u64 + 1)
        .read_to_end(&mut bytes)
        .map_err(io_error)?;
    Ok(bytes)
}

/// Reads and parses a blob file ([`read_file`], then [`parse_blob`]).
pub fn load(path: impl AsRef<Path>) -> Result<PolicyParams, BlobError> {
    parse_blob(&read_file(path.as_ref())?)
}

/// What a file that is not a regular file is (None for a regular file).
fn not_a_regular_file(metadata: &std::fs::Metadata) -> Option<&'static str> {
    use std::os::unix::fs::FileTypeExt;
    let kind = metadata.file_type();
    if kind.is_file() {
        None
    } else if kind.is_fifo() {
        Some("a FIFO")
    } else if kind.is_char_device() {
        Some("a character device")
    } else if kind.is_block_device() {
        Some("a block device")
    } else if kind.is_socket() {
        Some("a socket")
    } else if kind.is_dir() {
        Some("a directory")
    } else {
        Some("an unknown kind of file")
    }
}

fn f32_bytes(values: &[f32]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

impl PolicyParams {
    /// Every tensor of the blob in canonical order: (name, shape, values).
    pub(crate) fn tensors(&self) -> Vec<(String, Vec<usize>, &[f32])> {
        let mut tensors: Vec<(String, Vec<usize>, &[f32])> = self
            .architecture()
            .layout()
            .into_iter()
            .map(|t| {
                let values = &self.flat()[t.offset..t.offset + t.len()];
                (t.name, t.shape, values)
            })
            .collect();
        tensors.push((
            NORMALIZER_MEAN.into(),
            vec![OBS_LEN],
            self.normalizer().mean(),
        ));
        tensors.push((
            NORMALIZER_STD.into(),
            vec![OBS_LEN],
            self.normalizer().std(),
        ));
        tensors
    }

    /// SHA-256 over the tensors in canonical order (see [`ContentHash`]); metadata is left out.
    pub fn content_hash(&self) -> ContentHash {
        let mut hasher = Sha256::new();
        for (name, shape, values) in self.tensors() {
            hasher.update((name.len() as u64).to_le_bytes());
            hasher.update(name.as_bytes());
            hasher.update((shape.len() as u64).to_le_bytes());
            for dim in shape {
                hasher.update((dim as u64).to_le_bytes());
            }
            hasher.update(((values.len() * 4) as u64).to_le_bytes());
            hasher.update(f32_bytes(values));
        }
        ContentHash(hasher.finalize().into())
    }

    /// `content_hash().as_u64()`: the blob's identifier in frames.
    pub fn hash_u64(&self) -> u64 {
        self.content_hash().as_u64()
    }

    /// The blob's metadata map as written.
    pub fn metadata(&self) -> Vec<(&'static str, String)> {
        let mut metadata = vec![
            (KEY_FORMAT, FORMAT_NAME.to_string()),
            (KEY_VERSION, FORMAT_VERSION.to_string()),
        ];
        metadata.extend(self.network_metadata());
        metadata
    }

    /// The metadata of the network alone (no `format`, `format_version`).
    pub(crate) fn network_metadata(&self) -> Vec<(&'static str, String)> {
        let mut metadata = vec![(KEY_ARCH, self.architecture().kind().to_string())];
        match self.architecture() {
            Architecture::Cnn(spec) => {
                metadata.push((KEY_CHANNELS, join(&spec.channels())));
                metadata.push((KEY_GATING, join(&spec.gated().map(u8::from))));
            }
            Architecture::Mlp(spec) => metadata.push((KEY_CHANNELS, join(spec.hidden()))),
        }
        if let Some(hz) = self.action_filter_hz() {
            metadata.push((KEY_FILTER, hz.to_string()));
        }
        if let Some(clip) = self.normalizer().clip() {
            metadata.push((KEY_CLIP, clip.to_string()));
        }
        if let Some(step) = self.provenance().training_step {
            metadata.push((KEY_STEP, step.to_string()));
        }
        if let Some(parent) = self.provenance().parent {
            metadata.push((KEY_PARENT, parent.to_string()));
        }
        metadata
    }

    /// The blob as safetensors bytes, deterministic: the same parameters
    /// always give the same bytes (metadata keys sorted, tensors in canonical
    /// order). Written here rather than by `safetensors::serialize`, whose
    /// metadata HashMap would order the header differently on every run.
    pub fn to_bytes(&self) -> Vec<u8> {
        let metadata = self
            .metadata()
            .into_iter()
            .map(|(key, value)| (key.to_string(), value))
            .collect();
        safetensors_bytes(metadata, &self.tensors())
    }

    /// Writes the blob next to `path` then renames it into place, so a reader
    /// never sees a half-written file.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<(), SaveError> {
        write_atomically(path.as_ref(), &self.to_bytes())
    }
}

/// Safetensors bytes, deterministic: the metadata keys sorted, the tensors in the given
/// order. Written here rather than by `safetensors::serialize`, whose metadata HashMap
/// would order the header differently on every run.
pub(crate) fn safetensors_bytes(
    mut metadata: Vec<(String, String)>,
    tensors: &[(String, Vec<usize>, &[f32])],
) -> Vec<u8> {
    let json = |text: &str| serde_json::Value::String(text.to_string()).to_string();
    metadata.sort();
    let entries: Vec<String> = metadata
        .iter()
        .map(|(key, value)| format!("{}:{}", json(key), json(value)))
        .collect();
    let mut header = format!("{{\"__metadata__\":{{{}}}", entries.join(","));
    let mut offset = 0;
    for (name, shape, values) in tensors {
        let end = offset + values.len() * 4;
        header.push_str(&format!(
            ",{}:{{\"dtype\":\"F32\",\"shape\":[{}],\"data_offsets\":[{offset},{end}]}}",
            json(name),
            join(shape)
        ));
        offset = end;
    }
    header.push('}');
    // safetensors pads the header with spaces so the data starts 8-byte aligned.
    while header.len() % 8 != 0 {
        header.push(' ');
    }
    let mut bytes = Vec::with_capacity(8 + header.len() + offset);
    bytes.extend_from_slice(&(header.len() as u64).to_le_bytes());
    bytes.extend_from_slice(header.as_bytes());
    for (_, _, values) in tensors {
        bytes.extend(f32_bytes(values));
    }
    bytes
}

/// Writes `bytes` next to `path` then renames the file into place, so a reader never sees
/// a half-written file.
pub(crate) fn write_atomically(path: &Path, bytes: &[u8]) -> Result<(), SaveError> {
    let io_error = |e: std::io::Error| SaveError::Io {
        path: path.to_path_buf(),
        message: e.to_string(),
    };
    let file_name = path.file_name().ok_or_else(|| SaveError::Io {
        path: path.to_path_buf(),
        message: "not a file path".into(),
    })?;
    let mut temporary_name = std::ffi::OsString::from(".");
    temporary_name.push(file_name);
    temporary_name.push(format!(".{}.tmp", std::process::id()));
    let temporary = path.with_file_name(temporary_name);
    std::fs::write(&temporary, bytes).map_err(io_error)?;
    std::fs::rename(&temporary, path).map_err(|e| {
        let _ = std::fs::remove_file(&temporary);
        io_error(e)
    })
}
