//! The real simulator and policy processes in the 100 Hz loop: a short realtime run through
//! `rally play`, lockstep determinism, start orders and the "one simulator per instance" rule.

use std::process::Command;

use rally_runtime::plumbing::ipc::{self, Role};
use rally_tests::*;
use shm_schemas::frames::{
    CommandFrame, ObservationFrame, SAFE_VELOCITIES, command_flags, observation_flags,
};

fn blob_hash_prefix(scratch: &Scratch, blob: &str) -> String {
    let out = Command::new(binary("policy-process"))
        .args(["inspect", blob])
        .output()
        .unwrap();
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    let _ = scratch;
    text.split(|c: char| !c.is_ascii_hexdigit())
        .find(|word| word.len() == 64)
        .unwrap_or_else(|| panic!("no content hash in: {text}"))[..16]
        .to_lowercase()
}

fn play(blob: &str, report: &str, extra: &[&str]) -> rally_runtime::accounting::report::RunReport {
    play_with_stderr(blob, report, extra).0
}

/// `rally play`'s report and what it and its children printed on stderr.
fn play_with_stderr(
    blob: &str,
    report: &str,
    extra: &[&str],
) -> (rally_runtime::accounting::report::RunReport, String) {
    let mut args = vec!["play", "--policy", blob, "--report", report, "--no-fifo"];
    args.extend(extra);
    let mut rally = Proc::spawn("rally", &args);
    let (_, stderr) = rally.finish_ok();
    (read_report(report), stderr)
}

#[test]
fn rally_play_runs_a_short_realtime_session_and_reports_every_key() {
    let scratch = Scratch::new("play-rt");
    let blob = scratch.new_blob("p.safetensors", 1);
    let report_path = scratch.path_str("r.json");
    let (report, stderr) =
        play_with_stderr(&blob, &report_path, &["--throws", "2", "--wait", "event"]);
    assert_eq!(report.throws, 2);
    assert!(report.cycles > 0);
    assert_eq!(
        report.latency_ns.end_to_end.count + report.standby_answers + report.deadline_misses,
        report.cycles,
        "every tick is answered by the policy or its hot standby, or a miss"
    );
    // `rally play` starts the hot standby by default (realtime), and it ran to the end.
    assert!(stderr.contains("policy-process: hot standby"), "{stderr}");
    assert_eq!(
        stderr.matches("policy-process: simulator finished").count(),
        2,
        "{stderr}"
    );
    assert_eq!(
        report.latency_ns.standby_end_to_end.count,
        report.standby_answers
    );
    assert_eq!(report.latency_ns.tick_lateness.count, report.cycles);
    assert_eq!(report.policy_hash, Some(blob_hash_prefix(&scratch, &blob)));

    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report_path).unwrap()).unwrap();
    assert_every_report_key(&json);
    assert!(json["faults"].is_array());
    // The host's steal over the run, one entry per CPU the kernel counts it for.
    let now = rally_runtime::accounting::steal::StealSnapshot::read();
    let cpus_with_steal = now.since(&now);
    assert_eq!(
        report.host_steal.len(),
        cpus_with_steal.len(),
        "{:?}",
        report.host_steal
    );
    assert!(
        report
            .host_steal
            .iter()
            .all(|cpu| cpu.steal_ms >= 0.0 && cpu.steal_ms <= report.duration_s * 1e3),
        "{:?}",
        report.host_steal
    );
}

#[test]
fn lockstep_runs_with_the_same_seed_give_the_same_command_stream() {
    let scratch = Scratch::new("play-det");
    let blob = scratch.new_blob("p.safetensors", 2);
    let run = |seed: &str, name: &str| {
        play(
            &blob,
            &scratch.path_str(name),
            &[
                "--mode", "lockstep", "--throws", "4", "--seed", seed, "--wait", "event",
            ],
        )
    };
    let first = run("11", "a.json");
    let second = run("11", "b.json");
    let other = run("12", "c.json");
    assert_eq!(first.deadline_misses, 0);
    assert_eq!(first.throws, 4);
    assert_eq!(first.cycles, second.cycles);
    assert_eq!(first.command_stream_hash, second.command_stream_hash);
    assert_ne!(first.command_stream_hash, other.command_stream_hash);
}

/// The shipped policy's lockstep command streams, pinned: the values `rally play` gave at
/// commit 21504b1, before the observation types were unified (and unchanged by the runtime
/// split before that; the throws per seed changed once, deliberately, when `rally` took the
/// trainer's seed scheme). A refactor of the loop, the frames, the simulator or the policy
/// that changes one command by one bit changes these hashes.
#[test]
fn the_shipped_policy_in_lockstep_gives_the_pinned_command_streams() {
    let scratch = Scratch::new("play-pinned");
    // The copy pinned with the trainer's golden outputs: a new default policy must not move these.
    let blob = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../trainer/tests/golden/policy.safetensors"
    );
    for (seed, cycles, hash) in [
        ("11", 776, "a19982bd1fa0d2e4"),
        ("12", 771, "62a68f88031586de"),
    ] {
        let report = play(
            blob,
            &scratch.path_str(&format!("{seed}.json")),
            &[
                "--mode", "lockstep", "--throws", "6", "--seed", seed, "--wait", "event",
            ],
        );
        assert_eq!(report.throws, 6, "seed {seed}");
        assert_eq!(report.cycles, cycles, "seed {seed}");
        assert_eq!(report.command_stream_hash, hash, "seed {seed}");
    }
}

