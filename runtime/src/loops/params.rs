//! Sending a parameter blob to a running policy process (`trainer publish`, `rally publish`).

use std::fmt;
use std::time::Duration;

use iceoryx2::prelude::*;
use shm_schemas::frames::{Channel, InstanceName, MAX_PARAM_BLOB_BYTES, ParamVerdict};

use crate::plumbing::clock::monotonic_ns;
use crate::plumbing::ipc::{self, IpcError, Role, TransportError};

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
    Transport(TransportError),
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

impl std::error::Error for PublishError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            Self::Ipc(e) => Some(e),
            Self::Transport(e) => Some(e),
            Self::TooLarge { .. } | Self::NoPolicy { .. } | Self::NoAnswer { .. } => None,
        }
    }
}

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
    publish_params_on(instance, Channel::Params, blob, timeout)
}

/// Whether a hot-standby policy process (`policy-process serve --standby`) serves `instance`.
pub fn standby_serves(instance: &InstanceName) -> Result<bool, PublishError> {
    let node = ipc::create_node(Role::ParamPublisher, instance)?;
    let service = ipc::params_service(&node, instance, Channel::StandbyParams)?;
    Ok(service.dynamic_config().number_of_servers() > 0)
}

/// [`publish_params`] on the parameter service of `channel`: [`Channel::Params`] (the
/// policy) or [`Channel::StandbyParams`] (its hot standby).
pub fn publish_params_on(
    instance: &InstanceName,
    channel: Channel,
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
    let service = ipc::params_service(&node, instance, channel)?;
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
        .map_err(|e| ipc::port_error(instance, channel, e))?;
    let request = client
        .loan_slice_uninit(blob.len())
        .map_err(|e| PublishError::Transport(TransportError::new("loan request", e)))?;
    let pending = request
        .write_from_slice(blob)
        .send()
        .map_err(|e| PublishError::Transport(TransportError::new("send request", e)))?;
    loop {
        match pending.receive() {
            Ok(Some(response)) => return Ok(*response.payload()),
            Ok(None) => {}
            Err(e) => {
                return Err(PublishError::Transport(TransportError::new(
                    "receive answer",
                    e,
                )));
            }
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
    Rejected(Box<ParamVerdict>),
    /// The policy process took the blob but its hot standby refused it (they validate alike,
    /// so this means the two run different builds): the standby keeps its old parameters.
    StandbyRejected {
        /// The policy's verdict.
        policy: Box<ParamVerdict>,
        /// The standby's.
        standby: Box<ParamVerdict>,
    },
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
                | Self::StandbyRejected { .. }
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
            Self::StandbyRejected { policy, standby } => write!(
                f,
                "the policy process activated {:016x}, but its hot standby rejected the blob: {} (parameters {:016x} remain active there)",
                policy.active_hash,
                standby.reason(),
                standby.active_hash
            ),
            Self::Publish(e) => e.fmt(f),
        }
    }
}

impl std::error::Error for PublishFileError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            Self::Unreadable { error, .. } => Some(error),
            Self::Publish(e) => Some(e),
            Self::Rejected(_) | Self::StandbyRejected { .. } => None,
        }
    }
}

/// Reads the parameter blob file at `path`, of at most `limit` bytes. What is not a regular
/// file (a FIFO, a device such as /dev/zero, a directory) is refused before it is read, and
/// never blocks: the type is checked before the file is opened, and the file is opened with
/// `O_NONBLOCK` and checked again, so a FIFO swapped in between does not block either. A
/// larger file is refused by its size, and at most `limit + 1` bytes are ever read (a file
/// that grows while it is read is refused too). The errors say what is wrong in their
/// message (`cannot read PATH: ...` once shown with the path).
pub fn read_blob_file(path: &std::path::Path, limit: usize) -> std::io::Result<Vec<u8>> {
    use std::io::Read;
    use std::os::unix::fs::OpenOptionsExt;
    check_regular(&std::fs::metadata(path)?, limit)?;
    let file = std::fs::OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NONBLOCK)
        .open(path)?;
    let size = check_regular(&file.metadata()?, limit)?;
    let mut bytes = Vec::with_capacity(size as usize);
    file.take(limit as u64 + 1).read_to_end(&mut bytes)?;
    if bytes.len() > limit {
        return Err(too_large(bytes.len() as u64, limit));
    }
    Ok(bytes)
}

