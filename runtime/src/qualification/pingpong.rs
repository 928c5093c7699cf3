//! The transport floor: one frame bounced between two pinned processes through iceoryx2 with
//! busy polling on both sides, the same frame types and service settings as the control loop.

use std::fmt;

use hdrhistogram::Histogram;
use iceoryx2::node::Node;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use shm_schemas::frames::{CommandFrame, InstanceName, ObservationFrame};

use crate::accounting::latency::new_histogram;
use crate::plumbing::clock::monotonic_ns;
use crate::plumbing::ipc::{
    self, Ipc, IpcError, PortFailure, Role, TransportError, TransportFailure,
};
use crate::plumbing::shutdown;

/// Why the ping-pong failed.
#[derive(Debug)]
pub enum PingPongError {
    /// iceoryx2 set-up failed.
    Ipc(IpcError),
    /// The echo process did not connect.
    NoEcho,
    /// A port could not be created.
    Port {
        /// Which port ("ping subscriber", ...).
        port: &'static str,
        /// iceoryx2's error.
        source: PortFailure,
    },
    /// Sending or receiving failed.
    Transport(TransportError),
    /// The echo process stopped answering.
    NoPong {
        /// The ping it did not answer within 1 s.
        sequence: u64,
    },
}

impl fmt::Display for PingPongError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Ipc(e) => e.fmt(f),
            Self::NoEcho => write!(f, "the echo process did not connect within 10 s"),
            Self::Port { port, source } => write!(
                f,
                "shared-memory transport failed: {port}: {:?}",
                source.error()
            ),
            Self::Transport(e) => write!(f, "shared-memory transport failed: {e}"),
            Self::NoPong { sequence } => write!(
                f,
                "shared-memory transport failed: no pong for ping {sequence} within 1 s"
            ),
        }
    }
}

impl std::error::Error for PingPongError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            Self::Ipc(e) => Some(e),
            Self::NoEcho | Self::NoPong { .. } => None,
            Self::Port { source, .. } => Some(source.error()),
            Self::Transport(e) => Some(e),
        }
    }
}

impl From<IpcError> for PingPongError {
    fn from(e: IpcError) -> Self {
        Self::Ipc(e)
    }
}

fn transport(operation: &'static str, e: impl Into<TransportFailure>) -> PingPongError {
    PingPongError::Transport(TransportError::new(operation, e))
}

fn port(port: &'static str, e: impl Into<PortFailure>) -> PingPongError {
    PingPongError::Port {
        port,
        source: e.into(),
    }
}

// The ping-pong runs on the instance's observation/command services, with the same settings
// as the loop, so the floor measures exactly the loop's transport.
struct Ports {
    _node: Node<Ipc>,
    observation_service: ipc::ObservationService,
    command_service: ipc::CommandService,
}

fn open(instance: &InstanceName) -> Result<Ports, PingPongError> {
    let node = ipc::create_node(Role::PingPong, instance)?;
    let observation_service = ipc::observation_service(&node, instance)?;
    let command_service = ipc::command_service(&node, instance)?;
    Ok(Ports {
        _node: node,
        observation_service,
        command_service,
    })
}

/// The echo side: answers every observation with a command carrying its sequence, until the
/// pinger's shutdown frame or a stop signal.
pub fn run_echo(instance: &InstanceName) -> Result<u64, PingPongError> {
    let ports = open(instance)?;
    let pings: Subscriber<Ipc, ObservationFrame, ()> = ports
        .observation_service
        .subscriber_builder()
        .create()
        .map_err(|e| port("ping subscriber", e))?;
    let pongs: Publisher<Ipc, CommandFrame, ()> = ports
        .command_service
        .publisher_builder()
        .create()
        .map_err(|e| port("pong publisher", e))?;
    let mut echoed = 0;
    while !shutdown::requested() {
        let Some(ping) = pings.receive().map_err(|e| transport("receive ping", e))? else {
            core::hint::spin_loop();
            continue;
        };
        let frame = *ping.payload();
        drop(ping);
        if frame.flags & shm_schemas::frames::observation_flags::SHUTDOWN != 0 {
            break;
        }
        let mut pong = CommandFrame::safe(frame.sequence, 0, 0);
        pong.receive_ns = monotonic_ns();
        pong.send_ns = pong.receive_ns;
        pongs
            .send_copy(pong)
            .map_err(|e| transport("send pong", e))?;
        echoed += 1;
    }
    Ok(echoed)
}

/// The pinger side: `rounds` round trips after `warmup` unrecorded ones; returns the
/// round-trip histogram (ns).
pub fn run_pinger(
    instance: &InstanceName,
    warmup: u64,
    rounds: u64,
) -> Result<Histogram<u64>, PingPongError> {
    let ports = open(instance)?;
    let pings: Publisher<Ipc, ObservationFrame, ()> = ports
        .observation_service
        .publisher_builder()
        .create()
        .map_err(|e| port("ping publisher", e))?;
    let pongs: Subscriber<Ipc, CommandFrame, ()> = ports
        .command_service
        .subscriber_builder()
        .create()
        .map_err(|e| port("pong subscriber", e))?;
    let connected_by = monotonic_ns() + 10_000_000_000;
    while ports
        .command_service
        .dynamic_config()
        .number_of_publishers()
        == 0
        || ports
            .observation_service
            .dynamic_config()
            .number_of_subscribers()
            == 0
    {
        if monotonic_ns() > connected_by {
            return Err(PingPongError::NoEcho);
        }
        std::thread::sleep(std::time::Duration::from_millis(1));
    }
    let mut histogram = new_histogram();
    for sequence in 0..warmup + rounds {
        let start = monotonic_ns();
        let frame = ObservationFrame {
            sequence,
            send_ns: start,
            ..ObservationFrame::ZERO
        };
        pings
            .send_copy(frame)
            .map_err(|e| transport("send ping", e))?;
        loop {
            match pongs.receive().map_err(|e| transport("receive pong", e))? {
                Some(pong) if pong.payload().answers_sequence == sequence => break,
                Some(_) => {}
                None => {
                    if monotonic_ns() - start > 1_000_000_000 {
                        return Err(PingPongError::NoPong { sequence });
                    }
                    core::hint::spin_loop();
                }
            }
        }
        if sequence >= warmup {
            histogram.saturating_record(monotonic_ns() - start);
        }
    }
    let shutdown_frame = ObservationFrame {
        flags: shm_schemas::frames::observation_flags::SHUTDOWN,
        ..ObservationFrame::ZERO
    };
    pings
        .send_copy(shutdown_frame)
        .map_err(|e| transport("send shutdown", e))?;
    Ok(histogram)
}