#[test]
fn the_simulator_may_start_before_the_policy() {
    let scratch = Scratch::new("order");
    let blob = scratch.new_blob("p.safetensors", 3);
    let report = scratch.path_str("r.json");
    let mut sim = Proc::sim(&scratch, &report, &["--mode", "lockstep", "--throws", "2"]);
    let instance = scratch.instance_name();
    assert!(wait_for(GENEROUS, || ipc::is_role_alive(
        Role::Simulator,
        &instance
    )
    .unwrap()));
    let mut policy = Proc::policy(&scratch, &blob, &["--wait", "event"]);
    sim.finish_ok();
    policy.finish_ok();
    let report = read_report(&report);
    assert_eq!(report.throws, 2);
    assert_eq!(report.deadline_misses, 0);
}

#[test]
fn a_second_simulator_on_an_instance_is_refused_while_another_instance_coexists() {
    check_one_simulator_per_instance(&Proc::sim);
}

/// A policy waiting with `--wait event` is woken by the simulator's notification, not by its
/// 10 ms wait timeout: the simulator notifies whenever a listener is connected (and skips
/// the notify, which costs microseconds per tick, when none is).
#[test]
fn an_event_waiting_policy_is_woken_by_notifications() {
    let scratch = Scratch::new("event-wake");
    let blob = scratch.new_blob("p.safetensors", 4);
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
            "--mode",
            "lockstep",
            "--throws",
            "3",
            "--wait",
            "event",
        ],
    );
    let (_, stderr) = rally.finish_ok();
    let line = stderr
        .lines()
        .find(|l| l.contains("event waits"))
        .unwrap_or_else(|| panic!("no policy exit line in: {stderr}"));
    let number_before = |word: &str| -> u64 {
        let head = &line[..line
            .find(word)
            .unwrap_or_else(|| panic!("{word} in {line}"))];
        head.split_whitespace().last().unwrap().parse().unwrap()
    };
    let (waits, timeouts) = (number_before("event waits"), number_before("timed out"));
    let cycles = read_report(&report).cycles;
    // One wait per tick at least; without notifications every one would time out.
    assert!(
        waits >= cycles / 2,
        "{waits} waits in {cycles} ticks: {line}"
    );
    assert!(
        timeouts * 4 < waits,
        "{timeouts} of {waits} waits timed out: {line}"
    );
}

/// A rehearsal frame is answered at once, flagged, with the safe command, and leaves the
/// policy exactly as it was: an episode whose every observation follows a rehearsal gets
/// bit-identical commands to the same episode without them (a rehearsal that reached the
/// network's history would change every later action).
#[test]
fn a_rehearsal_is_answered_at_once_and_changes_no_later_action() {
    let scratch = Scratch::new("rehearsal");
    let blob = scratch.new_blob("p.safetensors", 7);
    let mut policy = Proc::policy(&scratch, &blob, &[]);
    let simulator = PlayedSimulator::connect(&scratch.instance_name());
    let observation = |sequence: u64, step: u64| {
        let t = step as f64 * 0.01;
        ObservationFrame {
            sequence,
            flags: if step == 0 {
                observation_flags::EPISODE_START
            } else {
                0
            },
            joints: [0.1 * t, -0.5 + t, 0.2, 0.3 - t, 0.5, 0.1, 0.4 + t, 0.0],
            ball: [0.2 - t, 1.5 - 3.0 * t, 1.0 + t],
            ..ObservationFrame::ZERO
        }
    };
    const STEPS: u64 = 12;
    let plain: Vec<CommandFrame> = (0..STEPS)
        .map(|step| simulator.ask(observation(step + 1, step)))
        .collect();
    let mut rehearsed = Vec::new();
    for step in 0..STEPS {
        let sequence = 100 + step;
        let answer = simulator.ask(ObservationFrame {
            sequence,
            flags: observation_flags::REHEARSAL,
            ..ObservationFrame::ZERO
        });
        assert_eq!(
            answer.flags,
            command_flags::REHEARSAL | command_flags::SAFE_COMMAND
        );
        assert_eq!(answer.velocities, SAFE_VELOCITIES);
        let command = simulator.ask(observation(sequence, step));
        assert_eq!(command.flags & command_flags::REHEARSAL, 0);
        rehearsed.push(command);
    }
    let bits = |commands: &[CommandFrame]| -> Vec<[u64; 8]> {
        commands
            .iter()
            .map(|c| c.velocities.map(f64::to_bits))
            .collect()
    };
    assert!(
        plain.iter().any(|c| c.velocities != SAFE_VELOCITIES),
        "the policy acts"
    );
    assert_eq!(bits(&plain), bits(&rehearsed));

    simulator.send(ObservationFrame {
        sequence: 200,
        flags: observation_flags::SHUTDOWN,
        ..ObservationFrame::ZERO
    });
    let (_, err) = policy.finish_ok();
    assert!(
        err.contains(&format!("({} answered", 2 * STEPS)) && err.contains("12 rehearsals answered"),
        "{err}"
    );
}

