//! The `trainer` binary: bad input gives exit code 2 and a one-line message; train, eval,
//! plot and resume work end to end on the real simulator.

#[path = "../lib/tests/common/mod.rs"]
mod common;
mod support;

use std::process::Command;

use common::scratch_dir as scratch;
use support::{SMALL, assert_bad_input, trainer, trainer_ok, write};

#[test]
fn bad_input_exits_2_with_one_line_naming_the_problem() {
    let dir = scratch("bad");
    let bad_sigma = write(
        &dir,
        "sigma.toml",
        &SMALL.replace("sigma = 0.03", "sigma = -0.1"),
    );
    let out = dir.join("run");
    let out = out.to_str().unwrap();
    assert_bad_input(
        &trainer(&["train", "--config", &bad_sigma, "--out", out]),
        "es.sigma: must be > 0, got -0.1",
    );
    let unknown = write(
        &dir,
        "unknown.toml",
        &SMALL.replace("[es]", "[es]\nsigmaa = 1"),
    );
    assert_bad_input(
        &trainer(&["train", "--config", &unknown, "--out", out]),
        "sigmaa",
    );
    assert_bad_input(
        &trainer(&["train", "--config", "/nonexistent.toml", "--out", out]),
        "/nonexistent.toml",
    );
    let good = write(&dir, "good.toml", SMALL);
    assert_bad_input(
        &trainer(&["train", "--config", &good, "--out", out, "--resume"]),
        "--resume",
    );
    let junk = write(&dir, "junk.safetensors", "not a blob");
    assert_bad_input(
        &trainer(&["eval", "--params", &junk, "--seed", "1"]),
        "junk.safetensors",
    );
    // Argument errors come from clap, also with exit code 2.
    let out = trainer(&[
        "eval", "--params", &junk, "--seed", "1", "--dist", "sideways",
    ]);
    assert_eq!(out.status.code(), Some(2));
    assert_bad_input(&trainer(&["plot", dir.to_str().unwrap()]), "metrics.jsonl");
}

#[test]
fn train_resume_eval_and_plot_end_to_end() {
    let dir = scratch("e2e");
    let config = write(&dir, "small.toml", SMALL);
    let run = dir.join("run");
    let run_s = run.to_str().unwrap();
    trainer_ok(&[
        "train",
        "--config",
        &config,
        "--out",
        run_s,
        "--updates",
        "2",
    ]);
    let resumed = trainer_ok(&["train", "--config", &config, "--out", run_s, "--resume"]);
    let stdout = String::from_utf8_lossy(&resumed.stdout);
    assert!(stdout.contains("finished: 4 updates"), "{stdout}");

    let params = run.join("checkpoints/latest.safetensors");
    let params = params.to_str().unwrap();
    let eval = |threads: &str| {
        let out = trainer_ok(&[
            "eval",
            "--params",
            params,
            "--dist",
            "full",
            "--episodes",
            "40",
            "--seed",
            "9",
            "--json",
            "--threads",
            threads,
        ]);
        serde_json::from_slice::<serde_json::Value>(&out.stdout).unwrap()
    };
    let json = eval("1");
    for key in [
        "success",
        "hit",
        "jerk",
        "accel",
        "vel",
        "joint_range",
        "success_forehand",
        "hit_forehand",
        "success_backhand",
        "hit_backhand",
    ] {
        assert!(json.get(key).is_some(), "missing {key} in {json}");
    }
    let hit = json["hit"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&hit));
    assert!(json["vel"].as_f64().unwrap() > 0.0, "the arm moves");
    assert_eq!(json["episodes"], 40);
    assert_eq!(
        eval("2"),
        json,
        "evaluation is deterministic and thread-independent"
    );

    assert_eq!(json["action_filter_hz"], serde_json::Value::Null);
    let filtered = |hz: &str| {
        let out = trainer_ok(&[
            "eval",
            "--params",
            params,
            "--dist",
            "full",
            "--episodes",
            "40",
            "--seed",
            "9",
            "--json",
            "--action-filter-hz",
            hz,
        ]);
        serde_json::from_slice::<serde_json::Value>(&out.stdout).unwrap()
    };
    let at_3_hz = filtered("3");
    assert_eq!(at_3_hz["action_filter_hz"], 3.0);
    assert_ne!(
        at_3_hz["accel"], json["accel"],
        "a 3 Hz filter on the actions changes the motion"
    );
    assert_eq!(filtered("0"), json, "cutoff 0 evaluates without a filter");
    assert_bad_input(
        &trainer(&[
            "eval",
            "--params",
            params,
            "--seed",
            "9",
            "--action-filter-hz",
            "80",
        ]),
        "--action-filter-hz",
    );

    let table = trainer_ok(&[
        "eval",
        "--params",
        params,
        "--episodes",
        "20",
        "--seed",
        "9",
    ]);
    let table = String::from_utf8_lossy(&table.stdout);
    assert!(table.contains("S-F") && table.contains("H-B"), "{table}");

    trainer_ok(&["plot", run_s]);
    assert!(
        std::fs::read_to_string(run.join("curves.svg"))
            .unwrap()
            .starts_with("<svg")
    );
}

#[test]
fn a_publish_timeout_that_does_not_fit_is_refused() {
    for timeout in ["1e300", "NaN", "0"] {
        assert_bad_input(
            &trainer(&[
                "publish",
                "--params",
                "p.safetensors",
                "--instance",
                "x",
                "--timeout-s",
                timeout,
            ]),
            "--timeout-s must be positive and at most 3600 seconds",
        );
    }
}

