//! The committed checkpoint of the first releases' forehand run (policies/legacy-kinematic/) still loads as it was written:
//! the observation statistics come back bit for bit and freeze into the very normalizer the
//! training run stored next to them, so `--resume` continues that run exactly.

use std::path::{Path, PathBuf};

use rally_trainer::checkpoint::Checkpoint;
use rally_trainer::config::Experiment;
use rally_trainer::train::{initial_params, normalizer, policy_params};
use serde_json::Value;

fn policies() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../policies/legacy-kinematic")
}

fn f64_bits(values: &Value) -> Vec<u64> {
    values
        .as_array()
        .expect("a JSON array")
        .iter()
        .map(|v| v.as_f64().expect("a JSON number").to_bits())
        .collect()
}

#[test]
fn committed_checkpoint_keeps_its_exact_observation_statistics() {
    let path = policies().join("checkpoint/latest.json");
    let text = std::fs::read_to_string(&path).unwrap();
    let checkpoint = Checkpoint::load(&path).unwrap();
    // Written by the trainer that kept its own statistics type: writing it again gives
    // the same bytes, so the on-disk format did not change.
    assert_eq!(serde_json::to_string(&checkpoint).unwrap(), text);

    let raw: Value = serde_json::from_str(&text).unwrap();
    let raw_stats = &raw["es"]["obs_stats"];
    let stats = &checkpoint.es.obs_stats;
    assert_eq!(Some(stats.count()), raw_stats["count"].as_u64());
    assert!(stats.count() > 1_000_000, "a long run's statistics");
    let bits = |values: &[f64]| values.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(stats.mean()), f64_bits(&raw_stats["mean"]));
    assert_eq!(bits(stats.m2()), f64_bits(&raw_stats["m2"]));
}

#[test]
fn committed_checkpoint_freezes_into_the_normalizer_it_was_saved_with() {
    let experiment = Experiment::load(&policies().join("forehand.toml")).unwrap();
    let checkpoint = Checkpoint::load(&policies().join("checkpoint/latest.json")).unwrap();
    // latest.safetensors was written from the same state by the old code.
    let saved = rally_policy::load(policies().join("checkpoint/latest.safetensors")).unwrap();
    let frozen = normalizer(&experiment, &checkpoint.es.obs_stats);
    let bits = |values: &[f32]| values.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(frozen.mean()), bits(saved.normalizer().mean()));
    assert_eq!(bits(frozen.std()), bits(saved.normalizer().std()));
    assert_eq!(frozen.clip(), saved.normalizer().clip());
    assert_ne!(bits(frozen.std()), bits(&[1.0; rally_trainer::OBS_LEN]));

    let template = initial_params(&experiment).unwrap();
    let rebuilt = policy_params(&experiment, &template, &checkpoint.es).unwrap();
    assert_eq!(rebuilt.content_hash(), saved.content_hash());
}
