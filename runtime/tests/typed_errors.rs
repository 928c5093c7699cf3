//! The runtime's typed errors: a policy backend's refusal to act reaches the robot as the
//! flagged safe command and is counted, and an iceoryx2 failure keeps iceoryx2's own error
//! as its source. In-process, over real iceoryx2 ports; the test plays the simulator.

use std::error::Error;

use iceoryx2::port::publisher::PublisherCreateError;
use rally_runtime::loops::policy_loop::{PolicyBackend, PolicyLoop, PolicyLoopConfig, PollOutcome};
use rally_runtime::plumbing::ipc::{self, IpcError, PortFailure, Role};
use rally_runtime::plumbing::realtime::RealtimeRequest;
use shm_schemas::frames::{
    Channel, CommandFrame, FRAME_JOINT_COUNT, InstanceName, ObservationFrame, SAFE_VELOCITIES,
    command_flags,
};

/// Why [`PickyPolicy`] did not act.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Refused(u64);

impl std::fmt::Display for Refused {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "refused tick {}", self.0)
    }
}

/// Acts with velocity 1 on every joint, except that it refuses ticks whose sequence is a
/// multiple of 3 (leaving garbage in the velocities) and claims to have acted with NaN on
/// ticks that are 1 more than a multiple of 5.
struct PickyPolicy;

impl PolicyBackend for PickyPolicy {
    type ActError = Refused;

    fn param_hash(&self) -> u64 {
        11
    }

    fn reset(&mut self) {}

    fn act(
        &mut self,
        observation: &ObservationFrame,
        velocities: &mut [f64; FRAME_JOINT_COUNT],
    ) -> Result<(), Refused> {
        if observation.sequence.is_multiple_of(3) {
            *velocities = [123.0; FRAME_JOINT_COUNT];
            return Err(Refused(observation.sequence));
        }
        let value = if observation.sequence % 5 == 1 {
            f64::NAN
        } else {
            1.0
        };
        *velocities = [value; FRAME_JOINT_COUNT];
        Ok(())
    }
}

fn instance(test: &str) -> InstanceName {
    InstanceName::new(&format!("typed-{test}-{}", std::process::id())).unwrap()
}

#[test]
fn a_refused_action_is_answered_with_the_flagged_safe_command_and_counted() {
    let instance = instance("refused");
    let config = PolicyLoopConfig {
        realtime: RealtimeRequest {
            core: None,
            fifo_priority: None,
            lock_memory: false,
        },
        ..PolicyLoopConfig::new(instance.clone(), "unused.bin".into())
    };
    let mut policy = PolicyLoop::new(&config, PickyPolicy, |_| {
        Err(std::io::Error::other("no blobs here"))
    })
    .unwrap();
    let node = ipc::create_node(Role::PingPong, &instance).unwrap();
    let observations = ipc::observation_service(&node, &instance)
        .unwrap()
        .publisher_builder()
        .create()
        .unwrap();
    let commands = ipc::command_service(&node, &instance)
        .unwrap()
        .subscriber_builder()
        .create()
        .unwrap();

    let mut answers: Vec<CommandFrame> = Vec::new();
    for sequence in 1..=15u64 {
        observations
            .send_copy(ObservationFrame {
                sequence,
                ..ObservationFrame::ZERO
            })
            .unwrap();
        assert_eq!(policy.poll().unwrap(), PollOutcome::Answered);
        let sample = commands
            .receive()
            .unwrap()
            .expect("the policy answered at once");
        answers.push(*sample.payload());
    }

    for command in &answers {
        let sequence = command.answers_sequence;
        let refused = sequence.is_multiple_of(3);
        let nan = !refused && sequence % 5 == 1;
        assert_eq!(
            command.flags & command_flags::BACKEND_REFUSED != 0,
            refused,
            "tick {sequence}: {command:?}"
        );
        assert_eq!(
            command.flags & command_flags::OUTPUT_NAN != 0,
            nan,
            "tick {sequence}: {command:?}"
        );
        assert_eq!(
            command.flags & command_flags::SAFE_COMMAND != 0,
            refused || nan,
            "tick {sequence}: {command:?}"
        );
        let expected = if refused || nan {
            SAFE_VELOCITIES
        } else {
            [1.0; FRAME_JOINT_COUNT]
        };
        assert_eq!(command.velocities, expected, "tick {sequence}");
        assert_eq!(command.param_hash, 11);
    }
    let stats = policy.stats();
    // Ticks 3, 6, 9, 12, 15 refused; 1 and 11 NaN (6 is refused first).
    assert_eq!(stats.refused_outputs, 5, "{stats:?}");
    assert_eq!(stats.nan_outputs, 2, "{stats:?}");
    assert_eq!(stats.answered, 15);
}

#[test]
fn an_iceoryx2_port_failure_keeps_iceoryx2_s_error_as_its_source() {
    let instance = instance("source");
    let node = ipc::create_node(Role::PingPong, &instance).unwrap();
    // The observation service takes one publisher.
    let service = ipc::observation_service(&node, &instance).unwrap();
    let _first = service.publisher_builder().create().unwrap();
    let refused = service
        .publisher_builder()
        .create()
        .map(|_| ())
        .map_err(|e| ipc::port_error(&instance, Channel::Observation, e))
        .unwrap_err();
    let IpcError::Port {
        port,
        source: PortFailure::Publisher(iceoryx2_error),
        ..
    } = &refused
    else {
        panic!("{refused:?}");
    };
    assert_eq!(*port, "publisher");
    assert_eq!(
        *iceoryx2_error,
        PublisherCreateError::ExceedsMaxSupportedPublishers
    );
    // The message reads as it did when the reason was a string.
    assert_eq!(
        refused.to_string(),
        format!(
            "cannot create the publisher on {}: ExceedsMaxSupportedPublishers",
            instance.service_name(Channel::Observation)
        )
    );
    let source = refused.source().expect("a source");
    assert_eq!(
        source.downcast_ref::<PublisherCreateError>(),
        Some(&PublisherCreateError::ExceedsMaxSupportedPublishers)
    );
}
