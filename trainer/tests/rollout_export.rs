//! `trainer rollout`: the CSV holds the episodes `trainer eval` runs for the same seed (its
//! figures recomputed from the rows equal the evaluation's), bad arguments exit 2 with one
//! line, and checkpoints refuse a robot model other than their own.

#[path = "../lib/tests/common/mod.rs"]
mod common;
mod support;

use std::collections::BTreeMap;

use common::scratch_dir as scratch;
use support::{SMALL, assert_bad_input, trainer, trainer_ok as ok};

/// A copy of the shipped blob (the one policy every checkout has; on today's robot it
/// moves, hits now and then and touches the ball with its links).
fn shipped_policy(dir: &std::path::Path) -> String {
    let path = dir.join("policy.safetensors");
    let shipped = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../policies/default.safetensors"
    );
    std::fs::copy(shipped, &path).unwrap();
    path.to_str().unwrap().to_string()
}

struct Row {
    episode: usize,
    v: [f64; 8],
    q: [f64; 8],
    events: String,
}

fn rows(csv: &str) -> Vec<Row> {
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert_eq!(header.len(), 3 + 24 + 4, "{header:?}");
    assert_eq!(header[3], "q_axis_x");
    assert_eq!(header[11], "v_axis_x");
    assert_eq!(header[19], "cmd_axis_x");
    lines
        .map(|line| {
            let cells: Vec<&str> = line.split(',').collect();
            let number = |i: usize| cells[i].parse::<f64>().unwrap();
            Row {
                episode: cells[0].parse().unwrap(),
                q: std::array::from_fn(|j| number(3 + j)),
                v: std::array::from_fn(|j| number(11 + j)),
                events: cells[30].to_string(),
            }
        })
        .collect()
}

#[test]
fn the_exported_episodes_are_the_evaluations_episodes() {
    let dir = scratch("export");
    let params = shipped_policy(&dir);
    let csv = dir.join("episodes.csv");
    let csv_s = csv.to_str().unwrap();
    let common = ["--dist", "forehand", "--episodes", "60", "--seed", "77"];
    let mut args = vec!["rollout", "--params", &params, "--output", csv_s];
    args.extend(common);
    ok(&args);
    let mut eval_args = vec!["eval", "--params", &params, "--json", "--threads", "2"];
    eval_args.extend(common);
    let eval: serde_json::Value = serde_json::from_slice(&ok(&eval_args).stdout).unwrap();

    let rows = rows(&std::fs::read_to_string(&csv).unwrap());
    let mut episodes: BTreeMap<usize, Vec<&Row>> = BTreeMap::new();
    for row in &rows {
        episodes.entry(row.episode).or_default().push(row);
    }
    assert_eq!(episodes.len(), 60);
    // Hit rate and the paper's V, A, J (per step the max over joints; J in its calibrated
    // reading |da| per step) recomputed from the rows.
    let (mut hits, mut v_sum, mut a_sum, mut j_sum) = (0usize, 0.0, 0.0, 0.0);
    let mut low = [f64::INFINITY; 8];
    let mut high = [f64::NEG_INFINITY; 8];
    for steps in episodes.values() {
        hits += usize::from(steps.iter().any(|r| r.events.contains("paddle")));
        let n = steps.len();
        let max_abs = |x: [f64; 8]| x.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let v: f64 = steps.iter().map(|r| max_abs(r.v)).sum::<f64>() / n as f64;
        let a: f64 = (1..n)
            .map(|t| {
                max_abs(std::array::from_fn(|j| {
                    (steps[t].v[j] - steps[t - 1].v[j]) / 0.01
                }))
            })
            .sum::<f64>()
            / (n - 1) as f64;
        let jerk: f64 = (2..n)
            .map(|t| {
                max_abs(std::array::from_fn(|j| {
                    (steps[t].v[j] - 2.0 * steps[t - 1].v[j] + steps[t - 2].v[j]) / 0.01
                }))
            })
            .sum::<f64>()
            / (n - 2) as f64;
        v_sum += v;
        a_sum += a;
        j_sum += jerk;
        for row in steps {
            for j in 0..8 {
                low[j] = low[j].min(row.q[j]);
                high[j] = high[j].max(row.q[j]);
            }
        }
    }
    let close = |key: &str, ours: f64| {
        let theirs = eval[key].as_f64().unwrap();
        assert!(
            (ours - theirs).abs() <= 1e-9 * theirs.abs().max(1.0),
            "{key}: rows give {ours}, eval {theirs}"
        );
    };
    close("hit", hits as f64 / 60.0);
    close("vel", v_sum / 60.0);
    close("accel", a_sum / 60.0);
    close("jerk", j_sum / 60.0);
    close("joint_range", (0..8).map(|j| high[j] - low[j]).sum());
    assert_eq!(eval["robot_model"].as_str().unwrap().split(';').count(), 2);
    assert!(eval["max_accel_ratio"].as_f64().unwrap() <= 1.0 + 1e-12);
    // The same seed gives the same rows.
    let again = dir.join("again.csv");
    let mut args = vec![
        "rollout",
        "--params",
        &params,
        "--output",
        again.to_str().unwrap(),
    ];
    args.extend(common);
    ok(&args);
    assert_eq!(std::fs::read(&csv).unwrap(), std::fs::read(&again).unwrap());
}

