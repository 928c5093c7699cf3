//! `trainer rollout`: the CSV holds the episodes `trainer eval` runs for the same seed (its
//! figures recomputed from the rows equal the evaluation's), the `--view-html` page holds the
//! same steps and draws in headless Chromium (which the test needs: `.ci/run` installs it),
//! bad arguments exit 2 with one line, and checkpoints refuse a robot model other than
//! their own.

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
    ball: [f64; 3],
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
                ball: std::array::from_fn(|k| number(27 + k)),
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
fn the_view_page_holds_the_csvs_steps_and_draws_in_headless_chromium() {
    let dir = scratch("export-view");
    let params = shipped_policy(&dir);
    let (csv, page) = (dir.join("episodes.csv"), dir.join("episodes.html"));
    let common = ["--episodes", "4", "--seed", "5"];
    let mut args = vec!["rollout", "--params", &params];
    args.extend(common);
    args.extend([
        "--output",
        csv.to_str().unwrap(),
        "--view-html",
        page.to_str().unwrap(),
    ]);
    let out = ok(&args);
    let said = String::from_utf8_lossy(&out.stdout);
    assert!(
        said.contains(" ticks, ") && said.contains(" and "),
        "{said}"
    );
    let rows = rows(&std::fs::read_to_string(&csv).unwrap());
    let html = std::fs::read_to_string(&page).unwrap();
    let data = rally_view::embedded_data(&html).unwrap();
    // One tick per row: the same episodes, the same ball.
    assert_eq!(data["ticks"], rows.len());
    let episodes = rally_view::decode_f64s(&data, "episode").unwrap();
    assert!(
        rows.iter()
            .zip(&episodes)
            .all(|(r, &e)| r.episode as f64 == e)
    );
    let tracks = data["tracks"].as_array().unwrap().len();
    assert_eq!(tracks, 7, "the ball, five links, the paddle");
    let samples = rally_view::decode_f32s(&data, "samples").unwrap();
    for (index, row) in rows.iter().enumerate() {
        let ball = &samples[index * tracks * 6..][..3];
        assert!(
            (0..3).all(|k| ball[k] == row.ball[k] as f32),
            "step {index}: {ball:?} {:?}",
            row.ball
        );
    }
    // A hit mark where a row has the paddle event, a ball mark for each other event, and no
    // latency: a rollout has none.
    let marks = data["marks"].as_array().unwrap();
    let hits: Vec<u64> = marks
        .iter()
        .filter(|m| m[1] == "hit")
        .map(|m| m[0].as_u64().unwrap())
        .collect();
    let paddle_rows: Vec<u64> = (0..rows.len() as u64)
        .filter(|&i| rows[i as usize].events.contains("paddle"))
        .collect();
    assert_eq!(hits, paddle_rows);
    let events: usize = rows
        .iter()
        .filter(|r| !r.events.is_empty())
        .map(|r| r.events.split('|').count())
        .sum();
    assert_eq!(marks.len(), events);
    assert!(
        rally_view::decode_f32s(&data, "latency_us")
            .unwrap()
            .iter()
            .all(|v| v.is_nan())
    );
    // The page alone (no CSV) is the same page.
    let alone = dir.join("alone.html");
    let mut args = vec!["rollout", "--params", &params];
    args.extend(common);
    args.extend(["--view-html", alone.to_str().unwrap()]);
    ok(&args);
    assert_eq!(std::fs::read(&alone).unwrap(), html.as_bytes());

    let result: serde_json::Value = serde_json::from_str(&rally_test_kit::chromium_selftest(
        &page,
        &dir.join("chromium"),
    ))
    .unwrap();
    assert_eq!(result["errors"], serde_json::json!([]), "{result}");
    assert_eq!(result["ticks"], rows.len(), "{result}");
    let pixels = result["first"]["pixels"].as_f64().unwrap();
    assert!(
        result["first"]["drawn"].as_f64().unwrap() > 0.01 * pixels,
        "{result}"
    );
    assert_eq!(result["changed"], true, "{result}");
    // Play, pressed at the first tick, moves the picture on.
    assert!(result["played_to"].as_u64().unwrap() > 0, "{result}");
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
    let page = |path: &str, episodes: &str| {
        trainer(&[
            "rollout",
            "--params",
            &params,
            "--seed",
            "1",
            "--episodes",
            episodes,
            "--view-html",
            path,
        ])
    };
    assert_bad_input(&page("/nonexistent-dir/x.html", "1"), "--view-html");
    let html = dir.join("x.html");
    assert_bad_input(&page(html.to_str().unwrap(), "1001"), "--view-html");
    assert!(!html.exists(), "a refused page is not written");
    // An output that is an input, or both outputs one file, is refused before it is emptied.
    let before = std::fs::read(&params).unwrap();
    assert_bad_input(&page(&params, "1"), "is the --params file");
    assert_eq!(std::fs::read(&params).unwrap(), before);
    let both = trainer(&[
        "rollout",
        "--params",
        &params,
        "--seed",
        "1",
        "--episodes",
        "1",
        "--output",
        out,
        "--view-html",
        out,
    ]);
    assert_bad_input(&both, "are both");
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
