//! `trainer` over real MPI processes (`--features mpi`, Open MPI's `mpirun`, run by
//! .ci/run): results do not depend on the rank count (1 process, `mpirun -n 1`, 2, 3
//! oversubscribed on two cores), a resume on another rank count continues bit for bit, a
//! killed or hung rank ends the job naming it within a bounded time, and ranks that
//! loaded different experiment files are refused.
#![cfg(feature = "mpi")]

#[path = "../lib/tests/common/mod.rs"]
mod common;
mod support;

use std::path::Path;
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use common::scratch_dir as scratch;
use support::write;

const TRAINER: &str = env!("CARGO_BIN_EXE_trainer");

/// Two stages (the change at update 3), checks every 2 updates, 7 directions (shares of
/// 3/4, 2/2/3 over 2 and 3 ranks).
const SMALL: &str = r#"
name = "small"
seed = 7

[policy]
architecture = { kind = "cnn", channels = [8, 12, 8], gated = [true, true, false] }
init_scale = 0.5
observation_clip = 5.0

[es]
directions = 7
sigma = 0.03
repeats = 2
top_directions = 5
shaping = "standardize"
state_normalization = true
optimizer = { kind = "adam", learning_rate = 0.02 }

[training]
updates = 6
threads = 1
checkpoint_every = 2
check_every = 2
check_episodes = 5

[[stages]]
name = "a"
ball = "forehand"
end = { updates = 3 }
rewards = { st = 1.0, dtr = 0.3, ic = 0.2 }

[[stages]]
name = "b"
ball = "forehand"
rewards = { st = 1.0, dtr = 1.0, v = 0.1 }
"#;

/// `mpirun -n N` as CI runs it: as root it needs --allow-run-as-root, and 3 ranks on 2
/// cores need --oversubscribe.
fn mpirun(ranks: usize) -> Command {
    let mut command = Command::new("mpirun");
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } == 0 {
        command.arg("--allow-run-as-root");
    }
    command
        .args(["--oversubscribe", "-n", &ranks.to_string()])
        .env("OMPI_MCA_btl_vader_single_copy_mechanism", "none");
    command
}

