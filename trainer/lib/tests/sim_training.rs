//! Training on the real simulator is bit-reproducible whatever the thread count, and a
//! resumed run matches a straight one.

mod common;

use std::path::Path;
use std::sync::atomic::AtomicBool;

use common::scratch_dir as scratch;

use rally_trainer::checkpoint::Checkpoint;
use rally_trainer::config::Experiment;
use rally_trainer::rollout::EnvironmentError;
use rally_trainer::sim_env::SimEnvironment;
use rally_trainer::train::Trainer;

const EXPERIMENT: &str = r#"
name = "sim"
seed = 77

[policy]
architecture = { kind = "cnn", channels = [8, 12, 8], gated = [true, true, false] }
init_scale = 0.5
observation_clip = 5.0

[es]
directions = 4
sigma = 0.03
repeats = 2
top_directions = 3
shaping = "standardize"
orthogonal = true
state_normalization = true
optimizer = { kind = "adam", learning_rate = 0.02 }

[training]
updates = 4
checkpoint_every = 1
check_every = 2
check_episodes = 6

[simulator]
disturbances = { ball_noise = 0.005, max_action_delay_steps = 2 }

[[stages]]
name = "first"
ball = "range:0.3,0.7"
end = { updates = 1 }
rewards = { st = 1.0, dtr = 0.3 }

[[stages]]
name = "second"
ball = "forehand"
rewards = { st = 1.0, dtr = 0.3, v = 0.1, j = 0.1 }
"#;

fn train(dir: &Path, threads: usize, run_for: Option<u64>, resume: bool) -> Checkpoint {
    let experiment = Experiment::parse(EXPERIMENT, Path::new("sim.toml")).unwrap();
    let sim = experiment.clone();
    let make = move || {
        SimEnvironment::new(
            sim.sim_config(sim.stages[0].ball)
                .map_err(EnvironmentError::Settings)?,
        )
    };
    let mut trainer = Trainer::start(experiment, dir, resume, threads, &make).unwrap();
    trainer
        .run(run_for, &AtomicBool::new(false), &mut |_| {})
        .unwrap();
    Checkpoint::load(&dir.join("checkpoints/latest.json")).unwrap()
}

#[test]
fn simulator_runs_are_reproducible_across_threads_and_resume() {
    let one = train(&scratch("one"), 1, None, false);
    let two = train(&scratch("two"), 2, None, false);
    assert_eq!(one.es.update, 4);
    assert_eq!(one.stage, 1);
    assert_eq!(one.es, two.es);
    assert_eq!(one.episodes, two.episodes);
    let split = scratch("split");
    train(&split, 2, Some(1), false);
    let resumed = train(&split, 1, None, true);
    assert_eq!(one.es, resumed.es);
    assert_ne!(
        one.es.theta,
        rally_trainer::train::initial_params(
            &Experiment::parse(EXPERIMENT, Path::new("x")).unwrap()
        )
        .unwrap()
        .flat(),
        "the updates moved theta"
    );
}

/// The episodes of the shipped policy and of the first releases' one with the simulator's
/// default paddle-table cap and with the cap the trainer uses (its PH threshold) have the
/// same rewards, bit for bit: lowering the cap only saturates distances the PH penalty does
/// not look at.
#[test]
fn capping_paddle_table_distances_at_the_ph_threshold_changes_no_reward() {
    use rally_sim::{BallDistribution, SimConfig};
    use rally_trainer::config::rollout_sim_config;
    use rally_trainer::rewards::{RewardThresholds, RewardWeights};
    use rally_trainer::rollout::{Job, Worker, WorkerPool};

    let policies = [
        "default.safetensors",
        "legacy-kinematic/forehand.safetensors",
    ]
    .map(|file| {
        rally_policy::load(
            Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("../../policies")
                .join(file),
        )
        .unwrap()
    });
    let thresholds = RewardThresholds::default();
    let weights = RewardWeights {
        st: 1.0,
        dtr: 1.0,
        ph: 1.0,
        ic: 1.0,
        ..RewardWeights::default()
    };
    let exact = SimConfig {
        distribution: BallDistribution::Forehand,
        ..SimConfig::default()
    };
    let capped = rollout_sim_config(exact.clone(), &thresholds);
    assert!(capped.paddle_table_distance_cap < exact.paddle_table_distance_cap);
    let jobs: Vec<Job> = (0..200u64)
        .map(|i| Job {
            direction: None,
            episode_seed: rally_trainer::seeds::check_episode(91, i, 0),
        })
        .collect();
    let run = |policy: &rally_policy::PolicyParams, config: SimConfig| {
        let env = SimEnvironment::new(config).unwrap();
        let mut worker = Worker::new(env, policy);
        worker.set_normalizer(*policy.normalizer());
        let mut pool = WorkerPool::new(vec![worker]);
        let mut outcomes = Vec::new();
        pool.run(
            &jobs,
            policy.flat(),
            &|_| &[],
            &weights,
            &thresholds,
            &mut outcomes,
        )
        .unwrap();
        outcomes
    };
    let mut penalised = 0;
    for policy in &policies {
        let (with_exact, with_cap) = (run(policy, exact.clone()), run(policy, capped.clone()));
        assert_eq!(with_exact.len(), jobs.len());
        penalised += with_exact.iter().filter(|o| o.terms.ph < 0.0).count();
        for (a, b) in with_exact.iter().zip(&with_cap) {
            assert_eq!(a.episode_return.to_bits(), b.episode_return.to_bits());
            assert_eq!(a.terms, b.terms);
            assert_eq!((a.hit, a.success, a.steps), (b.hit, b.success, b.steps));
        }
    }
    // The comparison covers episodes where the paddle came below the threshold (PH fired),
    // the case a wrong cap would change.
    assert!(penalised > 0, "no episode came within the PH threshold");
    // (sim-process/tests/culling.rs checks the saturated distances step by step.)
}
