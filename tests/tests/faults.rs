//! The faults of the issue, each with the real processes: a killed policy, a killed
//! simulator, bad parameter blobs and a NaN observation.

use std::time::Duration;

use rally_runtime::loops::params::{PublishError, publish_params};
use rally_tests::*;
use shm_schemas::frames::{
    MAX_PARAM_BLOB_BYTES, ObservationFrame, SAFE_VELOCITIES, command_flags, observation_flags,
};

#[test]
fn a_killed_policy_is_noticed_safe_commanded_cleaned_up_and_a_restart_resumes() {
    let scratch = Scratch::new("kill-policy");
    let blob = scratch.new_blob("p.safetensors", 1);
    let restart_ticks = check_a_killed_policy_is_replaced(
        &scratch,
        &Proc::sim,
        &|scratch, extra| Proc::policy(scratch, &blob, extra),
        "6s",
    );
    // A figure, not a bound: process start-up time depends on the machine's load.
    eprintln!("restarted policy answered {restart_ticks} ticks (10 ms each) after it was started");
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

    // `trainer publish` is the trainer's way to the running policy: a refused blob is exit 2
    // with the reason, an accepted one prints the hash now active.
    let trainer_publish = |path: &str| {
        Proc::spawn(
            "trainer",
            &["publish", "--instance", &scratch.instance, "--params", path],
        )
        .finish(GENEROUS)
    };
    let (status, _, err) = trainer_publish(&corrupt_path);
    assert_eq!(status.code(), Some(2), "{err}");
    assert!(err.starts_with("trainer: rejected: "), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "{err}");

    let (status, out, err) = trainer_publish(&next);
    assert!(status.success(), "{err}");
    let active_hash = out
        .strip_prefix("accepted: parameters ")
        .and_then(|rest| rest.split_whitespace().next())
        .and_then(|hex| u64::from_str_radix(hex, 16).ok())
        .unwrap_or_else(|| panic!("no active hash in {out:?}"));
    assert_ne!(active_hash, running_hash);

    sim.finish_ok();
    policy.finish_ok();
    let report = read_report(&report);
    // The first, identical blob swapped too (same hash, so not a visible change).
    assert_one_swap_to(&report, active_hash);
}

#[test]
fn a_nan_observation_is_answered_with_the_safe_command_and_a_flag() {
    let scratch = Scratch::new("nan-obs");
    let blob = scratch.new_blob("p.safetensors", 5);
    let mut policy = Proc::policy(&scratch, &blob, &[]);
    // The test plays the simulator.
    let simulator = PlayedSimulator::connect(&scratch.instance_name());
    let ask = |frame| simulator.ask(frame);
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

    simulator.send(ObservationFrame {
        sequence: 3,
        flags: observation_flags::SHUTDOWN,
        ..ObservationFrame::ZERO
    });
    std::thread::sleep(Duration::from_millis(10));
    let (_, err) = policy.finish_ok();
    assert!(err.contains("1 NaN inputs rejected"), "{err}");
}

/// The pids of `pid`'s children (all its threads' children).
fn children_of(pid: i32) -> Vec<i32> {
    let Ok(tasks) = std::fs::read_dir(format!("/proc/{pid}/task")) else {
        return Vec::new();
    };
    let mut children: Vec<i32> = tasks
        .flatten()
        .filter_map(|task| std::fs::read_to_string(task.path().join("children")).ok())
        .flat_map(|text| {
            text.split_whitespace()
                .filter_map(|p| p.parse().ok())
                .collect::<Vec<i32>>()
        })
        .collect();
    children.sort_unstable();
    children
}

/// Whether `pid` is a live process (a zombie waiting for init to reap it has ended).
fn is_alive(pid: i32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .ok()
        .and_then(|stat| {
            let state = stat
                .rsplit_once(')')?
                .1
                .split_whitespace()
                .next()?
                .to_owned();
            Some(state != "Z" && state != "X")
        })
        .unwrap_or(false)
}

#[test]
fn killing_the_launcher_ends_its_children_and_the_simulator_still_writes_its_report() {
    let scratch = Scratch::new("kill-launcher");
    let blob = scratch.new_blob("p.safetensors", 5);
    let report = scratch.path_str("r.json");
    let mut rally = Proc::spawn(
        "rally",
        &[
            "play",
            "--policy",
            &blob,
            "--report",
            &report,
            "--no-fifo",
            "--instance",
            &scratch.instance_name().to_string(),
            "--throws",
            "100000",
        ],
    );
    let mut monitor = observation_monitor(&scratch.instance_name());
    assert!(
        wait_for(GENEROUS, || monitor() >= 20),
        "the loop did not start"
    );
    let children = children_of(rally.pid());
    assert_eq!(
        children.len(),
        3,
        "simulator, policy and standby: {children:?}"
    );
    rally.kill9();
    assert!(
        wait_for(GENEROUS, || !children.iter().any(|&pid| is_alive(pid))),
        "children outlived their launcher: {:?}",
        children
            .iter()
            .filter(|&&pid| is_alive(pid))
            .collect::<Vec<_>>()
    );
    // The simulator stopped through its stop flag (SIGTERM), so it finished its report.
    let report = read_report(&report);
    assert!(report.cycles >= 20, "{} cycles", report.cycles);
}
