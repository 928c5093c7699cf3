//! `rally replay`'s frame source: feeds a recording's observations, one at a time in
//! lockstep, to a policy process over the same iceoryx2 services the simulator uses, and
//! compares every command with the recorded one bit for bit. It knows frames only: the
//! policy is the real `policy-process serve`, started by the launcher.
//!
//! Which observations: those the policy answered in the recorded run (its commands, late or
//! not, the standby's left out). A policy takes the newest observation and never sees one it
//! skipped, so feeding the answered ones in order gives it the history it had.

use std::collections::{BTreeMap, HashMap};
use std::time::Duration;

use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use shm_schemas::frames::{
    CommandFrame, FRAME_JOINT_COUNT, InstanceName, ObservationFrame, command_flags,
    observation_flags,
};

use crate::loops::params::publish_params;
use crate::plumbing::clock::monotonic_ns;
use crate::plumbing::ipc::{self, IpcError, TransportError};
use crate::record::reader::Recording;

/// One step of a replay: the observation to send and the command recorded for it.
#[derive(Debug, Clone, Copy)]
pub struct ReplayStep {
    /// The recorded observation.
    pub observation: ObservationFrame,
    /// The policy's recorded answer to it.
    pub recorded: CommandFrame,
}

/// The steps of replaying `recording`: every recorded policy command (not the standby's)
/// with its observation, in the order the simulator read them. Err names what is missing.
pub fn replay_steps(recording: &Recording) -> Result<Vec<ReplayStep>, ReplayStepsError> {
    let observations: HashMap<u64, &ObservationFrame> = recording
        .observations
        .iter()
        .map(|frame| (frame.sequence, frame))
        .collect();
    let mut steps = Vec::new();
    let mut last = None;
    for command in &recording.commands {
        if command.flags & (command_flags::STANDBY | command_flags::REHEARSAL) != 0 {
            continue;
        }
        // A policy answers each observation once and in order.
        if last.is_some_and(|last| command.answers_sequence <= last) {
            continue;
        }
        last = Some(command.answers_sequence);
        let observation = observations.get(&command.answers_sequence).ok_or(
            ReplayStepsError::MissingObservation {
                tick: command.answers_sequence,
                dropped: recording.dropped(),
            },
        )?;
        steps.push(ReplayStep {
            observation: **observation,
            recorded: *command,
        });
    }
    if steps.is_empty() {
        return Err(ReplayStepsError::NoPolicyCommand);
    }
    Ok(steps)
}

/// Why a recording cannot be replayed ([`replay_steps`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReplayStepsError {
    /// A recorded policy command's observation is not in the recording.
    MissingObservation {
        /// The command's tick.
        tick: u64,
        /// How many records the recorder dropped.
        dropped: u64,
    },
    /// The recording holds no policy command.
    NoPolicyCommand,
}

impl std::fmt::Display for ReplayStepsError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::MissingObservation { tick, dropped } => write!(
                f,
                "the command for tick {tick} has no recorded observation (the recorder dropped {dropped} records)"
            ),
            Self::NoPolicyCommand => write!(f, "it holds no policy command to compare"),
        }
    }
}

impl std::error::Error for ReplayStepsError {}

/// The first command that differs from the recorded one.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Divergence {
    /// Its tick (the observation's sequence).
    pub tick: u64,
    /// The first joint (contract order) whose velocity differs.
    pub joint: usize,
    /// The recorded velocity.
    pub recorded: f64,
    /// The replayed velocity.
    pub replayed: f64,
}

/// What a replay found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReplayOutcome {
    /// Commands compared.
    pub compared: u64,
    /// Commands whose velocities differ in any bit.
    pub differing: u64,
    /// The first of them.
    pub first: Option<Divergence>,
    /// The parameter hash of the first recorded command.
    pub recorded_hash: u64,
    /// The parameter hash of the first replayed command.
    pub replayed_hash: u64,
    /// The recorded swaps replayed (each blob published to the policy before the first
    /// observation its recorded answer had the blob's hash for).
    pub swaps: u64,
}

impl ReplayOutcome {
    /// Whether every command was bit-identical.
    pub fn identical(&self) -> bool {
        self.differing == 0
    }
}

