//! The serve loops in real processes over real iceoryx2 (the fake backends of
//! `examples/fake_node.rs`): determinism, start orders, every fault of the issue.

use std::time::Duration;

use rally_runtime::accounting::report::{Fault, RunReport};
use rally_runtime::accounting::slowest_ticks::SLOWEST_KEPT;
use rally_runtime::loops::params::{PublishError, publish_params};
use rally_tests::fake::*;
use rally_tests::*;
use shm_schemas::frames::{InstanceName, ObservationFrame, command_flags, observation_flags};

fn lockstep_run(
    scratch: &Scratch,
    seed: &str,
    report: &str,
) -> rally_runtime::accounting::report::RunReport {
    let blob = write_fake_blob(scratch, "p.bin", 0.5);
    let mut policy = fake_policy(scratch, &blob, &[]);
    let mut sim = fake_sim(
        scratch,
        report,
        &["--mode", "lockstep", "--throws", "30", "--seed", seed],
    );
    sim.finish_ok();
    let (_, err) = policy.finish_ok();
    assert!(err.contains("simulator finished"), "{err}");
    read_report(report)
}

#[test]
fn lockstep_runs_with_the_same_seed_give_the_same_command_stream() {
    let scratch = Scratch::new("det");
    let r = |name: &str| scratch.path_str(name);
    let first = lockstep_run(&scratch, "7", &r("a.json"));
    let second = lockstep_run(&scratch, "7", &r("b.json"));
    let other = lockstep_run(&scratch, "8", &r("c.json"));
    assert_eq!(first.cycles, 30 * 50);
    assert_eq!(first.deadline_misses, 0);
    assert_eq!(first.command_stream_hash, second.command_stream_hash);
    assert_eq!(first.hits, second.hits);
    assert_ne!(first.command_stream_hash, other.command_stream_hash);
}

/// The report's interval records account for every tick and every miss of the run, in
/// order, each with the host's steal of every CPU the run's total gives.
fn check_interval_records(report: &RunReport) {
    let intervals = &report.intervals;
    assert!(!intervals.is_empty());
    assert_eq!(
        intervals.iter().map(|i| i.cycles).sum::<u64>(),
        report.cycles,
        "{intervals:?}"
    );
    assert_eq!(
        intervals.iter().map(|i| i.deadline_misses).sum::<u64>(),
        report.deadline_misses,
        "{intervals:?}"
    );
    assert!(intervals.windows(2).all(|w| w[0].end_s < w[1].end_s));
    assert!(intervals.iter().all(|i| i.length_s > 0.0));
    for interval in intervals {
        assert_eq!(
            interval
                .host_steal
                .iter()
                .map(|s| s.cpu)
                .collect::<Vec<_>>(),
            report.host_steal.iter().map(|s| s.cpu).collect::<Vec<_>>()
        );
    }
}

#[test]
fn a_short_realtime_run_writes_every_report_key() {
    let scratch = Scratch::new("rt");
    let blob = write_fake_blob(&scratch, "p.bin", 0.5);
    let report = scratch.path_str("r.json");
    let log = scratch.path_str("r.hlog");
    let mut policy = fake_policy(&scratch, &blob, &["--wait", "event"]);
    let mut sim = fake_sim(
        &scratch,
        &report,
        &[
            "--throws",
            "3",
            "--episode-ticks",
            "20",
            "--interval-log",
            &log,
            "--interval-s",
            "0.2",
        ],
    );
    let (out, _) = sim.finish_ok();
    assert!(out.contains("end_to_end"), "no latency table in: {out}");
    policy.finish_ok();

    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    assert_every_report_key(&json);
    assert_eq!(json["cycles"], 60);
    assert_eq!(json["throws"], 3);
    assert_eq!(json["latency_ns"]["tick_lateness"]["count"], 60);
    let answered = json["latency_ns"]["end_to_end"]["count"].as_u64().unwrap();
    assert_eq!(answered + json["deadline_misses"].as_u64().unwrap(), 60);
    // The slowest answered ticks: as many as the report keeps, slowest first, the first one
    // the histogram's maximum (to its 3 significant digits), each one's phases adding up.
    let parsed = read_report(&report);
    check_miss_accounting(&parsed);
    check_interval_records(&parsed);
    assert!(out.contains("misses by cause:"), "{out}");
    let slowest = &parsed.slowest_ticks;
    assert_eq!(slowest.len() as u64, answered.min(SLOWEST_KEPT as u64));
    assert!(
        slowest
            .windows(2)
            .all(|w| w[0].end_to_end_ns >= w[1].end_to_end_ns)
    );
    let max = parsed.latency_ns.end_to_end.max as f64;
    assert!(
        (slowest[0].end_to_end_ns as f64 - max).abs() <= max * 1e-3,
        "{} vs {max}",
        slowest[0].end_to_end_ns
    );
    for tick in slowest {
        assert_eq!(
            tick.observation_to_policy_ns + tick.inference_ns + tick.command_to_simulator_ns,
            tick.end_to_end_ns,
            "{tick:?}"
        );
        assert_eq!(tick.tick_in_episode, tick.tick % 20, "{tick:?}");
    }
    assert!(out.contains("slowest ticks (us)"), "{out}");
    let log_text = std::fs::read_to_string(&log).unwrap();
    assert!(log_text.contains("Tag=end_to_end,"), "{log_text}");
    assert!(log_text.contains("#[StartTime:"), "{log_text}");
}

