//! The training loop on a toy environment: exact resume, thread-count independence,
//! interruption, learning, and refusals.

mod common;

use std::sync::atomic::AtomicBool;

use common::{ToyEnv, scratch_dir, toy_experiment};
use rally_trainer::checkpoint::Checkpoint;
use rally_trainer::metrics_log::read_metrics;
use rally_trainer::rollout::EnvironmentError;
use rally_trainer::train::{RunEnd, Trainer};

fn make() -> Result<ToyEnv, EnvironmentError> {
    Ok(ToyEnv::new())
}

fn train(
    dir: &std::path::Path,
    updates: u64,
    run_for: Option<u64>,
    resume: bool,
    threads: usize,
) -> Checkpoint {
    let mut trainer = Trainer::start(toy_experiment(updates), dir, resume, threads, &make).unwrap();
    let end = trainer
        .run(run_for, &AtomicBool::new(false), &mut |_| {})
        .unwrap();
    assert_eq!(end, RunEnd::Finished);
    Checkpoint::load(&dir.join("checkpoints/latest.json")).unwrap()
}

#[test]
fn stopping_and_resuming_gives_bit_identical_parameters() {
    let straight = scratch_dir("straight");
    let split = scratch_dir("split");
    let a = train(&straight, 4, None, false, 2);
    let half = train(&split, 4, Some(2), false, 2);
    assert_eq!(half.es.update, 2);
    let b = train(&split, 4, None, true, 2);
    assert_eq!(a.es.update, 4);
    assert_eq!(a.es, b.es, "theta, optimizer moments and normalizer stats");
    assert_eq!(
        (a.stage, a.stage_start_update, a.episodes),
        (b.stage, b.stage_start_update, b.episodes)
    );
    // The stage changed after 3 updates, across the resume point.
    assert_eq!(b.stage, 1);
    let metrics = read_metrics(&split.join("metrics.jsonl")).unwrap();
    assert_eq!(
        metrics.iter().map(|m| m.update).collect::<Vec<_>>(),
        vec![1, 2, 3, 4]
    );
    assert!(split.join("best.safetensors").exists());
    assert!(split.join("checkpoints/latest.safetensors").exists());
    let reloaded = rally_policy::load(split.join("checkpoints/latest.safetensors")).unwrap();
    assert_eq!(reloaded.flat(), &b.es.theta[..]);
}

#[test]
fn results_do_not_depend_on_the_thread_count() {
    let one = train(&scratch_dir("one-thread"), 3, None, false, 1);
    let three = train(&scratch_dir("three-threads"), 3, None, false, 3);
    assert_eq!(one.es, three.es);
}

#[test]
fn an_interrupted_run_writes_a_checkpoint_and_resumes() {
    let dir = scratch_dir("interrupt");
    let stop = AtomicBool::new(false);
    let mut trainer = Trainer::start(toy_experiment(10), &dir, false, 2, &make).unwrap();
    let mut seen = 0;
    let end = trainer
        .run(None, &stop, &mut |m| {
            seen = m.update;
            if m.update == 3 {
                stop.store(true, std::sync::atomic::Ordering::Relaxed);
            }
        })
        .unwrap();
    assert_eq!(end, RunEnd::Interrupted);
    assert_eq!(seen, 3);
    // Update 3 is not a multiple of checkpoint_every (2): the checkpoint is the interrupt's.
    assert_eq!(
        Checkpoint::load(&dir.join("checkpoints/latest.json"))
            .unwrap()
            .es
            .update,
        3
    );
    let resumed = train(&dir, 10, Some(1), true, 2);
    assert_eq!(resumed.es.update, 4);
}

#[test]
fn training_improves_the_toy_return() {
    let dir = scratch_dir("learn");
    let mut trainer = Trainer::start(toy_experiment(40), &dir, false, 2, &make).unwrap();
    let mut returns = Vec::new();
    trainer
        .run(None, &AtomicBool::new(false), &mut |m| {
            returns.push(m.mean_return)
        })
        .unwrap();
    let early: f64 = returns[3..8].iter().sum::<f64>() / 5.0;
    let late: f64 = returns[35..].iter().sum::<f64>() / 5.0;
    assert!(late > early + 0.1, "early {early}, late {late}");
}

#[test]
fn fresh_start_over_a_run_and_resume_without_one_are_refused() {
    let dir = scratch_dir("refusals");
    let error = Trainer::start(toy_experiment(2), &dir, true, 1, &make)
        .err()
        .unwrap();
    assert!(error.to_string().contains("--resume"), "{error}");
    train(&dir, 2, None, false, 1);
    let error = Trainer::start(toy_experiment(2), &dir, false, 1, &make)
        .err()
        .unwrap();
    assert!(error.to_string().contains("already holds a run"), "{error}");
}

/// The toy experiment with missed-throw replay in both stages.
fn replay_experiment(updates: u64) -> rally_trainer::config::Experiment {
    let mut experiment = toy_experiment(updates);
    for stage in &mut experiment.stages {
        stage.replay = Some(rally_trainer::replay::ReplayConfig {
            fraction: 0.5,
            capacity: 16,
        });
    }
    experiment
}

fn train_with_replay(
    dir: &std::path::Path,
    updates: u64,
    run_for: Option<u64>,
    resume: bool,
    threads: usize,
) -> (Checkpoint, Vec<rally_trainer::metrics_log::UpdateMetrics>) {
    let mut trainer =
        Trainer::start(replay_experiment(updates), dir, resume, threads, &make).unwrap();
    let mut metrics = Vec::new();
    trainer
        .run(run_for, &AtomicBool::new(false), &mut |m| {
            metrics.push(m.clone())
        })
        .unwrap();
    (
        Checkpoint::load(&dir.join("checkpoints/latest.json")).unwrap(),
        metrics,
    )
}

