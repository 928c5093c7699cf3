//! Episodes of one policy in one environment, and the pool of per-thread workers that runs
//! a batch of them in parallel with results gathered by index.
//!
//! Each worker owns one environment and one policy for the whole run and re-parameterizes
//! them in place, so an episode allocates nothing. Results are placed by job index and
//! observation statistics merged in job order, so a batch's outcome does not depend on the
//! number of threads or on scheduling.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use crate::stroke::Stroke;
use rally_contract::Observation;
use rally_contract::robot::{JOINT_COUNT, OBS_LEN};
use rally_policy::{Normalizer, ObsStats, ObsSums, Policy, PolicyParams, actions_to_velocities};

use crate::rewards::{RewardTerms, RewardThresholds, RewardWeights, score_episode};
use crate::smoothness::{EpisodeSmoothness, JointRange};
use crate::trace::EpisodeTrace;
use rally_sim::BallDistribution;

/// What the trainer needs from a simulated world.
pub trait Environment: Send {
    /// Switches the throw distribution (a curriculum stage change).
    fn set_ball(&mut self, ball: BallDistribution) -> Result<(), EnvironmentError>;
    /// Starts an episode whose throw and perturbations come from `episode_seed`.
    fn reset(&mut self, episode_seed: u64) -> Result<Observation, EnvironmentError>;
    /// One 100 Hz control step with joint velocity commands; `None` once the episode is over.
    fn step(
        &mut self,
        velocities: &[f64; JOINT_COUNT],
    ) -> Result<Option<Observation>, EnvironmentError>;
    /// The finished episode's per-step data.
    fn trace(&self) -> EpisodeTrace<'_>;
}

/// Why an episode could not be run: the simulator's or the policy's own error.
#[derive(Debug)]
pub enum EnvironmentError {
    /// The experiment's simulator settings were refused.
    Settings(crate::config::SimConfigError),
    /// The simulator refused its configuration.
    World(rally_sim::WorldError),
    /// The simulator could not start the episode.
    Reset(rally_sim::ThrowError),
    /// The policy refused to act (a non-finite observation or normalization).
    Act(rally_policy::ActError),
    /// The episode's observation statistics refused an observation.
    Statistics(rally_policy::ObsStatsError),
    /// The policy could not take the parameters it was given.
    Swap(rally_policy::SwapError),
    /// A joint velocity command was not finite.
    NonFiniteCommand {
        /// The joint, in contract order.
        joint: usize,
    },
}

impl std::fmt::Display for EnvironmentError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            EnvironmentError::Settings(e) => write!(f, "simulator configuration: {e}"),
            EnvironmentError::World(e) => write!(f, "simulator configuration: {e}"),
            EnvironmentError::Reset(e) => write!(f, "episode reset: {e}"),
            EnvironmentError::Act(e) => write!(f, "policy: {e}"),
            EnvironmentError::Statistics(e) => write!(f, "policy: {e}"),
            EnvironmentError::Swap(e) => write!(f, "policy: {e}"),
            EnvironmentError::NonFiniteCommand { joint } => {
                write!(
                    f,
                    "policy: the velocity command of joint {joint} is not finite"
                )
            }
        }
    }
}

impl std::error::Error for EnvironmentError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            EnvironmentError::Settings(e) => Some(e),
            EnvironmentError::World(e) => Some(e),
            EnvironmentError::Reset(e) => Some(e),
            EnvironmentError::Act(e) => Some(e),
            EnvironmentError::Statistics(e) => Some(e),
            EnvironmentError::Swap(e) => Some(e),
            EnvironmentError::NonFiniteCommand { .. } => None,
        }
    }
}