/// Why a replay could not run to its end.
#[derive(Debug)]
pub enum ReplayError {
    /// iceoryx2 set-up failed.
    Ipc(IpcError),
    /// No policy process connected in time.
    PolicyNeverConnected(Duration),
    /// The policy did not answer an observation in time.
    NoAnswer {
        /// The tick.
        tick: u64,
        /// How long it waited.
        waited: Duration,
    },
    /// Sending or receiving failed.
    Transport(TransportError),
    /// Publishing a recorded swap's blob to the policy failed.
    Swap {
        /// The tick whose recorded command first has the blob's hash.
        tick: u64,
        /// The blob's hash.
        hash: u64,
        /// Why: the transport's error or the policy's refusal.
        reason: String,
    },
}

impl std::fmt::Display for ReplayError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Ipc(e) => e.fmt(f),
            Self::PolicyNeverConnected(t) => {
                write!(
                    f,
                    "no policy process connected within {} s",
                    t.as_secs_f64()
                )
            }
            Self::NoAnswer { tick, waited } => write!(
                f,
                "the policy did not answer the observation of tick {tick} within {} s",
                waited.as_secs_f64()
            ),
            Self::Transport(e) => write!(f, "shared-memory transport failed: {e}"),
            Self::Swap { tick, hash, reason } => write!(
                f,
                "the swap to parameters {hash:016x} at tick {tick} failed: {reason}"
            ),
        }
    }
}

impl std::error::Error for ReplayError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            Self::Ipc(e) => Some(e),
            Self::Transport(e) => Some(e),
            Self::PolicyNeverConnected(_) | Self::NoAnswer { .. } | Self::Swap { .. } => None,
        }
    }
}

impl From<IpcError> for ReplayError {
    fn from(e: IpcError) -> Self {
        Self::Ipc(e)
    }
}

/// The recorded swaps of `steps`: (tick, new hash) at each step whose recorded command's
/// parameter hash differs from the previous step's.
pub fn recorded_swaps(steps: &[ReplayStep]) -> Vec<(u64, u64)> {
    steps
        .windows(2)
        .filter(|pair| pair[0].recorded.param_hash != pair[1].recorded.param_hash)
        .map(|pair| (pair[1].observation.sequence, pair[1].recorded.param_hash))
        .collect()
}

/// The first recorded swap whose blob `blobs` lacks: (tick, hash).
pub fn missing_swap_blob(
    steps: &[ReplayStep],
    blobs: &BTreeMap<u64, Vec<u8>>,
) -> Option<(u64, u64)> {
    recorded_swaps(steps)
        .into_iter()
        .find(|(_, hash)| !blobs.contains_key(hash))
}

/// The first joint whose velocity differs in any bit, with both values.
pub fn first_difference(
    recorded: &[f64; FRAME_JOINT_COUNT],
    replayed: &[f64; FRAME_JOINT_COUNT],
) -> Option<(usize, f64, f64)> {
    (0..FRAME_JOINT_COUNT)
        .find(|&j| recorded[j].to_bits() != replayed[j].to_bits())
        .map(|j| (j, recorded[j], replayed[j]))
}