#[test]
fn bad_rollout_arguments_exit_2_with_one_line() {
    let dir = scratch("export-bad");
    let params = shipped_policy(&dir);
    let out = dir.join("x.csv");
    let out = out.to_str().unwrap();
    let base = [
        "rollout", "--params", &params, "--seed", "1", "--output", out,
    ];
    let with = |extra: &[&str]| {
        let mut args: Vec<&str> = base.to_vec();
        args.extend(extra);
        trainer(&args)
    };
    assert_bad_input(&with(&["--episodes", "0"]), "--episodes");
    assert_bad_input(&with(&["--episodes", "99999999999"]), "--episodes");
    assert_bad_input(
        &trainer(&[
            "rollout",
            "--params",
            "/nonexistent.safetensors",
            "--seed",
            "1",
            "--episodes",
            "1",
            "--output",
            out,
        ]),
        "/nonexistent.safetensors",
    );
    assert_bad_input(
        &trainer(&[
            "rollout",
            "--params",
            &params,
            "--seed",
            "1",
            "--episodes",
            "1",
            "--output",
            "/nonexistent-dir/x.csv",
        ]),
        "--output",
    );
    let missing = trainer(&["rollout", "--params", &params, "--seed", "1"]);
    assert_eq!(missing.status.code(), Some(2));
}

#[test]
fn a_checkpoint_refuses_to_resume_under_another_robot_model() {
    let dir = scratch("robot-model");
    let servo = dir.join("servo.toml");
    std::fs::write(&servo, SMALL).unwrap();
    let kinematic = dir.join("kinematic.toml");
    std::fs::write(
        &kinematic,
        SMALL.replace(
            "[policy]",
            "[simulator]\nmotor = { model = \"kinematic\" }\nball_arm_contact = false\n\n[policy]",
        ),
    )
    .unwrap();
    let run = dir.join("run");
    let run = run.to_str().unwrap();
    let servo = servo.to_str().unwrap();
    let kinematic = kinematic.to_str().unwrap();
    ok(&["train", "--config", servo, "--out", run, "--updates", "1"]);
    let latest = std::fs::read_to_string(dir.join("run/checkpoints/latest.json")).unwrap();
    assert!(latest.contains("\"robot_model\":\"motor servo"), "{latest}");
    assert_bad_input(
        &trainer(&["train", "--config", kinematic, "--out", run, "--resume"]),
        "robot model",
    );
    ok(&["train", "--config", servo, "--out", run, "--resume"]);
    // A first-release checkpoint (no robot model) resumes only on the first releases' robot.
    let old = latest.replace(
        &format!(
            ",\"robot_model\":{}",
            serde_json::to_string(
                &serde_json::from_str::<serde_json::Value>(&latest).unwrap()["robot_model"]
            )
            .unwrap()
        ),
        "",
    );
    assert!(!old.contains("robot_model"));
    std::fs::write(dir.join("run/checkpoints/latest.json"), old).unwrap();
    let refused = trainer(&["train", "--config", servo, "--out", run, "--resume"]);
    assert_bad_input(&refused, "first releases");
    let stdout = ok(&["train", "--config", kinematic, "--out", run, "--resume"]);
    assert!(String::from_utf8_lossy(&stdout.stdout).contains("finished"));
}