/// A process killed between creating a shared-memory segment and sizing it leaves an empty
/// segment, which iceoryx2 0.10 waits forever to open; every node creation cleans up dead
/// nodes and so opens the dead node's services. Made here from a real dead node: a killed
/// policy whose observation service's dynamic configuration is emptied and aged, as the
/// killed creator would have left it. A new node must still be created (the orphan removed),
/// where without the removal its creation hung (45 minutes before it was found).
#[test]
fn an_orphaned_empty_segment_of_a_dead_node_does_not_hang_node_creation() {
    use iceoryx2::service::port_factory::PortFactory;
    use rally_runtime::plumbing::ipc::{self, Role, SHARED_MEMORY_DIR};

    let scratch = Scratch::new("orphan");
    let instance = scratch.instance_name();
    let blob = write_fake_blob(&scratch, "p.bin", 0.5);
    let mut policy = fake_policy(&scratch, &blob, &[]);
    let service_id = {
        let node = ipc::create_node(Role::PingPong, &instance).unwrap();
        let service = ipc::observation_service(&node, &instance).unwrap();
        assert!(
            wait_for(GENEROUS, || service
                .dynamic_config()
                .number_of_subscribers()
                > 0),
            "the policy did not subscribe"
        );
        // iceoryx2 shows the id in hex and names the segment with it in decimal.
        u128::from_str_radix(&service.unique_service_id().to_string(), 16).unwrap()
        // This process's mapping goes with the node, before the segment is emptied.
    };
    policy.kill9();

    let suffix = format!("_{service_id}.dynamic");
    let dynamic_configs: Vec<_> = std::fs::read_dir(SHARED_MEMORY_DIR)
        .unwrap()
        .flatten()
        .map(|entry| entry.path())
        .filter(|path| path.to_string_lossy().ends_with(&suffix))
        .collect();
    assert_eq!(dynamic_configs.len(), 1, "{dynamic_configs:?}");
    let segment = &dynamic_configs[0];
    let file = std::fs::OpenOptions::new()
        .write(true)
        .open(segment)
        .unwrap();
    file.set_len(0).unwrap();
    file.set_modified(std::time::SystemTime::now() - Duration::from_secs(60))
        .unwrap();
    drop(file);

    let (done, created) = std::sync::mpsc::channel();
    let other = InstanceName::new(&format!("{}-after", scratch.instance)).unwrap();
    std::thread::spawn(move || {
        let _ = done.send(ipc::create_node(Role::PingPong, &other).map(drop));
    });
    let outcome = created.recv_timeout(GENEROUS);
    assert!(
        matches!(outcome, Ok(Ok(()))),
        "creating a node beside an orphaned empty segment gave {outcome:?} (a timeout is the hang)"
    );
    assert!(
        !segment.exists(),
        "the orphan {} is still there",
        segment.display()
    );
}

#[test]
fn a_killed_policy_is_noticed_safe_commanded_cleaned_up_and_a_restart_resumes() {
    let scratch = Scratch::new("kill");
    let blob = write_fake_blob(&scratch, "p.bin", 0.5);
    check_a_killed_policy_is_replaced(
        &scratch,
        &fake_sim,
        &|scratch, extra| fake_policy(scratch, &blob, extra),
        "5s",
    );
}