/// The size of a regular file of at most `limit` bytes, or why the file is refused.
fn check_regular(metadata: &std::fs::Metadata, limit: usize) -> std::io::Result<u64> {
    use std::os::unix::fs::FileTypeExt;
    let kind = metadata.file_type();
    if !kind.is_file() {
        let what = if kind.is_fifo() {
            "a FIFO"
        } else if kind.is_char_device() {
            "a character device"
        } else if kind.is_block_device() {
            "a block device"
        } else if kind.is_socket() {
            "a socket"
        } else if kind.is_dir() {
            "a directory"
        } else {
            "an unknown kind of file"
        };
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            format!("not a regular file ({what})"),
        ));
    }
    if metadata.len() > limit as u64 {
        return Err(too_large(metadata.len(), limit));
    }
    Ok(metadata.len())
}

fn too_large(size: u64, limit: usize) -> std::io::Error {
    std::io::Error::new(
        std::io::ErrorKind::FileTooLarge,
        format!("the file is {size} bytes, a parameter blob is at most {limit}"),
    )
}

/// The verdicts on one published blob: the policy's, and its hot standby's if one serves
/// the instance.
#[derive(Debug, Clone, Copy)]
pub struct Published {
    /// The policy process's verdict.
    pub policy: ParamVerdict,
    /// The hot standby's verdict, when one serves the instance and the policy accepted the blob.
    pub standby: Option<ParamVerdict>,
}

/// Reads the blob at `path`, sends it to the policy process of `instance` and, once that
/// accepted it, to the instance's hot standby if one serves it; returns the verdicts of an
/// accepted blob. A blob the policy refuses goes no further ([`PublishFileError::Rejected`]),
/// so both keep the same parameters. This is `rally publish` and `trainer publish`.
pub fn publish_file(
    instance: &InstanceName,
    path: &std::path::Path,
    timeout: Duration,
) -> Result<Published, PublishFileError> {
    let blob = read_blob_file(path, MAX_PARAM_BLOB_BYTES).map_err(|error| {
        PublishFileError::Unreadable {
            path: path.to_path_buf(),
            error,
        }
    })?;
    let policy = publish_params(instance, &blob, timeout).map_err(PublishFileError::Publish)?;
    if !policy.is_accepted() {
        return Err(PublishFileError::Rejected(Box::new(policy)));
    }
    if !standby_serves(instance).map_err(PublishFileError::Publish)? {
        return Ok(Published {
            policy,
            standby: None,
        });
    }
    let standby = publish_params_on(instance, Channel::StandbyParams, &blob, timeout)
        .map_err(PublishFileError::Publish)?;
    if standby.is_accepted() {
        Ok(Published {
            policy,
            standby: Some(standby),
        })
    } else {
        Err(PublishFileError::StandbyRejected {
            policy: Box::new(policy),
            standby: Box::new(standby),
        })
    }
}

/// What a command prints for an accepted blob (a second line for the hot standby).
pub fn describe_accepted(published: &Published) -> String {
    let line = |who: &str, verdict: &ParamVerdict| {
        format!(
            "accepted{who}: parameters {:016x} active (swap {} ns on the control thread, {} us from arrival)",
            verdict.active_hash,
            verdict.swap_ns,
            crate::accounting::latency::micros(verdict.request_to_swap_ns)
        )
    };
    match &published.standby {
        None => line("", &published.policy),
        Some(standby) => format!(
            "{}\n{}",
            line("", &published.policy),
            line(" by the hot standby", standby)
        ),
    }
}
