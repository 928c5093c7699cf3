//! The per-step hot path of training and evaluation (simulator step + policy inference +
//! per-step statistics, and the per-episode rewards) allocates nothing once warmed up.

use rally_policy::{Architecture, CnnSpec, PolicyParams};
use rally_sim::{BallDistribution, SimConfig};
use rally_trainer::rewards::{RewardThresholds, RewardWeights};
use rally_trainer::rollout::Worker;
use rally_trainer::sim_env::SimEnvironment;

#[global_allocator]
static GLOBAL: rally_test_kit::CountingAllocator = rally_test_kit::CountingAllocator;

/// This thread's allocations so far (while counting).
fn allocations() -> u64 {
    rally_test_kit::counts().allocations
}

#[test]
fn episodes_allocate_nothing_after_the_first() {
    let params = PolicyParams::initialize(Architecture::Cnn(CnnSpec::ES), 3);
    let config = SimConfig {
        distribution: BallDistribution::Forehand,
        ..SimConfig::default()
    };
    let mut worker = Worker::new(SimEnvironment::new(config).unwrap(), &params);
    let weights = RewardWeights {
        st: 1.0,
        ic: 1.0,
        bbr: 1.0,
        ph: 1.0,
        ja: 1.0,
        v: 1.0,
        a: 1.0,
        j: 1.0,
        cps: 1.0,
        dcps: 1.0,
        cpt: 1.0,
        dtr: 1.0,
        landing_bonus: 1.0,
        jw: 1.0,
        vm: 1.0,
        am: 1.0,
        jrm: 1.0,
    };
    let thresholds = RewardThresholds::default();
    let theta = params.flat().to_vec();
    let direction = vec![0.5f32; theta.len()];
    worker.load_parameters(&theta, None);
    worker.run_episode(1, &weights, &thresholds).unwrap();

    // The counter sees this thread's allocations at all.
    rally_test_kit::set_counting(true);
    let probe = allocations();
    drop(std::hint::black_box(Box::new(1u64)));
    assert_eq!(allocations(), probe + 1);

    let before = allocations();
    let mut steps = 0;
    for seed in 2..40 {
        let scale = if seed % 2 == 0 { 0.1 } else { -0.1 };
        worker.load_parameters(&theta, Some((&direction, scale)));
        steps += worker
            .run_episode(seed, &weights, &thresholds)
            .unwrap()
            .steps;
    }
    let allocations = allocations() - before;
    rally_test_kit::set_counting(false);
    assert!(steps > 38 * 10, "episodes really ran ({steps} steps)");
    assert_eq!(
        allocations, 0,
        "{allocations} allocations over {steps} steps"
    );
}

#[test]
fn paired_rollouts_allocate_per_batch_not_per_episode() {
    use rally_trainer::rollout::{EpisodeOutcome, Job, WorkerPool};
    let params = PolicyParams::initialize(Architecture::Cnn(CnnSpec::ES), 3);
    let env = || {
        SimEnvironment::new(SimConfig {
            distribution: BallDistribution::Forehand,
            ..SimConfig::default()
        })
        .unwrap()
    };
    let mut pool = WorkerPool::new(vec![Worker::paired(env(), env(), &params)]);
    let theta = params.flat().to_vec();
    let direction = vec![0.5f32; theta.len()];
    let jobs: Vec<Job> = (0..38u64)
        .map(|i| Job {
            direction: Some((0, if i % 2 == 0 { 0.1 } else { -0.1 })),
            episode_seed: 100 + i,
        })
        .collect();
    let weights = RewardWeights {
        st: 1.0,
        a: 1.0,
        ..RewardWeights::default()
    };
    let thresholds = RewardThresholds::default();
    let mut outcomes: Vec<EpisodeOutcome> = Vec::with_capacity(jobs.len());
    let mut run = |outcomes: &mut Vec<EpisodeOutcome>| {
        pool.run(
            &jobs,
            &theta,
            &|_| &direction,
            &weights,
            &thresholds,
            outcomes,
        )
        .unwrap()
    };
    run(&mut outcomes);

    rally_test_kit::set_counting(true);
    let before = allocations();
    run(&mut outcomes);
    let allocations = allocations() - before;
    rally_test_kit::set_counting(false);
    let steps: usize = outcomes.iter().map(|o| o.steps).sum();
    assert!(steps > 38 * 10, "episodes really ran ({steps} steps)");
    // The batch's bookkeeping (the finished-job list growing, the result slots): a
    // handful, far fewer than the 38 episodes.
    assert!(
        allocations <= 12,
        "{allocations} allocations for 38 episodes ({steps} steps)"
    );
}