/// The simulator rehearses before each deadline it reaches in time (and the policy answers);
/// `--rehearsal-lead-us 0` turns it off; a lead that does not fit in the spin window is
/// refused. The deadline phase is calibrated (300 ms by default, `--phase-calibration-ms 0`
/// turns it off) and the report says where it put the deadlines.
#[test]
fn a_realtime_run_rehearses_before_deadlines_unless_turned_off() {
    let scratch = Scratch::new("rehearse-rt");
    let blob = scratch.new_blob("p.safetensors", 8);
    let on = play(&blob, &scratch.path_str("on.json"), &["--throws", "1"]);
    let phase = on.deadline_phase.expect("calibrated by default");
    assert_eq!(phase.calibration_ms, 300);
    assert!(phase.phase_us < 10_000.0, "{phase:?}");
    // Two per tick by default (200 and 20 us ahead), none for a tick woken too late.
    assert!(
        on.rehearsals > on.cycles,
        "{} ticks, {} rehearsals",
        on.cycles,
        on.rehearsals
    );
    assert!(on.rehearsals <= 2 * on.cycles);
    assert!(on.rehearsal_answers > 0 && on.rehearsal_answers <= on.rehearsals);
    let off = play(
        &blob,
        &scratch.path_str("off.json"),
        &[
            "--throws",
            "1",
            "--rehearsal-lead-us",
            "0",
            "--phase-calibration-ms",
            "0",
        ],
    );
    assert_eq!((off.rehearsals, off.rehearsal_answers), (0, 0));
    assert_eq!(off.deadline_phase, None);

    let out = Command::new(binary("rally"))
        .args([
            "play",
            "--policy",
            &blob,
            "--rehearsal-lead-us",
            "300",
            "--sim-spin-window-us",
            "300",
        ])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("--rehearsal-lead-us 300 must be shorter than --sim-spin-window-us 300"),
        "{err}"
    );
}

/// One seed scheme: `rally play --seed S` plays the throws `trainer eval --seed S`
/// evaluates, so the shipped policy's lockstep run and its offline evaluation agree throw
/// for throw (the same hits and successes), and another seed draws other throws.
#[test]
fn rally_play_and_trainer_eval_with_the_same_seed_play_the_same_throws() {
    const THROWS: u64 = 30;
    let scratch = Scratch::new("same-seed");
    let blob = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../policies/default.safetensors"
    );
    let played = |seed: &str, dist: &str| {
        let report = scratch.path_str(&format!("r{seed}-{dist}.json"));
        play(
            blob,
            &report,
            &[
                "--mode",
                "lockstep",
                "--seed",
                seed,
                "--dist",
                dist,
                "--throws",
                &THROWS.to_string(),
            ],
        )
    };
    let evaluated = |seed: &str, dist: &str| -> serde_json::Value {
        let out = rally_test_kit::output_ok(
            Command::new(binary("trainer"))
                .args(["eval", "--params", blob, "--dist", dist, "--seed", seed])
                .args(["--episodes", &THROWS.to_string(), "--json"]),
        );
        serde_json::from_slice(&out.stdout).expect("trainer eval --json")
    };
    let count = |rate: f64| (rate * THROWS as f64).round() as u64;
    let mut outcomes = Vec::new();
    // The same --dist values, the same throws (the backhand half and its start pose too).
    for (seed, dist) in [("9", "forehand"), ("123", "forehand"), ("9", "backhand")] {
        let report = played(seed, dist);
        let eval = evaluated(seed, dist);
        assert_eq!(report.throws, THROWS);
        let play_counts = (count(report.hit_rate), count(report.success_rate));
        let eval_counts = (
            count(eval["hit"].as_f64().unwrap()),
            count(eval["success"].as_f64().unwrap()),
        );
        assert_eq!(play_counts, eval_counts, "seed {seed} {dist}");
        outcomes.push(report.cycles);
    }
    // Different seeds or distributions, different throws (the episodes' lengths differ).
    assert_ne!(outcomes[0], outcomes[1]);
    assert_ne!(outcomes[0], outcomes[2]);
}