/// The result of one episode, small and `Copy` so batches move no heap data.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EpisodeOutcome {
    /// The episode's return: the stage's reward weights applied to `terms`.
    pub episode_return: f64,
    /// Whether the paddle touched the ball.
    pub hit: bool,
    /// Hit, and the first bounce after the hit on the opponent's half (the paper's success).
    pub success: bool,
    /// See [`EpisodeTrace`]: the return by the rules, link contacts, the acceleration peak.
    pub legal_success: bool,
    /// Ball-link contacts in the episode.
    pub arm_contacts: u32,
    /// Largest realised |acceleration| / limit over joints and steps.
    pub max_acceleration_ratio: f64,
    /// Control steps the episode lasted.
    pub steps: usize,
    /// x of the throw's target landing point on the robot's side (m).
    pub landing_x: f64,
    /// See [`EpisodeTrace`]: where the throw lands and how fast it starts along y.
    pub landing_y: f64,
    /// The throw's initial velocity along y (m/s).
    pub throw_vy: f64,
    /// The simulator reported an invalid ball state (counted as a miss of the return).
    pub invalid_state: bool,
    /// The stroke of the hit (the paddle face at contact); `None` without a hit.
    pub stroke: Option<Stroke>,
    /// The unweighted reward terms.
    pub terms: RewardTerms,
    /// The episode's V, A and J figures.
    pub smoothness: EpisodeSmoothness,
    /// The episode's joint position extremes, for JR.
    pub joint_range: JointRange,
    /// Statistics of the raw observations the policy saw.
    pub obs_stats: ObsStats,
}

impl EpisodeOutcome {
    /// The outcome of a finished episode: its trace scored under `thresholds` and
    /// weighted by `weights`, with the observation statistics it gathered.
    pub fn of(
        trace: &EpisodeTrace<'_>,
        obs_sums: &ObsSums,
        weights: &RewardWeights,
        thresholds: &RewardThresholds,
    ) -> EpisodeOutcome {
        let scores = score_episode(trace, thresholds);
        let terms = scores.terms;
        EpisodeOutcome {
            smoothness: scores.smoothness,
            joint_range: scores.joint_range,
            episode_return: weights.total(&terms),
            hit: trace.hit,
            success: trace.success,
            legal_success: trace.legal_success,
            arm_contacts: trace.arm_contacts,
            max_acceleration_ratio: trace.max_acceleration_ratio,
            steps: trace.steps(),
            landing_x: trace.landing_x,
            landing_y: trace.landing_y,
            throw_vy: trace.throw_vy,
            invalid_state: trace.invalid_state,
            stroke: Stroke::of_episode(trace),
            terms,
            obs_stats: obs_sums.to_stats(),
        }
    }
}

/// One environment and one policy.
struct Lane<E> {
    env: E,
    policy: Policy,
    candidate: Vec<f32>,
}

/// An episode a lane is in the middle of.
struct Running {
    job: usize,
    observation: Observation,
    obs_sums: ObsSums,
}

impl<E: Environment> Lane<E> {
    fn new(env: E, params: &PolicyParams) -> Self {
        Self {
            env,
            policy: Policy::new(params),
            candidate: params.flat().to_vec(),
        }
    }

    fn load_parameters(&mut self, theta: &[f32], direction: Option<(&[f32], f32)>) {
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

    /// Resets the environment and the policy for episode `job`.
    fn start(&mut self, job: usize, episode_seed: u64) -> Result<Running, EnvironmentError> {
        let observation = self.env.reset(episode_seed)?;
        self.policy.reset();
        Ok(Running {
            job,
            observation,
            obs_sums: ObsSums::new(),
        })
    }

    /// Counts the current observation into the episode's statistics.
    #[inline(always)]
    fn observe(running: &mut Running) -> Result<[f32; OBS_LEN], EnvironmentError> {
        running
            .obs_sums
            .push(&running.observation.to_array())
            .map_err(EnvironmentError::Statistics)?;
        Ok(running.observation.to_f32())
    }

    /// Applies the policy's answer; `Ok(false)` once the episode is over.
    #[inline(always)]
    fn advance(
        &mut self,
        running: &mut Running,
        actions: Result<[f32; JOINT_COUNT], rally_policy::ActError>,
    ) -> Result<bool, EnvironmentError> {
        let actions = actions.map_err(EnvironmentError::Act)?;
        match self.env.step(&actions_to_velocities(&actions))? {
            Some(next) => {
                running.observation = next;
                Ok(true)
            }
            None => Ok(false),
        }
    }

    /// The finished episode's outcome.
    fn outcome(
        &self,
        obs_sums: &ObsSums,
        weights: &RewardWeights,
        thresholds: &RewardThresholds,
    ) -> EpisodeOutcome {
        EpisodeOutcome::of(&self.env.trace(), obs_sums, weights, thresholds)
    }
}

/// One environment and one policy, or two of each: a paired worker runs two episodes
/// at a time in lock step and evaluates both policies together
/// ([`Policy::act_pair`]), because a policy step is bound by the latency of its
/// dependency chains and two interleaved steps cost little more than one. Every
/// episode's outcome is the one [`Worker::run_episode`] gives (tests/rollout_pairs.rs).
pub struct Worker<E> {
    lanes: Vec<Lane<E>>,
}

impl<E: Environment> Worker<E> {
    /// A worker with one environment, its policy built from `params`.
    pub fn new(env: E, params: &PolicyParams) -> Self {
        Self {
            lanes: vec![Lane::new(env, params)],
        }
    }

