//! The serve loops in real processes over real iceoryx2 (the fake backends of
//! `examples/fake_node.rs`): determinism, start orders, every fault of the issue.

mod support;

use std::time::Duration;

use iceoryx2::node::NodeState;
use iceoryx2::prelude::*;
use rally_runtime::ipc::{self, Ipc, Role};
use rally_runtime::params::{PublishError, publish_params};
use rally_runtime::report::Fault;
use rally_runtime::sim_loop::LOST_AFTER_MISSES;
use shm_schemas::frames::{
    CommandFrame, InstanceName, ObservationFrame, command_flags, observation_flags,
};
use support::*;

const GENEROUS: Duration = Duration::from_secs(20);

/// Subscribes to the instance's observations and returns a function that reports the
/// highest sequence seen so far.
fn observation_monitor(instance: &str) -> impl FnMut() -> u64 {
    let instance = InstanceName::new(instance).unwrap();
    let node = ipc::create_node(Role::PingPong, &instance).unwrap();
    let service = ipc::observation_service(&node, &instance).unwrap();
    let subscriber = service.subscriber_builder().create().unwrap();
    let mut highest = 0;
    move || {
        let _keep = (&node, &service);
        while let Some(sample) = subscriber.receive().unwrap() {
            highest = highest.max(sample.payload().sequence);
        }
        highest
    }
}

fn lockstep_run(scratch: &Scratch, seed: &str, report: &str) -> rally_runtime::report::RunReport {
    let blob = scratch.blob("p.bin", 0.5);
    let blob = blob.to_str().unwrap();
    let mut policy = spawn("policy", &policy_args(scratch, blob, &[]));
    let mut sim = spawn(
        "sim",
        &sim_args(
            scratch,
            report,
            &["--mode", "lockstep", "--throws", "30", "--seed", seed],
        ),
    );
    let (status, _, err) = sim.finish(GENEROUS);
    assert!(status.success(), "sim failed: {err}");
    let (status, _, err) = policy.finish(GENEROUS);
    assert!(status.success(), "policy failed: {err}");
    assert!(err.contains("simulator finished"), "{err}");
    read_report(std::path::Path::new(report))
}

#[test]
fn lockstep_runs_with_the_same_seed_give_the_same_command_stream() {
    let scratch = Scratch::new("det");
    let r = |name: &str| scratch.path(name).to_str().unwrap().to_owned();
    let first = lockstep_run(&scratch, "7", &r("a.json"));
    let second = lockstep_run(&scratch, "7", &r("b.json"));
    let other = lockstep_run(&scratch, "8", &r("c.json"));
    assert_eq!(first.cycles, 30 * 50);
    assert_eq!(first.deadline_misses, 0);
    assert_eq!(first.command_stream_hash, second.command_stream_hash);
    assert_eq!(first.hits, second.hits);
    assert_ne!(first.command_stream_hash, other.command_stream_hash);
}

#[test]
fn a_short_realtime_run_writes_every_report_key() {
    let scratch = Scratch::new("rt");
    let blob = scratch.blob("p.bin", 0.5);
    let report = scratch.path("r.json");
    let log = scratch.path("r.hlog");
    let mut policy = spawn(
        "policy",
        &policy_args(&scratch, blob.to_str().unwrap(), &["--wait", "event"]),
    );
    let mut sim = spawn(
        "sim",
        &sim_args(
            &scratch,
            report.to_str().unwrap(),
            &[
                "--throws",
                "3",
                "--episode-ticks",
                "20",
                "--interval-log",
                log.to_str().unwrap(),
                "--interval-s",
                "0.2",
            ],
        ),
    );
    let (status, out, err) = sim.finish(GENEROUS);
    assert!(status.success(), "{err}");
    assert!(out.contains("end_to_end"), "no latency table in: {out}");
    assert!(policy.finish(GENEROUS).0.success());

    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    for key in [
        "cycles",
        "throws",
        "success_rate",
        "hit_rate",
        "deadline_misses",
        "param_swaps",
        "policy_hash",
        "faults",
        "latency_ns",
    ] {
        assert!(json.get(key).is_some(), "report lacks {key}: {json}");
    }
    for metric in ["end_to_end", "tick_lateness", "inference"] {
        for stat in ["p50", "p99", "p999", "max"] {
            assert!(
                json["latency_ns"][metric][stat].is_u64(),
                "latency_ns.{metric}.{stat}"
            );
        }
    }
    assert_eq!(json["cycles"], 60);
    assert_eq!(json["throws"], 3);
    assert_eq!(json["latency_ns"]["tick_lateness"]["count"], 60);
    let answered = json["latency_ns"]["end_to_end"]["count"].as_u64().unwrap();
    assert_eq!(answered + json["deadline_misses"].as_u64().unwrap(), 60);
    let log_text = std::fs::read_to_string(&log).unwrap();
    assert!(log_text.contains("Tag=end_to_end,"), "{log_text}");
    assert!(log_text.contains("#[StartTime:"), "{log_text}");
}