#[test]
fn missed_throw_replay_replays_training_misses_and_resumes_exactly() {
    let (straight, metrics) = train_with_replay(&scratch_dir("replay-straight"), 6, None, false, 2);
    // The first update has nothing to replay; the untrained toy policy misses plenty, so
    // later updates replay (about half of their 24 episodes) from a non-empty buffer.
    assert_eq!(metrics[0].replayed, Some(0));
    assert!(metrics[0].replay_seeds.unwrap() > 0);
    for m in [&metrics[1], &metrics[2], &metrics[4], &metrics[5]] {
        assert!(m.replayed.unwrap() > 0, "{m:?}");
    }
    assert!(metrics.iter().all(|m| m.replay_seeds.unwrap() <= 16));
    // Only training seeds enter the buffer (the evaluation half has the top bit set).
    assert!(!straight.replay.is_empty());
    assert!(straight.replay.seeds.iter().all(|seed| seed >> 63 == 0));
    // The stage changed after update 3: the buffer was emptied then, so update 4 had
    // nothing to replay.
    assert_eq!(metrics[3].stage, 1);
    assert_eq!(metrics[3].replayed, Some(0));

    let split = scratch_dir("replay-split");
    let (half, _) = train_with_replay(&split, 6, Some(5), false, 2);
    assert!(!half.replay.is_empty(), "the buffer is in the checkpoint");
    let (resumed, _) = train_with_replay(&split, 6, None, true, 1);
    assert_eq!(straight.es, resumed.es, "resumed on another thread count");
    assert_eq!(straight.replay, resumed.replay);

    // Replay changes what is trained on.
    let plain = train(&scratch_dir("replay-plain"), 6, None, false, 2);
    assert_ne!(plain.es.theta, straight.es.theta);
    assert!(plain.replay.is_empty());
}

#[test]
fn a_stage_with_an_action_filter_trains_and_writes_blobs_with_it_across_a_resume() {
    let text = toy_experiment(5)
        .to_toml()
        .replace("name = \"all\"", "name = \"all\"\naction_filter_hz = 10.0");
    let experiment =
        rally_trainer::config::Experiment::parse(&text, std::path::Path::new("t")).unwrap();
    assert_eq!(experiment.stage_action_filter_hz(0), None);
    assert_eq!(experiment.stage_action_filter_hz(1), Some(10.0));
    let run = |dir: &std::path::Path, updates: Option<u64>, resume: bool| {
        let mut trainer = Trainer::start(experiment.clone(), dir, resume, 2, &make).unwrap();
        trainer
            .run(updates, &AtomicBool::new(false), &mut |_| {})
            .unwrap();
        Checkpoint::load(&dir.join("checkpoints/latest.json")).unwrap()
    };
    let (straight, split) = (scratch_dir("filter-straight"), scratch_dir("filter-split"));
    let before = run(&split, Some(2), false);
    assert_eq!(before.stage, 0);
    let first_blob = rally_policy::load(split.join("checkpoints/latest.safetensors")).unwrap();
    assert!(first_blob.action_filter().is_none());
    let resumed = run(&split, None, true);
    let whole = run(&straight, None, false);
    assert_eq!(
        resumed.es, whole.es,
        "a resume across the filter's stage is exact"
    );
    assert_eq!(resumed.stage, 1);
    let blob = rally_policy::load(split.join("checkpoints/latest.safetensors")).unwrap();
    let filter = blob.action_filter().expect("stage 1 filters its actions");
    assert_eq!(filter.cutoff_hz(), 10.0);
    // The filter changes what the policy does, so the run differs from one without it.
    let plain = train(&scratch_dir("filter-none"), 5, None, false, 2);
    assert_eq!(plain.stage, 1);
    assert_ne!(plain.es.theta, whole.es.theta);
}

#[test]
fn policy_errors_name_the_field_and_keep_the_policy_librarys_cause() {
    use rally_trainer::config::ArchitectureConfig;
    use rally_trainer::train::{PolicyError, TrainError, architecture, initial_params};
    use std::error::Error;

    let mut experiment = toy_experiment(1);
    experiment.policy.architecture = ArchitectureConfig::Cnn {
        channels: vec![8, 12],
        gated: vec![true, true, true],
    };
    let error = architecture(&experiment).unwrap_err();
    assert!(
        matches!(
            error,
            TrainError::Policy(PolicyError::Architecture {
                field: "policy.architecture",
                ..
            })
        ),
        "{error:?}"
    );
    assert!(
        error
            .to_string()
            .starts_with("policy: policy.architecture: ")
    );
    let cause = error.source().expect("the policy error");
    assert!(
        cause
            .source()
            .expect("the policy library's error")
            .is::<rally_policy::ArchError>()
    );

    let mut experiment = toy_experiment(1);
    experiment.policy.action_filter_hz = Some(-3.0);
    let error = initial_params(&experiment).unwrap_err();
    assert!(
        matches!(
            error,
            TrainError::Policy(PolicyError::ActionFilter {
                field: "policy.action_filter_hz",
                ..
            })
        ),
        "{error:?}"
    );

    let error = rally_trainer::ppo::layout(&toy_experiment(1)).unwrap_err();
    assert!(
        matches!(error, TrainError::Policy(PolicyError::NoPpoTable)),
        "{error:?}"
    );
    assert_eq!(
        error.to_string(),
        "policy: ppo: the experiment has no [ppo] table"
    );
}