#[test]
fn a_killed_simulator_makes_the_policy_exit_cleanly() {
    let scratch = Scratch::new("simdie");
    let blob = write_fake_blob(&scratch, "p.bin", 0.5);
    let report = scratch.path_str("r.json");
    let mut monitor = observation_monitor(&scratch.instance_name());
    let mut policy = fake_policy(&scratch, &blob, &["--wait", "event"]);
    let mut sim = fake_sim(&scratch, &report, &["--throws", "0", "--duration", "60s"]);
    assert!(
        wait_for(GENEROUS, || monitor() >= 20),
        "the loop did not start"
    );
    sim.kill9();
    let (_, err) = policy.finish_ok();
    assert!(err.contains("simulator vanished"), "{err}");
}

#[test]
fn the_simulator_may_start_before_the_policy() {
    let scratch = Scratch::new("order");
    let blob = write_fake_blob(&scratch, "p.bin", 0.5);
    let report = scratch.path_str("r.json");
    let mut sim = fake_sim(&scratch, &report, &["--mode", "lockstep", "--throws", "5"]);
    std::thread::sleep(Duration::from_millis(300));
    let mut policy = fake_policy(&scratch, &blob, &[]);
    sim.finish_ok();
    policy.finish_ok();
    let report = read_report(&report);
    assert_eq!(report.throws, 5);
    assert_eq!(report.deadline_misses, 0);
}

#[test]
fn a_second_simulator_on_an_instance_is_refused_and_other_instances_coexist() {
    check_one_simulator_per_instance(&fake_sim);
}