#[test]
fn a_killed_policy_is_noticed_safe_commanded_cleaned_up_and_a_restart_resumes() {
    let scratch = Scratch::new("kill");
    let blob = scratch.blob("p.bin", 0.5);
    let blob = blob.to_str().unwrap();
    let report = scratch.path("r.json");
    let mut monitor = observation_monitor(&scratch.instance);
    let mut policy = spawn("policy", &policy_args(&scratch, blob, &["--wait", "event"]));
    let mut sim = spawn(
        "sim",
        &sim_args(
            &scratch,
            report.to_str().unwrap(),
            &["--throws", "0", "--duration", "5s"],
        ),
    );
    assert!(
        wait_for(GENEROUS, || monitor() >= 100),
        "the loop did not start"
    );
    policy.kill9();
    let killed_at = monitor();
    assert!(
        wait_for(GENEROUS, || monitor() >= killed_at + 50),
        "the clock stopped"
    );
    let mut restarted = spawn("policy", &policy_args(&scratch, blob, &["--wait", "event"]));
    let (status, _, err) = sim.finish(GENEROUS);
    assert!(status.success(), "{err}");
    assert!(restarted.finish(GENEROUS).0.success());

    let report = read_report(&report);
    // The outage of the kill is the loss whose resumption came 50 or more ticks later
    // (a loaded machine may add short losses of its own before or after it).
    let resumed = report
        .faults
        .iter()
        .position(|f| matches!(f, Fault::PolicyResumed { lost_ticks, .. } if *lost_ticks >= 50))
        .unwrap_or_else(|| panic!("the restarted policy never resumed: {:?}", report.faults));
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
        "misses while the policy was dead: {}",
        report.deadline_misses
    );
    assert!(
        report.cycles > lost_tick + 50,
        "the simulator kept its clock"
    );

    let mut dead_policy_nodes = 0;
    let wanted = Role::Policy.node_name(&InstanceName::new(&scratch.instance).unwrap());
    Node::<Ipc>::list(Config::global_config(), |state| {
        if let NodeState::Dead(view) = &state
            && iceoryx2::node::NodeView::details(view)
                .as_ref()
                .is_some_and(|d| d.name().as_str() == wanted)
        {
            dead_policy_nodes += 1;
        }
        CallbackProgression::Continue
    })
    .unwrap();
    assert_eq!(
        dead_policy_nodes, 0,
        "the killed policy's node was left behind"
    );
}

#[test]
fn a_killed_simulator_makes_the_policy_exit_cleanly() {
    let scratch = Scratch::new("simdie");
    let blob = scratch.blob("p.bin", 0.5);
    let report = scratch.path("r.json");
    let mut monitor = observation_monitor(&scratch.instance);
    let mut policy = spawn(
        "policy",
        &policy_args(&scratch, blob.to_str().unwrap(), &["--wait", "event"]),
    );
    let mut sim = spawn(
        "sim",
        &sim_args(
            &scratch,
            report.to_str().unwrap(),
            &["--throws", "0", "--duration", "60s"],
        ),
    );
    assert!(
        wait_for(GENEROUS, || monitor() >= 20),
        "the loop did not start"
    );
    sim.kill9();
    let (status, _, err) = policy.finish(GENEROUS);
    assert!(
        status.success(),
        "policy did not exit cleanly: {status} {err}"
    );
    assert!(err.contains("simulator vanished"), "{err}");
}