/// Waits for `child` at most `limit`, killing it and failing past that.
fn finish(mut child: Child, limit: Duration, what: &str) -> (Output, Duration) {
    let started = Instant::now();
    loop {
        if child.try_wait().unwrap().is_some() {
            return (child.wait_with_output().unwrap(), started.elapsed());
        }
        if started.elapsed() > limit {
            let _ = child.kill();
            let output = child.wait_with_output().unwrap();
            panic!(
                "{what} still running after {limit:?}: {}",
                String::from_utf8_lossy(&output.stderr)
            );
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn run(mut command: Command, what: &str) -> Output {
    let child = command
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("mpirun and trainer start");
    let (output, _) = finish(child, Duration::from_secs(120), what);
    assert!(
        output.status.success(),
        "{what}: {}{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    output
}

/// `trainer train` alone (ranks 0) or under `mpirun -n ranks`.
fn train(ranks: usize, config: &str, out: &Path, extra: &[&str]) -> Output {
    let mut command = if ranks == 0 {
        Command::new(TRAINER)
    } else {
        let mut c = mpirun(ranks);
        c.arg(TRAINER);
        c
    };
    command
        .args(["train", "--config", config, "--out"])
        .arg(out)
        .args(extra);
    run(command, &format!("train on {ranks} ranks {extra:?}"))
}

/// Everything a run decides: the checkpoint without its wall time, the policy blobs, the
/// metrics without their timings.
fn results(run: &Path) -> (serde_json::Value, Vec<u8>, Vec<u8>, Vec<serde_json::Value>) {
    let mut checkpoint: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(run.join("checkpoints/latest.json")).unwrap(),
    )
    .unwrap();
    checkpoint["wall_s"] = 0.into();
    let metrics = std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|line| {
            let mut m: serde_json::Value = serde_json::from_str(line).unwrap();
            m["wall_s"] = 0.into();
            m["episodes_per_s"] = 0.into();
            m
        })
        .collect();
    (
        checkpoint,
        std::fs::read(run.join("checkpoints/latest.safetensors")).unwrap(),
        std::fs::read(run.join("best.safetensors")).unwrap(),
        metrics,
    )
}

#[test]
fn results_do_not_depend_on_the_rank_count() {
    let dir = scratch("mpi-ranks");
    let config = write(&dir, "small.toml", SMALL);
    train(0, &config, &dir.join("alone"), &[]);
    let reference = results(&dir.join("alone"));
    assert_eq!(reference.0["stage"], 1, "the run crosses its stage change");
    assert_eq!(reference.3.len(), 6);
    for ranks in [1, 2, 3] {
        let out = dir.join(format!("ranks-{ranks}"));
        let output = train(ranks, &config, &out, &[]);
        assert!(
            results(&out) == reference,
            "{ranks} ranks differ from one process"
        );
        let stdout = String::from_utf8_lossy(&output.stdout);
        assert!(stdout.contains("finished: 6 updates"), "{stdout}");
        if ranks > 1 {
            assert!(stdout.contains(&format!("over {ranks} ranks")), "{stdout}");
        }
    }
}

#[test]
fn a_resume_on_another_rank_count_continues_bit_identically() {
    let dir = scratch("mpi-resume");
    let config = write(&dir, "small.toml", SMALL);
    train(0, &config, &dir.join("alone"), &[]);
    let split = dir.join("split");
    train(2, &config, &split, &["--updates", "3"]);
    train(3, &config, &split, &["--resume", "--updates", "2"]);
    train(1, &config, &split, &["--resume"]);
    assert!(results(&split) == results(&dir.join("alone")));
}

#[test]
fn an_evaluation_over_ranks_reports_what_one_process_does() {
    let dir = scratch("mpi-eval");
    let config = write(&dir, "small.toml", SMALL);
    train(0, &config, &dir.join("run"), &[]);
    let policy = dir.join("run/best.safetensors");
    let args = |c: &mut Command| {
        c.args(["eval", "--params"]).arg(&policy).args([
            "--episodes",
            "41",
            "--seed",
            "3",
            "--json",
            "--threads",
            "1",
        ]);
    };
    let mut alone = Command::new(TRAINER);
    args(&mut alone);
    let alone = run(alone, "eval alone");
    let mut spread = mpirun(3);
    spread.arg(TRAINER);
    args(&mut spread);
    let spread = run(spread, "eval on 3 ranks");
    assert_eq!(
        String::from_utf8_lossy(&spread.stdout),
        String::from_utf8_lossy(&alone.stdout)
    );
}

#[test]
fn a_suite_over_ranks_finishes_as_one_process_does() {
    let dir = scratch("mpi-suite");
    let folder = dir.join("suite");
    std::fs::create_dir_all(&folder).unwrap();
    write(
        &folder,
        "small.toml",
        &SMALL.replace("updates = 6", "updates = 3"),
    );
    let suite = |ranks: usize, runs: &str| {
        let mut command = if ranks == 0 {
            Command::new(TRAINER)
        } else {
            let mut c = mpirun(ranks);
            c.arg(TRAINER);
            c
        };
        command
            .args(["suite", "run"])
            .arg(&folder)
            .args(["--seeds", "2", "--threads", "1", "--runs"])
            .arg(dir.join(runs));
        run(command, &format!("suite run on {ranks} ranks"))
    };
    suite(0, "alone");
    suite(2, "ranks");
    for seed in 0..2 {
        let of = |runs: &str| {
            std::fs::read(dir.join(format!("{runs}/small/seed-{seed}/final.safetensors"))).unwrap()
        };
        assert!(of("alone") == of("ranks"), "seed {seed}");
    }
}

#[test]
fn ranks_that_loaded_different_experiments_are_refused() {
    let dir = scratch("mpi-mismatch");
    let config = write(&dir, "small.toml", SMALL);
    let other = write(
        &dir,
        "other.toml",
        &SMALL.replace("sigma = 0.03", "sigma = 0.02"),
    );
    let out = dir.join("run");
    // MPMD: ranks 0-1 load one file, rank 2 the other.
    let mut command = mpirun(2);
    command
        .args([TRAINER, "train", "--config", &config, "--out"])
        .arg(&out)
        .args([
            ":", "-n", "1", TRAINER, "train", "--config", &other, "--out",
        ])
        .arg(&out)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    let (output, _) = finish(
        command.spawn().unwrap(),
        Duration::from_secs(60),
        "mismatch",
    );
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success());
    assert!(
        stderr.contains("trainer: the experiment differs between ranks: rank 2 loaded another"),
        "{stderr}"
    );
    assert!(!out.join("checkpoints/latest.json").exists());
}

/// The rank `rank` process of the `mpirun` with pid `mpirun` (Open MPI starts the ranks
/// of one node as its children, each with OMPI_COMM_WORLD_RANK in its environment).
fn rank_pid(mpirun: u32, rank: usize) -> Option<i32> {
    let wanted = format!("OMPI_COMM_WORLD_RANK={rank}");
    for entry in std::fs::read_dir("/proc").ok()?.flatten() {
        let Ok(pid) = entry.file_name().to_string_lossy().parse::<i32>() else {
            continue;
        };
        let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
            continue;
        };
        // pid (comm) state ppid ...: comm may hold spaces, so split after its ')'.
        let after = &stat[stat.rfind(')').unwrap_or(0) + 1..];
        let ppid: Option<u32> = after.split_whitespace().nth(1).and_then(|p| p.parse().ok());
        if ppid != Some(mpirun) {
            continue;
        }
        let Ok(environ) = std::fs::read(format!("/proc/{pid}/environ")) else {
            continue;
        };
        if environ
            .split(|&b| b == 0)
            .any(|var| var == wanted.as_bytes())
        {
            return Some(pid);
        }
    }
    None
}

