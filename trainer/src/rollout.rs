//! Episodes of one policy in one environment, and the pool of per-thread workers that runs
//! a batch of them in parallel with results gathered by index.
//!
//! Each worker owns one environment and one policy for the whole run and re-parameterizes
//! them in place, so an episode allocates nothing. Results are placed by job index and
//! observation statistics merged in job order, so a batch's outcome does not depend on the
//! number of threads or on scheduling.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use rally_policy::{Normalizer, ObsStats, ObsSums, Policy, PolicyParams, actions_to_velocities};
use shm_schemas::robot::{JOINT_COUNT, OBS_LEN};

use crate::rewards::{RewardTerms, RewardThresholds, RewardWeights, score_episode};
use crate::smoothness::{EpisodeSmoothness, JointRange};
use crate::trace::EpisodeTrace;
use rally_sim::BallDistribution;

/// What the trainer needs from a simulated world.
pub trait Environment: Send {
    /// Switches the throw distribution (a curriculum stage change).
    fn set_ball(&mut self, ball: BallDistribution) -> Result<(), EnvironmentError>;
    /// Starts an episode whose throw and perturbations come from `episode_seed`.
    fn reset(&mut self, episode_seed: u64) -> Result<[f64; OBS_LEN], EnvironmentError>;
    /// One 100 Hz control step with joint velocity commands; `None` once the episode is over.
    fn step(
        &mut self,
        velocities: &[f64; JOINT_COUNT],
    ) -> Result<Option<[f64; OBS_LEN]>, EnvironmentError>;
    /// The finished episode's per-step data.
    fn trace(&self) -> EpisodeTrace<'_>;
}

/// Why an episode could not be run; carries a one-line description from the simulator.
#[derive(Clone, Debug, PartialEq)]
pub enum EnvironmentError {
    Config(String),
    Reset(String),
    /// The policy produced or was given a non-finite value.
    Policy(String),
}

impl std::fmt::Display for EnvironmentError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            EnvironmentError::Config(m) => write!(f, "simulator configuration: {m}"),
            EnvironmentError::Reset(m) => write!(f, "episode reset: {m}"),
            EnvironmentError::Policy(m) => write!(f, "policy: {m}"),
        }
    }
}

impl std::error::Error for EnvironmentError {}

/// The result of one episode, small and `Copy` so batches move no heap data.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EpisodeOutcome {
    pub episode_return: f64,
    pub hit: bool,
    pub success: bool,
    pub steps: usize,
    pub landing_x: f64,
    /// See [`EpisodeTrace`]: where the throw lands and how fast it starts along y.
    pub landing_y: f64,
    pub throw_vy: f64,
    /// The simulator reported an invalid ball state (counted as a miss of the return).
    pub invalid_state: bool,
    pub terms: RewardTerms,
    pub smoothness: EpisodeSmoothness,
    pub joint_range: JointRange,
    /// Statistics of the raw observations the policy saw.
    pub obs_stats: ObsStats,
}

/// One environment and one policy.
pub struct Worker<E> {
    env: E,
    policy: Policy,
    candidate: Vec<f32>,
}

impl<E: Environment> Worker<E> {
    pub fn new(env: E, params: &PolicyParams) -> Self {
        Self {
            env,
            policy: Policy::new(params),
            candidate: params.flat().to_vec(),
        }
    }

    pub fn set_ball(&mut self, ball: BallDistribution) -> Result<(), EnvironmentError> {
        self.env.set_ball(ball)
    }

    pub fn set_normalizer(&mut self, normalizer: Normalizer) {
        self.policy.set_normalizer(normalizer);
    }

    /// Loads `theta + scale * direction` (a zero scale loads theta itself) and ends any
    /// episode in progress (the next `run_episode` starts one).
    pub fn load_parameters(&mut self, theta: &[f32], direction: Option<(&[f32], f32)>) {
        // Between episodes: without this the policy would re-derive its
        // caches from the last episode's window for the new weights, work
        // the next reset throws away.
        self.policy.reset();
        match direction {
            Some((d, scale)) => {
                for ((c, &t), &d) in self.candidate.iter_mut().zip(theta).zip(d) {
                    *c = t + scale * d;
                }
            }
            None => self.candidate.copy_from_slice(theta),
        }
        self.policy
            .set_flat(&self.candidate)
            .expect("ES keeps the parameters finite and of the architecture's length");
    }

