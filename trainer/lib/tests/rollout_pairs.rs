//! A paired worker (two environments, both policies evaluated together) gives every job
//! exactly the outcome a single worker's `run_episode` gives it, whatever the pairing,
//! the episode lengths and the thread count.

use std::path::Path;

use rally_sim::{BallDistribution, SimConfig};
use rally_trainer::rewards::{RewardThresholds, RewardWeights};
use rally_trainer::rollout::{EpisodeOutcome, Job, Worker, WorkerPool};
use rally_trainer::sim_env::SimEnvironment;

fn env() -> SimEnvironment {
    SimEnvironment::new(SimConfig {
        distribution: BallDistribution::Full,
        ..SimConfig::default()
    })
    .unwrap()
}

#[test]
fn paired_workers_give_every_job_its_single_worker_outcome() {
    let params = rally_policy::load(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../policies/default.safetensors"),
    )
    .unwrap();
    let theta = params.flat().to_vec();
    // Two directions: perturbations big enough that some episodes miss and end at
    // different steps, so the two lanes go out of step.
    let directions: Vec<Vec<f32>> = (0..2)
        .map(|k| {
            (0..theta.len())
                .map(|i| (((i * 31 + k * 17) % 13) as f32 - 6.0) * 0.01)
                .collect()
        })
        .collect();
    let jobs: Vec<Job> = (0..45u64)
        .map(|i| Job {
            direction: match i % 3 {
                0 => None,
                1 => Some(((i % 2) as usize, 0.8)),
                _ => Some(((i % 2) as usize, -0.8)),
            },
            episode_seed: 9_000 + i,
        })
        .collect();
    let weights = RewardWeights {
        st: 1.0,
        ja: 0.5,
        a: 0.25,
        cps: 1.0,
        dtr: 1.0,
        ..RewardWeights::default()
    };
    let thresholds = RewardThresholds::default();

    let mut reference = Worker::new(env(), &params);
    let expected: Vec<String> = jobs
        .iter()
        .map(|job| {
            reference.load_parameters(
                &theta,
                job.direction.map(|(k, s)| (directions[k].as_slice(), s)),
            );
            let outcome = reference
                .run_episode(job.episode_seed, &weights, &thresholds)
                .unwrap();
            format!("{outcome:?}")
        })
        .collect();
    for threads in [1, 2] {
        let workers = (0..threads)
            .map(|_| Worker::paired(env(), env(), &params))
            .collect();
        let mut pool = WorkerPool::new(workers);
        let mut outcomes: Vec<EpisodeOutcome> = Vec::new();
        pool.run(
            &jobs,
            &theta,
            &|k| directions[k].as_slice(),
            &weights,
            &thresholds,
            &mut outcomes,
        )
        .unwrap();
        assert_eq!(outcomes.len(), jobs.len());
        for (i, outcome) in outcomes.iter().enumerate() {
            // Debug prints every f64 in its shortest round-trip form: equal text, equal bits.
            assert_eq!(
                format!("{outcome:?}"),
                expected[i],
                "job {i}, {threads} threads"
            );
        }
        let lengths: std::collections::BTreeSet<usize> = outcomes.iter().map(|o| o.steps).collect();
        assert!(lengths.len() > 5, "episodes of many lengths: {lengths:?}");
        assert!(outcomes.iter().any(|o| !o.hit) && outcomes.iter().any(|o| o.hit));
    }
}
