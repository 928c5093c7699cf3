//! Recordings (`--record`, docs/RECORDING.md) with the real binaries: read back by the
//! official Python `mcap` reader (every channel, every tick, every JSON message valid against
//! its schema: tests/python/check_recording.py), replayed bit-identical after a lockstep and
//! after a realtime run, a changed policy reported at its first divergent tick, and files
//! that are not whole Rally recordings refused in one line with exit 2.
//!
//! Needs a python with the `mcap` and `jsonschema` packages: `RALLY_PYTHON` (default
//! `python3`; `.ci/run` points it at the venv trainer/python/ci.sh makes, which has them).

use std::path::Path;
use std::process::{Command, Output};

use rally_runtime::record::reader::Recording;
use rally_tests::*;
use serde_json::Value;

fn python() -> String {
    std::env::var("RALLY_PYTHON").unwrap_or_else(|_| "python3".into())
}

/// The Python reader's summary of `recording`; panics with its reason if a check failed.
fn check_in_python(recording: &Path) -> Value {
    let python = python();
    let has_mcap = Command::new(&python)
        .args(["-c", "import mcap, jsonschema"])
        .output()
        .is_ok_and(|o| o.status.success());
    assert!(
        has_mcap,
        "{python} cannot import mcap and jsonschema: run `bash trainer/python/ci.sh` and point RALLY_PYTHON at $RALLY_VENV/bin/python, or pip install mcap jsonschema"
    );
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/python/check_recording.py");
    let out = Command::new(&python)
        .arg(script)
        .arg(recording)
        .output()
        .expect("run the Python check");
    assert!(
        out.status.success(),
        "the Python reader refused {}: {}",
        recording.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("the check prints JSON")
}

fn rally(args: &[&str]) -> Output {
    Command::new(binary("rally"))
        .args(args)
        .output()
        .expect("run rally")
}

/// `rally play` with `--record`, its report.
fn stdout(out: &Output) -> String {
    String::from_utf8_lossy(&out.stdout).into_owned()
}

#[test]
fn a_lockstep_recording_reads_back_in_python_and_replays_bit_identical() {
    let scratch = Scratch::new("rec-lockstep");
    let blob = scratch.new_blob("p.safetensors", 1);
    let recording = scratch.path_str("run.mcap");
    let report = play_recorded(
        &blob,
        &scratch.path_str("r.json"),
        &recording,
        &["--mode", "lockstep", "--throws", "2", "--wait", "event"],
    );
    let summary = check_in_python(Path::new(&recording));
    assert_eq!(summary["cycles"], report.cycles);
    assert_eq!(summary["observations"], report.cycles);
    assert_eq!(summary["commands"], report.cycles, "{summary}");
    assert_eq!(summary["misses"], 0);
    assert_eq!(summary["dropped"], 0);
    assert_eq!(summary["mode"], "lockstep");
    assert_eq!(summary["attachments"][0][0], "p.safetensors");
    // "Opens in Foxglove": every /scene message is valid against Foxglove's published
    // SceneUpdate schema (tests/python/foxglove/), its objects closed to the fields Foxglove
    // names, and the check refuses a misspelt field, a string for a number and a list for a
    // colour.
    assert_eq!(
        summary["foxglove_scene_messages"], report.cycles,
        "{summary}"
    );
    assert_eq!(
        summary["foxglove_mutants_refused"].as_array().map(Vec::len),
        Some(3),
        "{summary}"
    );
    let recorded = report
        .recording
        .as_ref()
        .expect("the report names the recording");
    assert_eq!(recorded.dropped, 0);
    assert_eq!(recorded.bytes, std::fs::metadata(&recording).unwrap().len());

    let out = rally(&["replay", &recording]);
    assert!(out.status.success(), "{out:?}");
    let text = stdout(&out);
    assert!(
        text.contains(&format!("rally replay: {} commands", report.cycles))
            && text.contains("all bit-identical"),
        "{text}"
    );
    // Replayed with the recorded policy, found by its hash.
    let hash = report.policy_hash.as_deref().expect("a policy hash");
    assert!(text.contains(&format!("policy {hash}:")), "{text}");

    // The world re-simulated from the recorded seed and commands gives every observation.
    let out = rally(&["replay", "--world", &recording]);
    assert!(out.status.success(), "{out:?}");
    let text = stdout(&out);
    assert!(
        text.contains(&format!("world replay: {} observations", report.cycles))
            && text.contains("(lockstep run, 2 episodes re-simulated): all bit-identical"),
        "{text}"
    );

    // One observation changed by one bit (ball z of tick 40, in the frame and its JSON): the
    // re-simulation finds it there, with both values, and only it.
    let doctored = scratch.path_str("doctored.mcap");
    let out = Command::new(python())
        .arg(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/python/doctor_recording.py"
        ))
        .args([&recording, &doctored, "40"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{out:?}");
    let change: Value = serde_json::from_slice(&out.stdout).unwrap();
    let (old, new) = (
        change["old"].as_f64().unwrap(),
        change["new"].as_f64().unwrap(),
    );
    assert_ne!(old.to_bits(), new.to_bits());
    let out = rally(&["replay", "--world", &doctored]);
    assert_eq!(out.status.code(), Some(1), "{out:?}");
    let text = stdout(&out);
    assert!(
        text.contains(&format!(
            "1 of {} observations differ (lockstep run); first at tick 40, ball[2]: recorded {new:e}, re-simulated {old:e}",
            report.cycles
        )),
        "{text}"
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("diverged") && stderr.contains("at tick 40"),
        "{stderr}"
    );
}

#[test]
fn a_realtime_recording_with_misses_re_simulates_bit_identical() {
    let scratch = Scratch::new("rec-world-rt");
    let blob = scratch.new_blob("p.safetensors", 8);
    let recording = scratch.path_str("run.mcap");
    // No standby, and a 4 ms delay past the 2 ms deadline on ticks 30 to 60: at least those
    // ticks step the world with the safe command, which the recording shows as misses.
    let report = play_recorded(
        &blob,
        &scratch.path_str("r.json"),
        &recording,
        &[
            "--throws",
            "2",
            "--wait",
            "event",
            "--standby-after-us",
            "0",
            "--inject",
            "policy-delay=4ms,ticks=30..60",
        ],
    );
    assert!(report.deadline_misses >= 31, "{:?}", report.deadline_misses);
    let out = rally(&["replay", "--world", &recording]);
    assert!(out.status.success(), "{out:?}");
    let text = stdout(&out);
    assert!(
        text.contains(&format!("world replay: {} observations", report.cycles))
            && text.contains("(realtime run, 2 episodes re-simulated): all bit-identical"),
        "{text}"
    );
}

#[test]
fn a_realtime_recording_replays_bit_identical() {
    let scratch = Scratch::new("rec-realtime");
    let blob = scratch.new_blob("p.safetensors", 3);
    let recording = scratch.path_str("run.mcap");
    let report = play_recorded(
        &blob,
        &scratch.path_str("r.json"),
        &recording,
        &["--throws", "2", "--wait", "event"],
    );
    let summary = check_in_python(Path::new(&recording));
    assert_eq!(summary["mode"], "realtime");
    assert_eq!(summary["cycles"], report.cycles);
    // Every miss is in the recording with the cause the report gives it (checked in the
    // script when nothing was dropped).
    assert_eq!(summary["dropped"], 0, "{summary}");
    assert_eq!(summary["misses"], report.deadline_misses);
    let out = rally(&["replay", &recording]);
    assert!(out.status.success(), "{out:?}");
    let text = stdout(&out);
    assert!(
        text.contains(&format!(
            "rally replay: {} commands",
            summary["policy_commands"]
        )) && text.contains("(realtime run)")
            && text.contains("all bit-identical"),
        "{text} {summary}"
    );
}

/// A lockstep `rally play --record` on `instance` that runs until `during` returns, then is
/// stopped (SIGINT: the simulator finishes its report and the recording); its report.
fn play_recorded_until(
    blob: &str,
    report: &str,
    recording: &str,
    instance: &str,
    during: impl FnOnce(),
) -> rally_runtime::accounting::report::RunReport {
    let mut play = Proc::spawn(
        "rally",
        &[
            "play",
            "--policy",
            blob,
            "--report",
            report,
            "--record",
            recording,
            "--no-fifo",
            "--mode",
            "lockstep",
            "--throws",
            "1000000",
            "--wait",
            "event",
            "--instance",
            instance,
        ],
    );
    during();
    // SAFETY: kill with the pid of a child this test started and has not reaped.
    unsafe { libc::kill(play.pid(), libc::SIGINT) };
    play.finish_ok();
    read_report(report)
}

#[test]
fn a_lockstep_recording_with_two_parameter_swaps_replays_bit_identical() {
    let scratch = Scratch::new("rec-swaps");
    let start = scratch.new_blob("start.safetensors", 11);
    let swapped = [
        scratch.new_blob("second.safetensors", 12),
        scratch.new_blob("third.safetensors", 13),
    ];
    let recording = scratch.path_str("run.mcap");
    let instance = scratch.instance_name();
    let mut monitor = observation_monitor(&instance);
    let mut hashes = Vec::new();
    let report = play_recorded_until(
        &start,
        &scratch.path_str("r.json"),
        &recording,
        instance.as_str(),
        || {
            assert!(
                wait_for(GENEROUS, || monitor() >= 300),
                "the loop did not start"
            );
            for blob in &swapped {
                let before = monitor();
                let out = rally(&["publish", "--instance", instance.as_str(), "--params", blob]);
                assert!(out.status.success(), "{out:?}");
                hashes.push(stdout(&out));
                // A few hundred ticks under each blob.
                assert!(
                    wait_for(GENEROUS, || monitor() >= before + 300),
                    "the loop stopped"
                );
            }
        },
    );
    assert_eq!(report.param_swaps, 2, "{hashes:?}");
    let summary = check_in_python(Path::new(&recording));
    assert_eq!(summary["swaps"], 2, "{summary}");
    assert_eq!(summary["dropped"], 0);
    // Every accepted blob is in the file, by its hash, byte for byte.
    let read = Recording::open(Path::new(&recording)).unwrap();
    assert_eq!(read.swapped_blobs.len(), 2);
    for blob in &swapped {
        let bytes = std::fs::read(blob).unwrap();
        assert!(read.swapped_blobs.values().any(|b| *b == bytes), "{blob}");
    }
    assert_eq!(
        read.policy_blob.as_ref().map(|(name, _)| name.as_str()),
        Some("start.safetensors")
    );
    // The commands after each swap carry the new hash: without the swaps replayed they
    // would diverge from the first of them on.
    let out = rally(&["replay", &recording]);
    assert!(out.status.success(), "{out:?}");
    let text = stdout(&out);
    assert!(
        text.contains("2 recorded parameter swaps replayed") && text.contains("all bit-identical"),
        "{text}"
    );
    // The run's own copies are gone with it.
    let leftover = std::fs::read_dir(std::env::temp_dir())
        .unwrap()
        .filter_map(|e| e.ok())
        .any(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            name.starts_with("rally-swaps-") && name.ends_with(&format!("-{}", instance.as_str()))
        });
    assert!(!leftover, "the swap archive of {instance} was not removed");
}

#[test]
fn a_recording_without_its_swapped_blob_is_refused_in_one_line_with_exit_2() {
    // The processes started by hand, the simulator recording without --record-swaps-from
    // and the policy keeping no copies: the swap is recorded, its blob is not.
    let scratch = Scratch::new("rec-swap-missing");
    let start = scratch.new_blob("start.safetensors", 21);
    let swapped = scratch.new_blob("swapped.safetensors", 22);
    let recording = scratch.path_str("run.mcap");
    let report = scratch.path_str("r.json");
    let instance = scratch.instance_name();
    let mut monitor = observation_monitor(&instance);
    let mut policy = Proc::policy(&scratch, &start, &["--wait", "event"]);
    let mut sim = Proc::sim(
        &scratch,
        &report,
        &[
            "--mode",
            "lockstep",
            "--throws",
            "0",
            "--duration",
            "3s",
            "--record",
            &recording,
            "--record-policy",
            &start,
        ],
    );
    assert!(
        wait_for(GENEROUS, || monitor() >= 200),
        "the loop did not start"
    );
    let out = rally(&[
        "publish",
        "--instance",
        instance.as_str(),
        "--params",
        &swapped,
    ]);
    assert!(out.status.success(), "{out:?}");
    sim.finish_ok();
    policy.finish_ok();
    assert_eq!(read_report(&report).param_swaps, 1);
    assert!(
        Recording::open(Path::new(&recording))
            .unwrap()
            .swapped_blobs
            .is_empty()
    );
    let out = rally(&["replay", &recording]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert_eq!(stderr.lines().count(), 1, "{stderr}");
    assert!(
        stderr.contains("the commands swap to parameters")
            && stderr.contains("holds no blob of that hash"),
        "{stderr}"
    );
}

#[test]
fn a_changed_policy_is_reported_at_its_first_divergent_tick() {
    let scratch = Scratch::new("rec-diverge");
    let first = scratch.new_blob("a.safetensors", 5);
    let second = scratch.new_blob("b.safetensors", 6);
    let (a, b) = (scratch.path_str("a.mcap"), scratch.path_str("b.mcap"));
    for (blob, recording, report) in [(&first, &a, "a.json"), (&second, &b, "b.json")] {
        play_recorded(
            blob,
            &scratch.path_str(report),
            recording,
            &["--mode", "lockstep", "--throws", "1", "--seed", "9"],
        );
    }
    // The same seed in lockstep: both runs saw the same observations up to the first command
    // that differs, which is where replaying the first run with the second policy must
    // diverge, with these two values.
    let (a_run, b_run) = (
        Recording::open(Path::new(&a)).unwrap(),
        Recording::open(Path::new(&b)).unwrap(),
    );
    let (tick, joint, recorded, replayed) = a_run
        .commands
        .iter()
        .zip(&b_run.commands)
        .find_map(|(x, y)| {
            (0..8)
                .find(|&j| x.velocities[j].to_bits() != y.velocities[j].to_bits())
                .map(|j| (x.answers_sequence, j, x.velocities[j], y.velocities[j]))
        })
        .expect("two random policies differ somewhere");

    let out = rally(&["replay", &a, "--policy", &second]);
    assert_eq!(out.status.code(), Some(1), "{out:?}");
    let text = stdout(&out);
    assert!(
        text.contains(&format!(
            "first at tick {tick}, joint {joint} ({}): recorded {recorded:e}, replayed {replayed:e}",
            shm_schemas::robot::JOINT_NAMES[joint]
        )),
        "{text}"
    );
    assert!(
        text.contains(&format!("of {} commands differ", a_run.commands.len())),
        "{text}"
    );
    // And the first policy on its own recording is identical.
    let out = rally(&["replay", &a, "--policy", &first]);
    assert!(out.status.success(), "{out:?}");
}

#[test]
fn truncated_corrupt_and_foreign_files_are_refused_in_one_line_with_exit_2() {
    let scratch = Scratch::new("rec-bad");
    let blob = scratch.new_blob("p.safetensors", 7);
    let recording = scratch.path_str("run.mcap");
    play_recorded(
        &blob,
        &scratch.path_str("r.json"),
        &recording,
        &["--mode", "lockstep", "--throws", "1"],
    );
    let bytes = std::fs::read(&recording).unwrap();
    let write = |name: &str, data: &[u8]| {
        let path = scratch.path_str(name);
        std::fs::write(&path, data).unwrap();
        path
    };
    let truncated = write("truncated.mcap", &bytes[..bytes.len() / 2]);
    // A byte flipped in every chunk's compressed data (past the header and the first
    // records): the chunk CRCs or the decompression refuse it.
    let mut flipped = bytes.clone();
    for at in (bytes.len() / 4..bytes.len() * 3 / 4).step_by(997) {
        flipped[at] ^= 0x5a;
    }
    let corrupt = write("corrupt.mcap", &flipped);
    let not_mcap = write("text.mcap", b"not an mcap file\n");
    let empty = write("empty.mcap", b"");
    let foreign = scratch.path_str("foreign.mcap");
    let out = Command::new(python())
        .args([
            concat!(env!("CARGO_MANIFEST_DIR"), "/python/check_recording.py"),
            "--write-foreign",
            &foreign,
        ])
        .output()
        .unwrap();
    assert!(out.status.success(), "{out:?}");
    let missing = scratch.path_str("missing.mcap");
    for (path, expected) in [
        (&truncated, "is truncated"),
        (&corrupt, "is corrupt"),
        (&not_mcap, "is not an MCAP file"),
        (&empty, "is not an MCAP file"),
        (
            &foreign,
            "is not a Rally recording: its MCAP profile is \"ros2\"",
        ),
        (&missing, "cannot read the recording"),
    ] {
        let out = rally(&["replay", path]);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{path}: {stderr}");
        assert_eq!(stderr.lines().count(), 1, "{path}: {stderr}");
        assert!(
            stderr.starts_with("rally: ") && stderr.contains(expected),
            "{path}: {stderr}"
        );
    }
}