/// Plays `steps` to the policy process on `instance` in lockstep (each observation sent
/// once the previous one is answered), compares every answer, and sends the shutdown frame.
/// Where the recorded hash changes, the blob of the new hash (from `blobs`) is published to
/// the policy first and its verdict awaited (it comes once the policy's control thread has
/// installed it), so that the policy swaps between the same two observations it swapped
/// between in the run.
pub fn drive(
    instance: &InstanceName,
    steps: &[ReplayStep],
    blobs: &BTreeMap<u64, Vec<u8>>,
    connect_timeout: Duration,
    answer_timeout: Duration,
) -> Result<ReplayOutcome, ReplayError> {
    let ipc::SimulatorPorts {
        node: _node,
        observation_service,
        command_service,
        ready_service,
        observations,
        commands,
        observation_ready: ready,
    } = ipc::SimulatorPorts::open(instance)?;

    let give_up = monotonic_ns() + connect_timeout.as_nanos() as u64;
    while observation_service.dynamic_config().number_of_subscribers() == 0
        || command_service.dynamic_config().number_of_publishers() == 0
    {
        if monotonic_ns() > give_up {
            return Err(ReplayError::PolicyNeverConnected(connect_timeout));
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    let _ = observations.update_connections();

    let send = |frame: ObservationFrame| -> Result<(), ReplayError> {
        let sample = observations
            .loan_uninit()
            .map_err(|e| ReplayError::Transport(TransportError::new("loan observation", e)))?;
        sample
            .write_payload(frame)
            .send()
            .map_err(|e| ReplayError::Transport(TransportError::new("send observation", e)))?;
        if ready_service.dynamic_config().number_of_listeners() > 0 {
            let _ = ready.notify();
        }
        Ok(())
    };

    let mut outcome = ReplayOutcome {
        compared: 0,
        differing: 0,
        first: None,
        recorded_hash: steps.first().map_or(0, |s| s.recorded.param_hash),
        replayed_hash: 0,
        swaps: 0,
    };
    let mut active_recorded_hash = outcome.recorded_hash;
    for step in steps {
        let tick = step.observation.sequence;
        let hash = step.recorded.param_hash;
        if hash != active_recorded_hash {
            let swap_failed = |reason: String| ReplayError::Swap { tick, hash, reason };
            let blob = blobs
                .get(&hash)
                .ok_or_else(|| swap_failed("the recording holds no blob of that hash".into()))?;
            let verdict = publish_params(instance, blob, answer_timeout)
                .map_err(|e| swap_failed(e.to_string()))?;
            if !verdict.is_accepted() {
                return Err(swap_failed(format!(
                    "the policy refused it: {}",
                    verdict.reason()
                )));
            }
            active_recorded_hash = hash;
            outcome.swaps += 1;
        }
        // As a lockstep simulator sends it: no deadline, no period (the policy polls), the
        // send stamped now.
        send(ObservationFrame {
            send_ns: monotonic_ns(),
            deadline_ns: 0,
            period_us: 0,
            ..step.observation
        })?;
        let waited_from = monotonic_ns();
        let answer = loop {
            match commands.receive() {
                Ok(Some(sample)) => {
                    let command = *sample.payload();
                    if command.flags & command_flags::REHEARSAL == 0
                        && command.answers_sequence == tick
                    {
                        break command;
                    }
                }
                Ok(None) => {
                    let waited = Duration::from_nanos(monotonic_ns() - waited_from);
                    if waited > answer_timeout {
                        return Err(ReplayError::NoAnswer { tick, waited });
                    }
                    std::hint::spin_loop();
                }
                Err(e) => {
                    return Err(ReplayError::Transport(TransportError::new(
                        "receive command",
                        e,
                    )));
                }
            }
        };
        if outcome.compared == 0 {
            outcome.replayed_hash = answer.param_hash;
        }
        outcome.compared += 1;
        if let Some((joint, recorded, replayed)) =
            first_difference(&step.recorded.velocities, &answer.velocities)
        {
            outcome.differing += 1;
            outcome.first.get_or_insert(Divergence {
                tick,
                joint,
                recorded,
                replayed,
            });
        }
    }
    let last = steps.last().map_or(0, |s| s.observation.sequence);
    send(ObservationFrame {
        sequence: last + 1,
        flags: observation_flags::SHUTDOWN,
        send_ns: monotonic_ns(),
        ..ObservationFrame::ZERO
    })?;
    Ok(outcome)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_difference_in_any_bit_is_found_at_its_joint() {
        let a = [0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0];
        assert_eq!(first_difference(&a, &a), None);
        let mut b = a;
        b[5] = f64::from_bits(a[5].to_bits() + 1);
        b[6] = -1.0;
        assert_eq!(first_difference(&a, &b), Some((5, a[5], b[5])));
        let mut zero = a;
        zero[0] = -0.0;
        assert_eq!(first_difference(&a, &zero).map(|d| d.0), Some(0));
        let nan = [f64::NAN; FRAME_JOINT_COUNT];
        assert_eq!(first_difference(&nan, &nan), None);
    }
}