    /// A worker that runs two episodes at a time, one in each environment.
    pub fn paired(first: E, second: E, params: &PolicyParams) -> Self {
        Self {
            lanes: vec![Lane::new(first, params), Lane::new(second, params)],
        }
    }

    /// The first lane's environment (the one [`Worker::run_episode`] uses).
    pub fn environment(&self) -> &E {
        &self.lanes[0].env
    }

    /// Switches every lane's environment to the throw distribution `ball`.
    pub fn set_ball(&mut self, ball: BallDistribution) -> Result<(), EnvironmentError> {
        for lane in &mut self.lanes {
            lane.env.set_ball(ball)?;
        }
        Ok(())
    }

    /// Every lane's policy gets this action filter (a curriculum stage's).
    pub fn set_action_filter(&mut self, filter: Option<rally_policy::ActionFilter>) {
        for lane in &mut self.lanes {
            lane.policy.set_action_filter(filter);
        }
    }

    /// Every lane's policy normalizes observations with `normalizer` (frozen until set again).
    pub fn set_normalizer(&mut self, normalizer: Normalizer) {
        for lane in &mut self.lanes {
            lane.policy.set_normalizer(normalizer);
        }
    }

    /// Loads `theta + scale * direction` (a zero scale loads theta itself) into the
    /// first environment's policy and ends any episode in progress (the next
    /// `run_episode` starts one).
    pub fn load_parameters(&mut self, theta: &[f32], direction: Option<(&[f32], f32)>) {
        self.lanes[0].load_parameters(theta, direction);
    }

    /// Runs one episode with the loaded parameters in the first environment.
    pub fn run_episode(
        &mut self,
        episode_seed: u64,
        weights: &RewardWeights,
        thresholds: &RewardThresholds,
    ) -> Result<EpisodeOutcome, EnvironmentError> {
        let lane = &mut self.lanes[0];
        let mut running = lane.start(0, episode_seed)?;
        loop {
            let input = Lane::<E>::observe(&mut running)?;
            let actions = lane.policy.act(&input);
            if !lane.advance(&mut running, actions)? {
                break;
            }
        }
        Ok(lane.outcome(&running.obs_sums, weights, thresholds))
    }