#[test]
fn bad_blobs_are_rejected_with_a_reason_and_a_good_one_swaps_without_a_miss() {
    let scratch = Scratch::new("blobs");
    let blob = write_fake_blob(&scratch, "p.bin", 0.5);
    let original_hash = shm_schemas::hash::fnv1a(&fake_blob(0.5));
    let report = scratch.path_str("r.json");
    let mut monitor = observation_monitor(&scratch.instance_name());
    let mut policy = fake_policy(&scratch, &blob, &[]);
    let mut sim = fake_sim(
        &scratch,
        &report,
        &["--mode", "lockstep", "--throws", "0", "--duration", "4s"],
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

    let rally = binary("rally");
    let corrupt = scratch.path_str("corrupt.bin");
    std::fs::write(&corrupt, b"garbage").unwrap();
    let out = std::process::Command::new(rally)
        .args([
            "publish",
            "--instance",
            &scratch.instance,
            "--params",
            &corrupt,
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

    sim.finish_ok();
    policy.finish_ok();
    assert_one_swap_to(&read_report(&report), verdict.active_hash);
}

#[test]
fn a_nan_observation_is_answered_with_the_safe_command_and_a_flag() {
    let scratch = Scratch::new("nanobs");
    let blob = write_fake_blob(&scratch, "p.bin", 0.5);
    let mut policy = fake_policy(&scratch, &blob, &[]);
    // The test plays the simulator.
    let simulator = PlayedSimulator::connect(&scratch.instance_name());
    let ask = |frame| simulator.ask(frame);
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

    simulator.send(ObservationFrame {
        sequence: 3,
        flags: observation_flags::SHUTDOWN,
        ..ObservationFrame::ZERO
    });
    let (_, err) = policy.finish_ok();
    assert!(err.contains("1 NaN inputs rejected"), "{err}");
}

/// A policy whose output overflows is held at the safe command by its own process, and the
/// simulator's report counts every replaced output and opens one fault per run of them: the
/// run does not look clean while the robot was never driven.
#[test]
fn replaced_policy_outputs_are_counted_faults_in_the_report() {
    let scratch = Scratch::new("replaced-outputs");
    // Gains of 1e308 times the ball's distance overflow to infinity on every tick.
    let blob = write_fake_blob(&scratch, "p.bin", 1e308);
    let report = scratch.path_str("r.json");
    let mut policy = fake_policy(&scratch, &blob, &[]);
    let mut sim = fake_sim(
        &scratch,
        &report,
        &[
            "--mode",
            "lockstep",
            "--throws",
            "2",
            "--episode-ticks",
            "10",
        ],
    );
    sim.finish_ok();
    let (_, policy_err) = policy.finish_ok();
    let report = read_report(&report);
    assert_eq!(report.cycles, 20);
    // The policy process's own count of the outputs it replaced.
    let replaced_by_policy: u64 = policy_err
        .split(" NaN outputs replaced")
        .next()
        .and_then(|head| head.rsplit(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no replaced-output count in: {policy_err}"));
    assert!(replaced_by_policy > 0, "{policy_err}");
    assert_eq!(report.replaced_outputs, replaced_by_policy);
    assert_eq!(report.invalid_commands, 0, "the replacements were finite");
    // One fault per run of consecutive replaced outputs: fewer faults than replacements.
    let runs = report
        .faults
        .iter()
        .filter(|f| matches!(f, Fault::PolicyOutputReplaced { .. }))
        .count();
    assert!(
        runs >= 1 && (runs as u64) < replaced_by_policy,
        "{:?}",
        report.faults
    );
}

#[test]
fn a_nan_world_state_ends_the_episode_with_a_fault() {
    let scratch = Scratch::new("nanstate");
    let blob = write_fake_blob(&scratch, "p.bin", 0.5);
    let report = scratch.path_str("r.json");
    let mut policy = fake_policy(&scratch, &blob, &[]);
    let mut sim = fake_sim(
        &scratch,
        &report,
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
    );
    sim.finish_ok();
    policy.finish_ok();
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

/// Every observation a realtime simulator publishes is its tick's: the frames seen by a
/// second subscriber carry consecutive sequence numbers, the episode, the time in the episode
/// and the start flag of their tick, and the fake world's ball (which moves the same whatever
/// the commands) where that tick puts it, so no frame is a stale or early copy. Each of a
/// tick's rehearsals carries the sequence of the observation that follows them. (The observation's
/// sample is loaned and written while the simulator spins before the deadline, after the
/// rehearsal, not at the end of the previous tick.)
#[test]
fn realtime_observations_carry_their_own_tick_and_follow_their_rehearsal() {
    const EPISODES: u64 = 3;
    const EPISODE_TICKS: u64 = 20;
    let scratch = Scratch::new("rt-frames");
    let blob = write_fake_blob(&scratch, "p.bin", 0.5);
    let mut policy = fake_policy(&scratch, &blob, &[]);
    let instance = scratch.instance_name();
    let node = watcher_node(&instance);
    let service = rally_runtime::plumbing::ipc::observation_service(&node, &instance).unwrap();
    let watcher = service.subscriber_builder().create().unwrap();
    let report = scratch.path_str("r.json");
    let episode_ticks = EPISODE_TICKS.to_string();
    let throws = EPISODES.to_string();
    let mut sim = fake_sim(
        &scratch,
        &report,
        &["--throws", &throws, "--episode-ticks", &episode_ticks],
    );
    let mut frames: Vec<ObservationFrame> = Vec::new();
    let watching = std::time::Instant::now();
    while frames
        .last()
        .is_none_or(|f| f.flags & observation_flags::SHUTDOWN == 0)
    {
        assert!(watching.elapsed() < GENEROUS, "no shutdown frame");
        while let Some(sample) = watcher.receive().unwrap() {
            frames.push(*sample.payload());
        }
        // The service keeps 4 frames per subscriber: 20 ms of them.
        std::thread::sleep(Duration::from_micros(100));
    }
    sim.finish_ok();
    policy.finish_ok();

    let ticks: Vec<&ObservationFrame> = frames
        .iter()
        .filter(|f| f.flags & (observation_flags::REHEARSAL | observation_flags::SHUTDOWN) == 0)
        .collect();
    assert_eq!(
        ticks.len() as u64,
        EPISODES * EPISODE_TICKS,
        "one frame per tick"
    );
    let mut ball_y = 0.0;
    for (index, frame) in ticks.iter().enumerate() {
        let index = index as u64;
        let tick_in_episode = index % EPISODE_TICKS;
        assert_eq!(frame.sequence, index);
        assert_eq!(frame.episode, index / EPISODE_TICKS);
        assert_eq!(frame.period_us, 10_000);
        assert_eq!(
            frame.flags & observation_flags::EPISODE_START != 0,
            tick_in_episode == 0,
            "tick {index}"
        );
        assert!((frame.sim_time_s - tick_in_episode as f64 * 0.01).abs() < 1e-12);
        // The fake world: y starts at 2 and moves by -4 m/s x 10 ms per tick.
        ball_y = if tick_in_episode == 0 {
            2.0
        } else {
            ball_y + -4.0 * 0.01
        };
        assert_eq!(frame.ball[1], ball_y, "tick {index}");
    }
    assert!(ticks.windows(2).all(|w| w[1].send_ns > w[0].send_ns));
    // Each frame carries its deadline on the simulator's grid, goes out at or after it, and
    // the deadlines are whole periods apart (more than one after a skipped period).
    for frame in &ticks {
        assert!(
            frame.deadline_ns > 0 && frame.send_ns >= frame.deadline_ns,
            "{frame:?}"
        );
    }
    for pair in ticks.windows(2) {
        let apart = pair[1].deadline_ns - pair[0].deadline_ns;
        assert!(apart >= 10_000_000 && apart % 10_000_000 == 0, "{apart} ns");
    }
    // Rehearsals by default 200 and 20 us before each deadline: at most two before a tick's
    // frame, each naming that tick.
    let mut in_a_row = 0;
    let mut ticks_with_two = 0;
    for pair in frames.windows(2) {
        if pair[0].flags & observation_flags::REHEARSAL == 0 {
            continue;
        }
        assert_eq!(
            pair[0].sequence, pair[1].sequence,
            "a rehearsal names its tick"
        );
        if pair[1].flags & observation_flags::REHEARSAL != 0 {
            in_a_row += 1;
            assert!(
                in_a_row < 2,
                "three rehearsals for tick {}",
                pair[0].sequence
            );
        } else {
            ticks_with_two += usize::from(in_a_row == 1);
            in_a_row = 0;
        }
    }
    assert!(
        ticks_with_two > 0,
        "no tick got both rehearsals in {} ticks",
        ticks.len()
    );
}

#[test]
fn a_policy_too_slow_for_its_deadline_is_blamed_for_its_late_answers() {
    use rally_runtime::accounting::misses::MissCause;

    const EVERY: u64 = 20;
    const SLOW_MS: u64 = 8;
    let scratch = Scratch::new("slow-act");
    let blob = write_fake_blob(&scratch, "p.bin", 0.5);
    let every = EVERY.to_string();
    let slow_ms = SLOW_MS.to_string();
    let mut policy = fake_policy(
        &scratch,
        &blob,
        &["--slow-act-every", &every, "--slow-act-ms", &slow_ms],
    );
    let report = scratch.path_str("r.json");
    let mut sim = fake_sim(
        &scratch,
        &report,
        &[
            "--throws",
            "4",
            "--episode-ticks",
            "50",
            "--status",
            "--interval-s",
            "0.5",
        ],
    );
    let (out, err) = sim.finish_ok();
    policy.finish_ok();
    let report = read_report(&report);
    check_miss_accounting(&report);
    check_interval_records(&report);
    assert!(out.contains("misses by cause:"), "{out}");
    // The status line counts the misses by cause as they come, next to the host's steal.
    assert!(
        err.lines()
            .any(|line| line.contains("] cycles") && line.contains("policy slow)")),
        "{err}"
    );
    assert!(
        err.lines()
            .filter(|line| line.contains("] cycles"))
            .all(|line| line.contains(", host steal ")),
        "{err}"
    );
    assert!(
        report.intervals.iter().any(|i| i.deadline_misses > 0),
        "the slowed ticks' misses are in some interval: {:?}",
        report.intervals
    );

    // Ticks 20, 40, ... 180 sleep 8 ms in act against a 2 ms budget: each is a miss. Its
    // answer's own time (>= 8 ms) is the policy's, unless the observation itself waited
    // longer still, or the policy, held up on a loaded machine, skipped the observation for
    // a newer one (then no answer); so most, not all, are blamed on the policy's slowness.
    let slowed: Vec<u64> = (1..200 / EVERY).map(|k| k * EVERY).collect();
    let mut blamed = 0;
    for tick in &slowed {
        let missed = report
            .misses
            .iter()
            .find(|m| m.tick == *tick)
            .unwrap_or_else(|| panic!("slowed tick {tick} is not a miss: {:?}", report.misses));
        if let Some(inference) = missed.inference_ns {
            assert!(inference >= SLOW_MS * 1_000_000, "{missed:?}");
        }
        blamed += usize::from(missed.cause == MissCause::PolicySlow);
    }
    assert!(
        blamed * 2 > slowed.len(),
        "{blamed} of {} slowed ticks blamed on the policy: {:?}",
        slowed.len(),
        report.misses
    );
    assert!(report.miss_causes.policy_slow >= blamed as u64);
}

#[test]
fn a_stopped_policy_is_seen_not_polling_and_its_gap_is_on_its_next_command() {
    use rally_runtime::accounting::misses::MissCause;
    use shm_schemas::frames::CommandFrame;

    const STOP: Duration = Duration::from_millis(300);
    let scratch = Scratch::new("sigstop");
    let blob = write_fake_blob(&scratch, "p.bin", 0.5);
    let instance = scratch.instance_name();
    let node = watcher_node(&instance);
    let commands = rally_runtime::plumbing::ipc::command_service(&node, &instance).unwrap();
    let watcher = commands.subscriber_builder().create().unwrap();
    let mut policy = fake_policy(&scratch, &blob, &[]);
    let report = scratch.path_str("r.json");
    let mut monitor = observation_monitor(&instance);
    let mut sim = fake_sim(&scratch, &report, &["--throws", "0", "--duration", "3s"]);
    assert!(
        wait_for(GENEROUS, || monitor() >= 50),
        "the loop did not start"
    );
    let mut seen: Vec<CommandFrame> = Vec::new();
    let drain = |seen: &mut Vec<CommandFrame>| {
        while let Some(sample) = watcher.receive().unwrap() {
            seen.push(*sample.payload());
        }
    };
    drain(&mut seen);
    // SAFETY: signalling our own child.
    unsafe { libc::kill(policy.pid(), libc::SIGSTOP) };
    let stopped_at = monitor();
    std::thread::sleep(STOP);
    drain(&mut seen);
    let before = seen.len();
    // SAFETY: signalling our own child (still unreaped, so its pid names no other
    // process); kill touches no memory of ours.
    unsafe { libc::kill(policy.pid(), libc::SIGCONT) };
    let watching = std::time::Instant::now();
    while watching.elapsed() < Duration::from_secs(1) {
        drain(&mut seen);
        std::thread::sleep(Duration::from_micros(200));
    }
    sim.finish_ok();
    policy.finish_ok();
    let report = read_report(&report);
    check_miss_accounting(&report);

    // The stop is at least 300 ms without looking: the first observation the policy took
    // after it carries that gap (or, if it was stopped in the middle of an answer, that
    // answer left with the stop in its own time).
    let after = &seen[before..];
    let long_gap = after
        .iter()
        .any(|c| u128::from(c.poll_gap_ns) >= STOP.as_nanos() * 8 / 10);
    let long_answer = after
        .iter()
        .any(|c| u128::from(c.send_ns - c.receive_ns) >= STOP.as_nanos() * 8 / 10);
    assert!(
        long_gap || long_answer,
        "no command after the stop shows it: {:?}",
        after
            .iter()
            .take(8)
            .map(|c| (
                c.answers_sequence,
                c.flags,
                c.poll_gap_ns,
                c.send_ns - c.receive_ns
            ))
            .collect::<Vec<_>>()
    );
    // The outage's misses: ticks without an answer, and at most the one the policy took up
    // again late (not polling) or was stopped in (slow).
    let outage: Vec<_> = report
        .misses
        .iter()
        .filter(|m| m.tick > stopped_at && m.tick < stopped_at + 25)
        .collect();
    assert!(
        outage.len() >= 20,
        "{} misses in the stop: {outage:?}",
        outage.len()
    );
    let answered = outage
        .iter()
        .filter(|m| m.cause != MissCause::NoAnswer)
        .count();
    assert!(answered <= 2, "{outage:?}");
    assert!(
        outage.iter().all(|m| matches!(
            m.cause,
            MissCause::NoAnswer | MissCause::PolicyNotPolling | MissCause::PolicySlow
        )),
        "{outage:?}"
    );
}
