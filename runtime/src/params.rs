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