/// Starts a long run on 3 ranks, waits until it has logged two updates, sends `signal` to
/// rank `rank`, and returns how the job ended and how long that took after the signal.
fn signal_a_rank(name: &str, rank: usize, signal: i32, timeout_s: &str) -> (Output, Duration) {
    let dir = scratch(name);
    let config = write(
        &dir,
        "long.toml",
        &SMALL.replace("updates = 6", "updates = 100000"),
    );
    let out = dir.join("run");
    let mut command = mpirun(3);
    command
        .args([
            "-x",
            "RALLY_MPI_TIMEOUT_S",
            TRAINER,
            "train",
            "--config",
            &config,
            "--out",
        ])
        .arg(&out)
        .env("RALLY_MPI_TIMEOUT_S", timeout_s)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    let mut child = command.spawn().unwrap();
    let started = Instant::now();
    let metrics = out.join("metrics.jsonl");
    while std::fs::read_to_string(&metrics).map_or(0, |t| t.lines().count()) < 2 {
        if started.elapsed() > Duration::from_secs(60) || child.try_wait().unwrap().is_some() {
            let _ = child.kill();
            let output = child.wait_with_output().unwrap();
            panic!(
                "the run did not start: {}",
                String::from_utf8_lossy(&output.stderr)
            );
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let pid = rank_pid(child.id(), rank).expect("rank process found");
    // SAFETY: kill(2) on a process this test started (a child of its mpirun).
    assert_eq!(unsafe { libc::kill(pid, signal) }, 0);
    finish(child, Duration::from_secs(60), name)
}

#[test]
fn a_killed_rank_ends_the_job_naming_it() {
    let (output, took) = signal_a_rank("mpi-killed", 1, libc::SIGKILL, "300");
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success());
    assert!(
        stderr.contains("process rank 1") && stderr.contains("signal 9"),
        "{stderr}"
    );
    assert!(took < Duration::from_secs(20), "took {took:?}");
}

#[test]
fn a_hung_rank_ends_the_job_naming_it_within_the_limit() {
    // Stopped, not dead: MPI cannot tell, only the time limit can.
    let (output, took) = signal_a_rank("mpi-hung", 2, libc::SIGSTOP, "3");
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success());
    assert!(
        stderr.contains("trainer: rank 0: rank 2 ") && stderr.contains("(hung or dead"),
        "{stderr}"
    );
    // A 3 s limit, at most 3 s more for the pings, and the launcher's teardown.
    assert!(took < Duration::from_secs(20), "took {took:?}");
}