    /// Runs one episode with the loaded parameters.
    pub fn run_episode(
        &mut self,
        episode_seed: u64,
        weights: &RewardWeights,
        thresholds: &RewardThresholds,
    ) -> Result<EpisodeOutcome, EnvironmentError> {
        let mut obs_sums = ObsSums::new();
        let mut observation = self.env.reset(episode_seed)?;
        self.policy.reset();
        loop {
            obs_sums
                .push(&observation)
                .map_err(|e| EnvironmentError::Policy(e.to_string()))?;
            let input: [f32; OBS_LEN] = observation.map(|v| v as f32);
            let actions = self
                .policy
                .act(&input)
                .map_err(|e| EnvironmentError::Policy(e.to_string()))?;
            match self.env.step(&actions_to_velocities(&actions))? {
                Some(next) => observation = next,
                None => break,
            }
        }
        let trace = self.env.trace();
        let scores = score_episode(&trace, thresholds);
        let terms = scores.terms;
        Ok(EpisodeOutcome {
            smoothness: scores.smoothness,
            joint_range: scores.joint_range,
            episode_return: weights.total(&terms),
            hit: trace.hit,
            success: trace.success,
            steps: trace.steps(),
            landing_x: trace.landing_x,
            landing_y: trace.landing_y,
            throw_vy: trace.throw_vy,
            invalid_state: trace.invalid_state,
            terms,
            obs_stats: obs_sums.to_stats(),
        })
    }
}

/// What one job of a batch runs: the parameters (theta, or theta + scale * direction k of
/// the batch's direction table) and the episode seed.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Job {
    pub direction: Option<(usize, f32)>,
    pub episode_seed: u64,
}

/// Per-thread workers, kept for the whole run.
pub struct WorkerPool<E> {
    workers: Vec<Worker<E>>,
}

impl<E: Environment> WorkerPool<E> {
    pub fn new(workers: Vec<Worker<E>>) -> Self {
        assert!(!workers.is_empty(), "a pool needs at least one worker");
        Self { workers }
    }

    pub fn threads(&self) -> usize {
        self.workers.len()
    }

    pub fn workers_mut(&mut self) -> &mut [Worker<E>] {
        &mut self.workers
    }

    /// Runs every job; `outcomes[i]` is job i's result whatever thread ran it. `direction`
    /// gives the vector of a direction index. Stops early (returning the first error by job
    /// index) if any episode fails.
    pub fn run<'a>(
        &mut self,
        jobs: &[Job],
        theta: &[f32],
        direction: &(dyn Fn(usize) -> &'a [f32] + Sync),
        weights: &RewardWeights,
        thresholds: &RewardThresholds,
        outcomes: &mut Vec<EpisodeOutcome>,
    ) -> Result<(), EnvironmentError> {
        let next = AtomicUsize::new(0);
        let failed = AtomicBool::new(false);
        let run_jobs = |worker: &mut Worker<E>| {
            let mut done = Vec::new();
            loop {
                let index = next.fetch_add(1, Ordering::Relaxed);
                if index >= jobs.len() || failed.load(Ordering::Relaxed) {
                    return done;
                }
                let job = jobs[index];
                worker.load_parameters(theta, job.direction.map(|(k, s)| (direction(k), s)));
                let result = worker.run_episode(job.episode_seed, weights, thresholds);
                if result.is_err() {
                    failed.store(true, Ordering::Relaxed);
                }
                done.push((index, result));
            }
        };
        let per_thread: Vec<Vec<(usize, Result<EpisodeOutcome, EnvironmentError>)>> =
            if self.workers.len() == 1 {
                vec![run_jobs(&mut self.workers[0])]
            } else {
                std::thread::scope(|scope| {
                    let handles: Vec<_> = self
                        .workers
                        .iter_mut()
                        .map(|worker| scope.spawn(|| run_jobs(worker)))
                        .collect();
                    handles
                        .into_iter()
                        .map(|h| h.join().expect("a rollout thread panicked"))
                        .collect()
                })
            };
        let mut slots: Vec<Option<EpisodeOutcome>> = vec![None; jobs.len()];
        let mut first_error: Option<(usize, EnvironmentError)> = None;
        for (index, result) in per_thread.into_iter().flatten() {
            match result {
                Ok(outcome) => slots[index] = Some(outcome),
                Err(error) => {
                    if first_error.as_ref().is_none_or(|(i, _)| index < *i) {
                        first_error = Some((index, error));
                    }
                }
            }
        }
        if let Some((_, error)) = first_error {
            return Err(error);
        }
        outcomes.clear();
        outcomes.extend(slots.into_iter().map(|s| s.expect("every job ran")));
        Ok(())
    }
}