#[test]
fn the_simulator_may_start_before_the_policy() {
    let scratch = Scratch::new("order");
    let blob = scratch.blob("p.bin", 0.5);
    let report = scratch.path("r.json");
    let mut sim = spawn(
        "sim",
        &sim_args(
            &scratch,
            report.to_str().unwrap(),
            &["--mode", "lockstep", "--throws", "5"],
        ),
    );
    std::thread::sleep(Duration::from_millis(300));
    let mut policy = spawn(
        "policy",
        &policy_args(&scratch, blob.to_str().unwrap(), &[]),
    );
    let (status, _, err) = sim.finish(GENEROUS);
    assert!(status.success(), "{err}");
    assert!(policy.finish(GENEROUS).0.success());
    let report = read_report(&report);
    assert_eq!(report.throws, 5);
    assert_eq!(report.deadline_misses, 0);
}

#[test]
fn a_second_simulator_on_an_instance_is_refused_and_other_instances_coexist() {
    let scratch = Scratch::new("twosims");
    let other = Scratch::new("twosims-other");
    let report = scratch.path("r.json");
    let args = sim_args(
        &scratch,
        report.to_str().unwrap(),
        &["--connect-timeout-s", "30"],
    );
    let first = spawn("sim", &args);
    let instance = InstanceName::new(&scratch.instance).unwrap();
    assert!(
        wait_for(GENEROUS, || ipc::is_role_alive(Role::Simulator, &instance)
            .unwrap()),
        "the first simulator did not come up"
    );
    let mut second = spawn("sim", &args);
    let (status, _, err) = second.finish(GENEROUS);
    assert_eq!(status.code(), Some(2), "{err}");
    assert!(err.contains("already running on instance"), "{err}");
    assert!(
        err.contains(&first.pid().to_string()),
        "names the running pid: {err}"
    );
    assert_eq!(
        err.trim()
            .lines()
            .last()
            .unwrap()
            .matches("already running")
            .count(),
        1
    );

    let other_report = other.path("r.json");
    let mut third = spawn(
        "sim",
        &sim_args(
            &other,
            other_report.to_str().unwrap(),
            &["--connect-timeout-s", "30"],
        ),
    );
    let other_instance = InstanceName::new(&other.instance).unwrap();
    assert!(
        wait_for(GENEROUS, || ipc::is_role_alive(
            Role::Simulator,
            &other_instance
        )
        .unwrap()),
        "a simulator on another instance was not allowed to start"
    );
    assert!(third.child.as_mut().unwrap().try_wait().unwrap().is_none());
}

