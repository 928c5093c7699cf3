//! Training and evaluation give exactly the outputs pinned in trainer/tests/golden/, which
//! the trainer made before the architecture redesign (that folder's README says how): a
//! refactor that changes any parameter, optimizer moment, observation statistic, metric or
//! evaluation figure by one bit fails here.

#[path = "../lib/tests/common/mod.rs"]
mod common;
mod support;

use std::path::{Path, PathBuf};

use common::scratch_dir as scratch;
use serde_json::Value;
use support::trainer_ok;

fn golden(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/golden")
        .join(name)
}

/// A copy of the policy shipped when the outputs were pinned, so that shipping a new
/// default policy does not move them.
fn pinned_policy() -> String {
    golden("policy.safetensors").to_str().unwrap().to_string()
}

fn json(text: &str) -> Value {
    serde_json::from_str(text).expect("valid JSON")
}

fn without(mut value: Value, keys: &[&str]) -> Value {
    let object = value.as_object_mut().expect("a JSON object");
    for key in keys {
        object.remove(*key);
    }
    value
}

/// Every key of `pinned` (recursively through objects) has the same value in `now`; `now`
/// may carry keys added since.
fn assert_keeps_every_pinned_value(pinned: &Value, now: &Value, at: &str) {
    match (pinned, now) {
        (Value::Object(pinned), Value::Object(now)) => {
            for (key, value) in pinned {
                let found = now
                    .get(key)
                    .unwrap_or_else(|| panic!("{at}.{key} is missing"));
                assert_keeps_every_pinned_value(value, found, &format!("{at}.{key}"));
            }
        }
        _ => assert_eq!(pinned, now, "{at} changed"),
    }
}

#[test]
fn training_gives_the_pinned_checkpoint_policy_and_metrics_bit_for_bit() {
    let dir = scratch("golden-train");
    let run = dir.join("run");
    trainer_ok(&[
        "train",
        "--config",
        golden("experiment.toml").to_str().unwrap(),
        "--out",
        run.to_str().unwrap(),
    ]);
    for (made, pinned) in [
        ("checkpoints/latest.safetensors", "latest.safetensors"),
        ("best.safetensors", "best.safetensors"),
    ] {
        assert!(
            std::fs::read(run.join(made)).unwrap() == std::fs::read(golden(pinned)).unwrap(),
            "{made} differs from the pinned {pinned}"
        );
    }
    let checkpoint = json(&std::fs::read_to_string(run.join("checkpoints/latest.json")).unwrap());
    let pinned = json(&std::fs::read_to_string(golden("latest.json")).unwrap());
    assert_eq!(without(checkpoint, &["wall_s"]), pinned, "checkpoint state");

    let metrics = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    let pinned = std::fs::read_to_string(golden("metrics.jsonl")).unwrap();
    assert_eq!(metrics.lines().count(), pinned.lines().count());
    for (update, (line, pinned)) in metrics.lines().zip(pinned.lines()).enumerate() {
        assert_eq!(
            without(json(line), &["wall_s", "episodes_per_s"]),
            json(pinned),
            "metrics line {}",
            update + 1
        );
    }
}

#[test]
fn evaluation_gives_the_pinned_report_on_both_distributions() {
    let policy = pinned_policy();
    for (args, pinned) in [
        (
            vec![
                "--dist",
                "forehand",
                "--episodes",
                "300",
                "--seed",
                "7",
                "--threads",
                "2",
            ],
            "eval-forehand.json",
        ),
        (
            vec![
                "--dist",
                "full",
                "--episodes",
                "200",
                "--seed",
                "8",
                "--disturbed",
                "--threads",
                "1",
            ],
            "eval-full-disturbed.json",
        ),
    ] {
        let mut command = vec!["eval", "--params", &policy, "--json"];
        command.extend(args);
        let output = trainer_ok(&command);
        let now = json(&String::from_utf8_lossy(&output.stdout));
        let pinned_report = json(&std::fs::read_to_string(golden(pinned)).unwrap());
        assert_keeps_every_pinned_value(&pinned_report, &now, pinned);
    }
}
