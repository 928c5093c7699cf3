//! The faults of the issue, each with the real processes: a killed policy, a killed
//! simulator, bad parameter blobs and a NaN observation.

use std::time::Duration;

use iceoryx2::node::{NodeState, NodeView};
use iceoryx2::prelude::*;
use rally_runtime::ipc::{self, Ipc, Role};
use rally_runtime::params::{PublishError, publish_params};
use rally_runtime::report::Fault;
use rally_runtime::sim_loop::LOST_AFTER_MISSES;
use rally_tests::*;
use shm_schemas::frames::{
    CommandFrame, MAX_PARAM_BLOB_BYTES, ObservationFrame, SAFE_VELOCITIES, command_flags,
    observation_flags,
};

#[test]
fn a_killed_policy_is_noticed_safe_commanded_cleaned_up_and_a_restart_resumes() {
    let scratch = Scratch::new("kill-policy");
    let blob = scratch.new_blob("p.safetensors", 1);
    let report = scratch.path_str("r.json");
    let mut monitor = observation_monitor(&scratch.instance_name());
    let mut policy = Proc::policy(&scratch, &blob, &["--wait", "event"]);
    let mut sim = Proc::sim(&scratch, &report, &["--throws", "0", "--duration", "6s"]);
    assert!(
        wait_for(GENEROUS, || monitor() >= 100),
        "the loop did not start"
    );
    policy.kill9();
    let killed_at = monitor();
    assert!(
        wait_for(GENEROUS, || monitor() >= killed_at + 50),
        "the simulator's clock stopped"
    );
    let restarted_at = monitor();
    let mut restarted = Proc::policy(&scratch, &blob, &["--wait", "event"]);
    sim.finish_ok();
    restarted.finish_ok();

    let report = read_report(&report);
    // The outage of the kill is the loss whose resumption came 50 or more ticks later
    // (a loaded machine may add short losses of its own before or after it).
    let resumed = report
        .faults
        .iter()
        .position(|f| matches!(f, Fault::PolicyResumed { lost_ticks, .. } if *lost_ticks >= 50))
        .unwrap_or_else(|| panic!("the restarted policy never resumed: {:?}", report.faults));
    if let Fault::PolicyResumed { tick, .. } = report.faults[resumed] {
        // A figure, not a bound: process start-up time depends on the machine's load.
        eprintln!(
            "restarted policy answered {} ticks (10 ms each) after it was started",
            tick.saturating_sub(restarted_at)
        );
    }
    let lost = report.faults[..resumed]
        .iter()
        .rposition(|f| matches!(f, Fault::PolicyLost { .. }))
        .unwrap_or_else(|| panic!("no policy_lost before the resumption: {:?}", report.faults));
    let Fault::PolicyLost {
        tick: lost_tick,
        last_answered_tick: Some(last_answered),
    } = report.faults[lost]
    else {
        panic!("{:?}", report.faults[lost]);
    };
    assert_eq!(
        lost_tick - last_answered,
        LOST_AFTER_MISSES,
        "noticed within 2 ticks"
    );
    // Whoever lists nodes first removes a dead one (the simulator, the restarted policy or
    // a process of another test), so the check is that none is left, below.
    assert!(
        report.deadline_misses >= 50,
        "{} misses",
        report.deadline_misses
    );
    assert!(
        report.cycles > lost_tick + 50,
        "the simulator kept its clock"
    );

    let wanted = Role::Policy.node_name(&scratch.instance_name());
    let mut dead = 0;
    Node::<Ipc>::list(Config::global_config(), |state| {
        if let NodeState::Dead(view) = &state
            && view
                .details()
                .as_ref()
                .is_some_and(|d| d.name().as_str() == wanted)
        {
            dead += 1;
        }
        CallbackProgression::Continue
    })
    .unwrap();
    assert_eq!(dead, 0, "the killed policy's iceoryx2 node was left behind");
}

#[test]
fn a_killed_simulator_makes_the_policy_exit_cleanly() {
    let scratch = Scratch::new("kill-sim");
    let blob = scratch.new_blob("p.safetensors", 2);
    let report = scratch.path_str("r.json");
    let mut monitor = observation_monitor(&scratch.instance_name());
    let mut policy = Proc::policy(&scratch, &blob, &["--wait", "event"]);
    let mut sim = Proc::sim(&scratch, &report, &["--throws", "0", "--duration", "120s"]);
    assert!(
        wait_for(GENEROUS, || monitor() >= 20),
        "the loop did not start"
    );
    sim.kill9();
    let (_, err) = policy.finish_ok();
    assert!(err.contains("simulator vanished"), "{err}");
}