#[test]
fn a_thread_count_that_cannot_be_started_is_refused() {
    let dir = scratch("threads");
    let config = write(&dir, "small.toml", SMALL);
    let out = dir.join("run");
    let out = out.to_str().unwrap();
    let junk = write(&dir, "junk.safetensors", "not a blob");
    for args in [
        vec![
            "eval",
            "--params",
            &junk,
            "--seed",
            "1",
            "--threads",
            "100000",
        ],
        vec![
            "train",
            "--config",
            &config,
            "--out",
            out,
            "--threads",
            "100000",
        ],
        vec!["bench", "--seconds", "1", "--threads", "100000"],
    ] {
        assert_bad_input(
            &trainer(&args),
            "--threads must be at most 256 (0 = one per core), got 100000",
        );
    }
    assert!(!dir.join("run").exists(), "nothing was started");
    let many = write(
        &dir,
        "many.toml",
        &SMALL.replace("threads = 2", "threads = 100000"),
    );
    assert_bad_input(
        &trainer(&["train", "--config", &many, "--out", out]),
        "training.threads: must be at most 256",
    );
    assert_bad_input(
        &trainer(&[
            "train",
            "--config",
            &config,
            "--out",
            out,
            "--updates",
            "18446744073709551615",
        ]),
        "--updates must be at most 100000000",
    );
}

#[test]
fn an_experiment_whose_counts_cannot_be_allocated_is_refused() {
    let dir = scratch("counts");
    let out = dir.join("run");
    let out = out.to_str().unwrap();
    for (from, to, expected) in [
        (
            "directions = 4",
            "directions = 4000000000000",
            "es.directions: must be in 1..=100000, got 4000000000000",
        ),
        (
            "check_episodes = 8",
            "check_episodes = 4000000000",
            "training.check_episodes: must be in 1..=1000000",
        ),
    ] {
        let config = write(&dir, "huge.toml", &SMALL.replace(from, to));
        assert_bad_input(
            &trainer(&["train", "--config", &config, "--out", out]),
            expected,
        );
    }
}

#[test]
fn bench_seconds_are_capped_like_the_simulator_s() {
    for seconds in ["1e300", "3601", "NaN", "0"] {
        assert_bad_input(
            &trainer(&["bench", "--seconds", seconds]),
            "--seconds must be in (0, 3600]",
        );
    }
}

#[test]
fn argument_errors_name_the_argument_on_one_line() {
    let out = trainer(&["eval"]);
    assert_bad_input(
        &out,
        "the following required arguments were not provided: --params <PARAMS> --seed <SEED>",
    );
    assert!(String::from_utf8_lossy(&out.stderr).starts_with("trainer: "));
    assert_bad_input(
        &trainer(&["eval", "--params", "p", "--seed", "1", "--dist", "sideways"]),
        "'--dist <DIST>'",
    );
    assert_bad_input(
        &trainer(&["frobnicate"]),
        "unrecognized subcommand 'frobnicate'",
    );
    assert_bad_input(&trainer(&[]), "a subcommand is required");
}

#[test]
fn a_hierarchical_blob_is_evaluated_and_a_closed_stdout_is_not_a_panic() {
    let dir = scratch("trainer-hierarchical");
    let blob = dir.join("h.safetensors");
    let shipped = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../policies/default.safetensors"
    );
    // The hierarchical blob of the shipped network twice (policy-process combine writes the
    // same bytes; this test binary links the library, not that binary).
    let forehand = rally_policy::load(shipped).unwrap();
    rally_policy::HierarchicalParams {
        forehand: forehand.clone(),
        backhand: forehand,
        rule: rally_policy::SelectionRule::default(),
    }
    .save(&blob)
    .unwrap();
    let blob = blob.to_str().unwrap();
    let args = [
        "eval",
        "--params",
        blob,
        "--dist",
        "full",
        "--episodes",
        "50",
        "--seed",
        "3",
        "--threads",
        "1",
    ];
    let output = trainer_ok(&args);
    let text = String::from_utf8(output.stdout).unwrap();
    assert!(text.contains("hierarchical: forehand cnn"), "{text}");
    assert!(text.contains("strokes:"), "{text}");
    let output = trainer(&[&args[..], &["--action-filter-hz", "3"]].concat());
    assert_bad_input(
        &output,
        "--action-filter-hz applies to single-network blobs",
    );
    // Standard output closed before the report is written (`trainer eval | head -0`).
    let mut child = Command::new(env!("CARGO_BIN_EXE_trainer"))
        .args(args)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    let output = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        output.status.success() && !stderr.contains("panicked"),
        "{stderr}"
    );
}

/// A trainer built without MPI that an MPI launcher started as one of several ranks would
/// run that many copies of the job into one run directory: it refuses, rank 0 saying why
/// (the launcher's environment is all it looks at, so no launcher is needed here).
#[cfg(not(feature = "mpi"))]
#[test]
fn a_build_without_mpi_refuses_to_run_as_one_of_several_ranks() {
    let dir = scratch("no-mpi");
    let config = write(&dir, "small.toml", SMALL);
    let out = dir.join("run");
    for rank in ["0", "1"] {
        let output = Command::new(env!("CARGO_BIN_EXE_trainer"))
            .args(["train", "--config", &config, "--out"])
            .arg(&out)
            .env("OMPI_COMM_WORLD_SIZE", "2")
            .env("OMPI_COMM_WORLD_RANK", rank)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert_eq!(output.status.code(), Some(2), "rank {rank}: {stderr}");
        if rank == "0" {
            assert!(stderr.contains("built without MPI"), "{stderr}");
        } else {
            assert!(stderr.is_empty(), "{stderr}");
        }
    }
    assert!(!out.exists());
}
