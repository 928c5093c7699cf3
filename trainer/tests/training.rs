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