    /// Runs jobs taken from `take` until it returns `None`, two at a time on a paired
    /// worker; returns (job index, result) in the order they finished.
    fn run_jobs<'a>(
        &mut self,
        take: &dyn Fn() -> Option<(usize, Job)>,
        failed: &AtomicBool,
        theta: &[f32],
        direction: &dyn Fn(usize) -> &'a [f32],
        weights: &RewardWeights,
        thresholds: &RewardThresholds,
    ) -> Vec<(usize, Result<EpisodeOutcome, EnvironmentError>)> {
        let mut done = Vec::new();
        // Any failure stops every thread from taking more jobs.
        let mut record = |index: usize, result: Result<EpisodeOutcome, EnvironmentError>| {
            if result.is_err() {
                failed.store(true, Ordering::Relaxed);
            }
            done.push((index, result));
        };
        if self.lanes.len() == 1 {
            while let Some((index, job)) = take() {
                self.load_parameters(theta, job.direction.map(|(k, s)| (direction(k), s)));
                let result = self.run_episode(job.episode_seed, weights, thresholds);
                record(index, result);
            }
            return done;
        }
        let [first, second] = &mut self.lanes[..] else {
            unreachable!("a worker has one or two lanes")
        };
        let mut lanes = [first, second];
        let mut running: [Option<Running>; 2] = [None, None];
        loop {
            for (lane, slot) in lanes.iter_mut().zip(&mut running) {
                while slot.is_none() {
                    let Some((index, job)) = take() else { break };
                    lane.load_parameters(theta, job.direction.map(|(k, s)| (direction(k), s)));
                    match lane.start(index, job.episode_seed) {
                        Ok(started) => *slot = Some(started),
                        Err(error) => record(index, Err(error)),
                    }
                }
            }
            // The observations the policies see this step (a lane whose statistics
            // refuse its observation ends with that error and takes no step).
            let mut inputs: [Option<[f32; OBS_LEN]>; 2] = [None, None];
            for (input, slot) in inputs.iter_mut().zip(&mut running) {
                if let Some(current) = slot {
                    match Lane::<E>::observe(current) {
                        Ok(x) => *input = Some(x),
                        Err(error) => {
                            record(current.job, Err(error));
                            *slot = None;
                        }
                    }
                }
            }
            let [lane_a, lane_b] = &mut lanes;
            let actions = match (&inputs[0], &inputs[1]) {
                (Some(a), Some(b)) => {
                    let [x, y] = Policy::act_pair(&mut lane_a.policy, &mut lane_b.policy, [a, b]);
                    [Some(x), Some(y)]
                }
                (Some(a), None) => [Some(lane_a.policy.act(a)), None],
                (None, Some(b)) => [None, Some(lane_b.policy.act(b))],
                (None, None) => {
                    if running.iter().all(Option::is_none) {
                        return done;
                    }
                    continue;
                }
            };
            for ((lane, slot), actions) in lanes.iter_mut().zip(&mut running).zip(actions) {
                let (Some(current), Some(actions)) = (slot.as_mut(), actions) else {
                    continue;
                };
                match lane.advance(current, actions) {
                    Ok(true) => {}
                    Ok(false) => {
                        let finished = slot.take().expect("running");
                        let outcome = lane.outcome(&finished.obs_sums, weights, thresholds);
                        record(finished.job, Ok(outcome));
                    }
                    Err(error) => {
                        record(current.job, Err(error));
                        *slot = None;
                    }
                }
            }
        }
    }
}

/// What one job of a batch runs: the parameters (theta, or theta + scale * direction k of
/// the batch's direction table) and the episode seed.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Job {
    /// `Some((k, scale))`: run theta + scale * direction k (scale is +-sigma for ES); `None`:
    /// theta itself.
    pub direction: Option<(usize, f32)>,
    /// Seed of the episode's throw and perturbations.
    pub episode_seed: u64,
}

/// Per-thread workers, kept for the whole run.
pub struct WorkerPool<E> {
    workers: Vec<Worker<E>>,
}

impl<E: Environment> WorkerPool<E> {
    /// A pool of these workers, one per thread; panics without any.
    pub fn new(workers: Vec<Worker<E>>) -> Self {
        assert!(!workers.is_empty(), "a pool needs at least one worker");
        Self { workers }
    }

    /// Worker threads (one per worker).
    pub fn threads(&self) -> usize {
        self.workers.len()
    }

    /// The workers, to configure them (ball, normalizer, action filter) between batches.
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
        let take = || {
            let index = next.fetch_add(1, Ordering::Relaxed);
            (index < jobs.len() && !failed.load(Ordering::Relaxed)).then(|| (index, jobs[index]))
        };
        let run_jobs = |worker: &mut Worker<E>| {
            worker.run_jobs(&take, &failed, theta, direction, weights, thresholds)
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
