//! Sending a parameter blob to a running policy process (`trainer publish`, `rally publish`).

use std::fmt;
use std::time::Duration;

use iceoryx2::prelude::*;
use shm_schemas::frames::{Channel, InstanceName, MAX_PARAM_BLOB_BYTES, ParamVerdict};

use crate::clock::monotonic_ns;
use crate::ipc::{self, IpcError, Role};

/// Why a blob could not be delivered (a delivered but rejected blob is not an error: it is a
/// [`ParamVerdict`] with the policy's reason).
#[derive(Debug)]
pub enum PublishError {
    /// The blob is larger than the parameter service's capacity.
    TooLarge {
        /// Its size.
        len: usize,
    },
    /// iceoryx2 set-up failed.
    Ipc(IpcError),
    /// No policy process serves the instance.
    NoPolicy {
        /// The instance.
        instance: String,
        /// How long we waited, seconds.
        waited_s: f64,
    },
    /// The policy did not answer in time.
    NoAnswer {
        /// How long we waited, seconds.
        waited_s: f64,
    },
    /// Sending or receiving failed.
    Transport(String),
}

impl fmt::Display for PublishError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::TooLarge { len } => write!(
                f,
                "the blob is {len} bytes, the parameter service takes at most {MAX_PARAM_BLOB_BYTES}"
            ),
            Self::Ipc(e) => e.fmt(f),
            Self::NoPolicy { instance, waited_s } => write!(
                f,
                "no policy process serves instance {instance:?} (waited {waited_s:.1} s)"
            ),
            Self::NoAnswer { waited_s } => {
                write!(
                    f,
                    "the policy process did not answer within {waited_s:.1} s"
                )
            }
            Self::Transport(e) => write!(f, "shared-memory transport failed: {e}"),
        }
    }
}

impl std::error::Error for PublishError {}

impl From<IpcError> for PublishError {
    fn from(e: IpcError) -> Self {
        Self::Ipc(e)
    }
}

/// Sends `blob` to the policy process of `instance` and returns its verdict. Waits up to
/// `timeout` for a policy process to appear and for its answer.
pub fn publish_params(
    instance: &InstanceName,
    blob: &[u8],
    timeout: Duration,
) -> Result<ParamVerdict, PublishError> {
    if blob.len() > MAX_PARAM_BLOB_BYTES {
        return Err(PublishError::TooLarge { len: blob.len() });
    }
    let started = monotonic_ns();
    let timeout_ns = timeout.as_nanos() as u64;
    let waited = || monotonic_ns().saturating_sub(started) as f64 / 1e9;
    let node = ipc::create_node(Role::ParamPublisher, instance)?;
    let service = ipc::params_service(&node, instance)?;
    while service.dynamic_config().number_of_servers() == 0 {
        if monotonic_ns().saturating_sub(started) > timeout_ns {
            return Err(PublishError::NoPolicy {
                instance: instance.to_string(),
                waited_s: waited(),
            });
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let client = service
        .client_builder()
        .initial_max_slice_len(MAX_PARAM_BLOB_BYTES)
        .create()
        .map_err(|e| ipc::port_error(instance, Channel::Params, "client", e))?;
    let request = client
        .loan_slice_uninit(blob.len())
        .map_err(|e| PublishError::Transport(format!("loan request: {e:?}")))?;
    let pending = request
        .write_from_slice(blob)
        .send()
        .map_err(|e| PublishError::Transport(format!("send request: {e:?}")))?;
    loop {
        match pending.receive() {
            Ok(Some(response)) => return Ok(*response.payload()),
            Ok(None) => {}
            Err(e) => return Err(PublishError::Transport(format!("receive answer: {e:?}"))),
        }
        if monotonic_ns().saturating_sub(started) > timeout_ns {
            return Err(PublishError::NoAnswer { waited_s: waited() });
        }
        std::thread::sleep(Duration::from_micros(200));
    }
}

/// Why [`publish_file`] did not get a blob accepted.
#[derive(Debug)]
pub enum PublishFileError {
    /// The blob file could not be read.
    Unreadable {
        /// The file.
        path: std::path::PathBuf,
        /// What reading it said.
        error: std::io::Error,
    },
    /// The blob was delivered and the policy process refused it; its old parameters stay.
    Rejected(ParamVerdict),
    /// The blob could not be delivered.
    Publish(PublishError),
}

impl PublishFileError {
    /// Whether the fault is in what the caller gave (the file, the blob) rather than in the
    /// running system: command lines exit with 2 for those.
    pub fn is_bad_input(&self) -> bool {
        matches!(
            self,
            Self::Unreadable { .. }
                | Self::Rejected(_)
                | Self::Publish(PublishError::TooLarge { .. })
        )
    }
}

impl fmt::Display for PublishFileError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Unreadable { path, error } => {
                write!(f, "cannot read {}: {error}", path.display())
            }
            Self::Rejected(verdict) => write!(
                f,
                "rejected: {} (parameters {:016x} remain active)",
                verdict.reason(),
                verdict.active_hash
            ),
            Self::Publish(e) => e.fmt(f),
        }
    }
}

impl std::error::Error for PublishFileError {}

/// Reads the blob at `path`, sends it to the policy process of `instance` and returns the
/// verdict of an accepted blob; a refused blob is [`PublishFileError::Rejected`]. This is
/// `rally publish` and `trainer publish`.
pub fn publish_file(
    instance: &InstanceName,
    path: &std::path::Path,
    timeout: Duration,
) -> Result<ParamVerdict, PublishFileError> {
    let blob = std::fs::read(path).map_err(|error| PublishFileError::Unreadable {
        path: path.to_path_buf(),
        error,
    })?;
    let verdict = publish_params(instance, &blob, timeout).map_err(PublishFileError::Publish)?;
    if verdict.is_accepted() {
        Ok(verdict)
    } else {
        Err(PublishFileError::Rejected(verdict))
    }
}

/// The line a command prints for an accepted blob.
pub fn describe_accepted(verdict: &ParamVerdict) -> String {
    format!(
        "accepted: parameters {:016x} active (swap {} ns on the control thread, {} us from arrival)",
        verdict.active_hash,
        verdict.swap_ns,
        crate::latency::micros(verdict.request_to_swap_ns)
    )
}