/// The blob with the first value of its first tensor replaced by NaN.
fn with_nan_weight(blob: &[u8]) -> Vec<u8> {
    let header_len = u64::from_le_bytes(blob[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&blob[8..8 + header_len]).unwrap();
    let start = header
        .as_object()
        .unwrap()
        .iter()
        .find(|(name, _)| *name != "__metadata__")
        .map(|(_, tensor)| tensor["data_offsets"][0].as_u64().unwrap() as usize)
        .unwrap();
    let mut corrupted = blob.to_vec();
    let at = 8 + header_len + start;
    corrupted[at..at + 4].copy_from_slice(&f32::NAN.to_le_bytes());
    corrupted
}

#[test]
fn bad_blobs_are_rejected_with_a_reason_and_a_good_one_swaps_between_ticks() {
    let scratch = Scratch::new("blobs");
    let running = scratch.new_blob("running.safetensors", 3);
    let next = scratch.new_blob("next.safetensors", 4);
    let report = scratch.path_str("r.json");
    let instance = scratch.instance_name();
    let mut monitor = observation_monitor(&instance);
    let mut policy = Proc::policy(&scratch, &running, &["--wait", "event"]);
    let mut sim = Proc::sim(
        &scratch,
        &report,
        &["--mode", "lockstep", "--throws", "0", "--duration", "5s"],
    );
    assert!(
        wait_for(GENEROUS, || monitor() >= 500),
        "the loop did not start"
    );

    let send = |bytes: &[u8]| publish_params(&instance, bytes, GENEROUS);
    let good = std::fs::read(&running).unwrap();
    let running_hash = send(&good).unwrap().active_hash;
    let bad: [(&str, Vec<u8>); 4] = [
        (
            "corrupt",
            b"\x05\x00\x00\x00\x00\x00\x00\x00{not json".to_vec(),
        ),
        ("truncated", good[..good.len() / 2].to_vec()),
        ("nan", with_nan_weight(&good)),
        ("empty", Vec::new()),
    ];
    for (name, bytes) in &bad {
        let verdict = send(bytes).unwrap();
        assert!(!verdict.is_accepted(), "{name} blob accepted");
        assert!(!verdict.reason().is_empty(), "{name}: no reason");
        assert_eq!(
            verdict.active_hash, running_hash,
            "{name} touched the running parameters"
        );
    }
    let nan_reason = send(&with_nan_weight(&good)).unwrap();
    assert!(
        nan_reason.reason().contains("is NaN"),
        "{}",
        nan_reason.reason()
    );
    let oversized = vec![0u8; MAX_PARAM_BLOB_BYTES + 1];
    assert!(matches!(
        send(&oversized),
        Err(PublishError::TooLarge { .. })
    ));

    let corrupt_path = scratch.path_str("corrupt.bin");
    std::fs::write(&corrupt_path, &bad[0].1).unwrap();
    let mut cli = Proc::spawn(
        "rally",
        &[
            "publish",
            "--instance",
            &scratch.instance,
            "--params",
            &corrupt_path,
        ],
    );
    let (status, _, err) = cli.finish(GENEROUS);
    assert_eq!(status.code(), Some(2), "{err}");
    assert!(err.starts_with("rally: rejected: "), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "{err}");

    let verdict = send(&std::fs::read(&next).unwrap()).unwrap();
    assert!(verdict.is_accepted(), "{verdict:?}");
    assert_ne!(verdict.active_hash, running_hash);

    sim.finish_ok();
    policy.finish_ok();
    let report = read_report(&report);
    // The first, identical blob swapped too (same hash, so not a visible change).
    assert_eq!(report.param_swaps, 1);
    assert_eq!(
        report.policy_hash,
        Some(format!("{:016x}", verdict.active_hash))
    );
    assert_eq!(report.deadline_misses, 0);
    assert_eq!(report.latency_ns.param_swap.count, 1);
}

#[test]
fn a_nan_observation_is_answered_with_the_safe_command_and_a_flag() {
    let scratch = Scratch::new("nan-obs");
    let blob = scratch.new_blob("p.safetensors", 5);
    let mut policy = Proc::policy(&scratch, &blob, &[]);
    // The test plays the simulator.
    let instance = scratch.instance_name();
    let node = ipc::create_node(Role::Simulator, &instance).unwrap();
    let observations = ipc::observation_service(&node, &instance).unwrap();
    let commands = ipc::command_service(&node, &instance).unwrap();
    let publisher = observations.publisher_builder().create().unwrap();
    let subscriber = commands.subscriber_builder().create().unwrap();
    assert!(wait_for(GENEROUS, || {
        commands.dynamic_config().number_of_publishers() > 0
            && observations.dynamic_config().number_of_subscribers() > 0
    }));
    let ask = |frame: ObservationFrame| -> CommandFrame {
        publisher.send_copy(frame).unwrap();
        let mut answer = None;
        assert!(wait_for(GENEROUS, || {
            while let Some(sample) = subscriber.receive().unwrap() {
                if sample.payload().answers_sequence == frame.sequence {
                    answer = Some(*sample.payload());
                }
            }
            answer.is_some()
        }));
        answer.unwrap()
    };
    let mut frame = ObservationFrame {
        sequence: 1,
        flags: observation_flags::EPISODE_START,
        joints: [0.0, -0.5, 0.0, 0.3, 0.5, 0.0, 0.4, 0.0],
        ball: [0.2, 1.5, 1.0],
        ..ObservationFrame::ZERO
    };
    frame.ball[2] = f64::NAN;
    let answer = ask(frame);
    let expected = command_flags::SAFE_COMMAND | command_flags::INPUT_REJECTED_NAN;
    assert_eq!(answer.flags & expected, expected);
    assert_eq!(answer.velocities, SAFE_VELOCITIES);

    frame.sequence = 2;
    frame.ball[2] = 1.0;
    let answer = ask(frame);
    assert_eq!(
        answer.flags & command_flags::SAFE_COMMAND,
        0,
        "a finite observation gets a real command"
    );
    assert!(answer.velocities.iter().all(|v| v.is_finite()));

    publisher
        .send_copy(ObservationFrame {
            sequence: 3,
            flags: observation_flags::SHUTDOWN,
            ..ObservationFrame::ZERO
        })
        .unwrap();
    std::thread::sleep(Duration::from_millis(10));
    let (_, err) = policy.finish_ok();
    assert!(err.contains("1 NaN inputs rejected"), "{err}");
}