#[test]
fn bad_blobs_are_rejected_with_a_reason_and_a_good_one_swaps_without_a_miss() {
    let scratch = Scratch::new("blobs");
    let blob = scratch.blob("p.bin", 0.5);
    let original_hash = {
        let b = fake_blob(0.5);
        b.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, x| {
            (h ^ u64::from(*x)).wrapping_mul(0x100_0000_01b3)
        })
    };
    let report = scratch.path("r.json");
    let mut monitor = observation_monitor(&scratch.instance);
    let mut policy = spawn(
        "policy",
        &policy_args(&scratch, blob.to_str().unwrap(), &[]),
    );
    let mut sim = spawn(
        "sim",
        &sim_args(
            &scratch,
            report.to_str().unwrap(),
            &["--mode", "lockstep", "--throws", "0", "--duration", "4s"],
        ),
    );
    assert!(
        wait_for(GENEROUS, || monitor() >= 1000),
        "the loop did not start"
    );
    let instance = InstanceName::new(&scratch.instance).unwrap();
    let send = |bytes: &[u8]| publish_params(&instance, bytes, GENEROUS);

    let mut nan = fake_blob(0.5);
    nan[8 + 3 * 8..8 + 4 * 8].copy_from_slice(&f64::NAN.to_le_bytes());
    let cases: [(&str, Vec<u8>, &str); 4] = [
        ("corrupt", b"NOTAPOLICY-AT-ALL".to_vec(), "bad magic"),
        ("truncated", fake_blob(0.5)[..30].to_vec(), "expected 72"),
        ("nan", nan, "gain 3 is not finite"),
        ("empty", Vec::new(), "bad magic"),
    ];
    for (name, bytes, reason) in &cases {
        let verdict = send(bytes).unwrap();
        assert!(!verdict.is_accepted(), "{name} accepted");
        assert!(
            verdict.reason().contains(reason),
            "{name}: {}",
            verdict.reason()
        );
        assert_eq!(
            verdict.active_hash, original_hash,
            "{name} touched the running parameters"
        );
    }
    let oversized = vec![0u8; (1 << 20) + 1];
    assert!(
        matches!(send(&oversized), Err(PublishError::TooLarge { len }) if len == oversized.len())
    );

    let rally = env!("CARGO_BIN_EXE_rally");
    let corrupt = scratch.path("corrupt.bin");
    std::fs::write(&corrupt, b"garbage").unwrap();
    let out = std::process::Command::new(rally)
        .args([
            "publish",
            "--instance",
            &scratch.instance,
            "--params",
            corrupt.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("rejected: not a fake policy blob (bad magic)"),
        "{stderr}"
    );
    assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");

    let good = fake_blob(0.25);
    let verdict = send(&good).unwrap();
    assert!(verdict.is_accepted(), "{verdict:?}");
    assert_ne!(verdict.active_hash, original_hash);

    let (status, _, err) = sim.finish(GENEROUS);
    assert!(status.success(), "{err}");
    assert!(policy.finish(GENEROUS).0.success());
    let report = read_report(&report);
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
    let scratch = Scratch::new("nanobs");
    let blob = scratch.blob("p.bin", 0.5);
    let mut policy = spawn(
        "policy",
        &policy_args(&scratch, blob.to_str().unwrap(), &[]),
    );
    // The test plays the simulator.
    let instance = InstanceName::new(&scratch.instance).unwrap();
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
        ball: [0.1, 2.0, 1.0],
        ..ObservationFrame::ZERO
    };
    frame.ball[1] = f64::NAN;
    let answer = ask(frame);
    assert_eq!(
        answer.flags & (command_flags::SAFE_COMMAND | command_flags::INPUT_REJECTED_NAN),
        command_flags::SAFE_COMMAND | command_flags::INPUT_REJECTED_NAN
    );
    assert_eq!(answer.velocities, shm_schemas::frames::SAFE_VELOCITIES);

    frame.sequence = 2;
    frame.ball[1] = 2.0;
    frame.flags = 0;
    let answer = ask(frame);
    assert_eq!(answer.flags & command_flags::SAFE_COMMAND, 0);
    assert_eq!(answer.velocities[1], 0.5 * 2.0);

    publisher
        .send_copy(ObservationFrame {
            sequence: 3,
            flags: observation_flags::SHUTDOWN,
            ..ObservationFrame::ZERO
        })
        .unwrap();
    let (status, _, err) = policy.finish(GENEROUS);
    assert!(status.success(), "{err}");
    assert!(err.contains("1 NaN inputs rejected"), "{err}");
}

#[test]
fn a_nan_world_state_ends_the_episode_with_a_fault() {
    let scratch = Scratch::new("nanstate");
    let blob = scratch.blob("p.bin", 0.5);
    let report = scratch.path("r.json");
    let mut policy = spawn(
        "policy",
        &policy_args(&scratch, blob.to_str().unwrap(), &[]),
    );
    let mut sim = spawn(
        "sim",
        &sim_args(
            &scratch,
            report.to_str().unwrap(),
            &[
                "--mode",
                "lockstep",
                "--throws",
                "3",
                "--episode-ticks",
                "10",
                "--nan-at-tick",
                "5",
            ],
        ),
    );
    let (status, _, err) = sim.finish(GENEROUS);
    assert!(status.success(), "{err}");
    assert!(policy.finish(GENEROUS).0.success());
    let report = read_report(&report);
    assert_eq!(report.throws, 3);
    assert_eq!(report.cycles, 15);
    assert_eq!(report.hits, 0);
    let nan_faults: Vec<_> = report
        .faults
        .iter()
        .filter(|f| matches!(f, Fault::StateNan { .. }))
        .collect();
    assert_eq!(nan_faults.len(), 3, "{:?}", report.faults);
}
