//! Rollouts over several processes (ranks, as `mpirun` starts them): how a batch is split,
//! what rank 0 sends the others for each batch, what they send back, and the loop a worker
//! rank runs. There is no MPI here: a transport ([`Coordinator`], [`Follower`]; the
//! `trainer` binary's runs over MPI) only moves bytes. Everything that decides a result is
//! this module and the rollout code every rank shares, and rank 0 puts the outcomes back in
//! job order before anything reads them, so a run's results do not depend on the number of
//! ranks (nor, as before, on the threads of each).
//!
//! What crosses the wire per batch: rank 0 broadcasts an [`Order`] (the run and stage it
//! belongs to, the perturbation key, how to derive the episode seeds, the parameters and
//! the frozen normalizer: about 4.5 kB for the paper's 976-parameter CNN); every other
//! rank answers with the outcomes of its share, as few fields as the batch needs (for an
//! ES update: return, hit and success flags and the episode's observation statistics,
//! 193 bytes an episode). Perturbation vectors never cross it: every rank regenerates them
//! from the key.

use std::borrow::Cow;
use std::ops::Range;
use std::time::Instant;

use rally_contract::hash::Fnv1a;
use rally_contract::robot::{JOINT_COUNT, OBS_LEN};
use rally_policy::{Normalizer, ObsStats, PolicyParams};
use rally_sim::SimConfig;
use serde::Serialize;

use crate::config::Experiment;
use crate::es::{EsConfig, EsPipeline};
use crate::rewards::{REWARD_TERM_COUNT, RewardTerms, RewardThresholds, RewardWeights};
use crate::rollout::{Environment, EnvironmentError, EpisodeOutcome, Job, Worker, WorkerPool};
use crate::seeds;
use crate::smoothness::{EpisodeSmoothness, JointRange};
use crate::stroke::Stroke;

/// Groups `[start, end)` of `groups` that rank `rank` of `ranks` runs: contiguous, in rank
/// order, their sizes differing by at most one.
pub fn share(groups: usize, ranks: usize, rank: usize) -> Range<usize> {
    let ranks = ranks.max(1);
    (groups * rank / ranks)..(groups * (rank + 1) / ranks)
}

/// The jobs of a batch, as every rank derives them (so only this, not one seed a job,
/// crosses the wire).
#[derive(Clone, Debug, PartialEq)]
pub enum JobPlan {
    /// An ES update's rollouts, ordered (direction, sign, repeat); a group is one
    /// direction (its 2 x repeats episodes). `replays` holds (direction x repeats + repeat,
    /// episode seed), sorted, for the throws that replay a missed one (both signs).
    Train {
        /// The run seed the episode seeds derive from.
        run_seed: u64,
        /// The update the rollouts belong to (the count of updates done before it).
        update: u64,
        /// N: directions of the update.
        directions: u32,
        /// Rollouts per direction and sign.
        repeats: u32,
        /// Perturbation scale: job parameters are theta +- sigma x direction.
        sigma: f64,
        /// (direction x repeats + repeat, episode seed) of the replayed throws, sorted by slot.
        replays: Vec<(u32, u64)>,
    },
    /// The periodic check of the unperturbed policy after update `update`.
    Check {
        /// The run seed the check seeds derive from.
        run_seed: u64,
        /// The update after which the check runs.
        update: u64,
        /// Check episodes.
        episodes: u32,
    },
    /// Evaluation throws (`seeds::eval_episode`).
    Eval {
        /// The evaluation seed the throws derive from.
        eval_seed: u64,
        /// Evaluation throws.
        episodes: u64,
    },
}

impl JobPlan {
    /// Jobs per group (the unit the batch is split in).
    pub fn group(&self) -> usize {
        match self {
            JobPlan::Train { repeats, .. } => 2 * *repeats as usize,
            _ => 1,
        }
    }

    /// Groups in the batch (directions of an update, else episodes).
    pub fn groups(&self) -> usize {
        match self {
            JobPlan::Train { directions, .. } => *directions as usize,
            JobPlan::Check { episodes, .. } => *episodes as usize,
            JobPlan::Eval { episodes, .. } => *episodes as usize,
        }
    }

    /// Jobs in the batch.
    pub fn len(&self) -> usize {
        self.group() * self.groups()
    }

    /// Whether the batch has no jobs.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The job indices of groups `groups`.
    pub fn job_range(&self, groups: Range<usize>) -> Range<usize> {
        groups.start * self.group()..groups.end * self.group()
    }

    /// Whether job `index` replays a missed throw.
    pub fn replayed(&self, index: usize) -> bool {
        match self {
            JobPlan::Train {
                repeats, replays, ..
            } => {
                let repeats = *repeats as usize;
                let (direction, within) = (index / (2 * repeats), index % (2 * repeats));
                let slot = (direction * repeats + within % repeats) as u32;
                replays.binary_search_by_key(&slot, |&(s, _)| s).is_ok()
            }
            _ => false,
        }
    }

    /// Appends the jobs of groups `groups` to `out`.
    pub fn jobs(&self, groups: Range<usize>, out: &mut Vec<Job>) {
        match self {
            JobPlan::Train {
                run_seed,
                update,
                repeats,
                sigma,
                replays,
                ..
            } => {
                for d in groups {
                    for sign in [1.0f32, -1.0] {
                        for r in 0..*repeats {
                            let d32 = d as u32;
                            let slot = d32 * repeats + r;
                            let replayed = replays
                                .binary_search_by_key(&slot, |&(s, _)| s)
                                .ok()
                                .map(|at| replays[at].1);
                            out.push(Job {
                                direction: Some((d, sign * *sigma as f32)),
                                episode_seed: replayed.unwrap_or_else(|| {
                                    seeds::train_episode(*run_seed, *update, d32, r)
                                }),
                            });
                        }
                    }
                }
            }
            JobPlan::Check {
                run_seed, update, ..
            } => out.extend(groups.map(|k| Job {
                direction: None,
                episode_seed: seeds::check_episode(*run_seed, *update, k as u32),
            })),
            JobPlan::Eval { eval_seed, .. } => out.extend(groups.map(|i| Job {
                direction: None,
                episode_seed: seeds::eval_episode(*eval_seed, i as u64),
            })),
        }
    }
}

/// Which fields of an outcome a batch's reader needs (so the wire carries no others).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Detail {
    /// Return, flags: the periodic check.
    Summary,
    /// Return, flags and the observation statistics: an ES update.
    Training,
    /// Everything: an evaluation report.
    Full,
}

/// The setting a batch runs in, which every rank resolves on its own from the files and
/// arguments it was started with (identical on every rank: [`digest`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Context {
    /// Stage `stage` of run `run` (0 for `trainer train`; the plan's index for a suite).
    Stage {
        /// The run's index (0 for `trainer train`, the plan's index in a suite).
        run: u32,
        /// The curriculum stage (0-based).
        stage: u32,
    },
    /// An evaluation of run `run`'s policy (`trainer eval`: 0), under the paper's
    /// disturbances or not.
    Eval {
        /// The run's index (0 for `trainer eval`).
        run: u32,
        /// Whether the simulator runs with the paper's disturbances.
        disturbed: bool,
    },
}

/// One batch: what every rank needs to run its share.
#[derive(Clone, Debug, PartialEq)]
pub struct Order<'a> {
    /// What the batch belongs to; every rank resolves it to the same [`Setting`].
    pub context: Context,
    /// How to derive the batch's jobs.
    pub plan: Cow<'a, JobPlan>,
    /// The update's perturbation key (directions of the context's ES settings), if any.
    pub key: Option<u64>,
    /// The policy's flat parameters, which the jobs perturb or run as they are.
    pub theta: Cow<'a, [f32]>,
    /// The observation normalizer, frozen for the batch.
    pub normalizer: Normalizer,
    /// Which outcome fields the other ranks send back.
    pub detail: Detail,
}

/// What rank 0 sends (one a batch, so the size of a `Batch` does not matter).
#[derive(Clone, Debug, PartialEq)]
#[allow(clippy::large_enum_variant)]
pub enum Message<'a> {
    /// Run your share of this batch and answer with its outcomes.
    Batch(Order<'a>),
    /// The run is over: leave the loop.
    Stop,
}

/// A resolved [`Context`]: the simulator, the policy (architecture and action filter; the
/// parameters and normalizer come with each order), the reward weights and thresholds,
/// and the ES settings whose directions an order's key names.
#[derive(Clone, Debug)]
pub struct Setting {
    /// The simulator configuration of the context (throws, robot model, disturbances).
    pub sim: SimConfig,
    /// The policy as built for the context: architecture and action filter.
    pub template: PolicyParams,
    /// Reward weights the returns are computed with.
    pub weights: RewardWeights,
    /// Reward thresholds the terms are computed with.
    pub thresholds: RewardThresholds,
    /// The ES settings whose directions an order's key names; `None` for evaluations.
    pub es: Option<EsConfig>,
}

impl Setting {
    /// Stage `stage` of `experiment`, as its `Trainer` runs it.
    pub fn of_stage(experiment: &Experiment, stage: usize) -> Result<Setting, SettingError> {
        let Some(s) = experiment.stages.get(stage) else {
            return Err(SettingError::NoSuchStage {
                stage,
                experiment: experiment.name.clone(),
                stages: experiment.stages.len(),
            });
        };
        let mut template =
            crate::train::initial_params(experiment).map_err(SettingError::Policy)?;
        template
            .set_action_filter_hz(experiment.stage_action_filter_hz(stage))
            .map_err(SettingError::ActionFilter)?;
        Ok(Setting {
            sim: experiment
                .sim_config(s.ball)
                .map_err(SettingError::Simulator)?,
            template,
            weights: s.rewards,
            thresholds: experiment
                .stage_thresholds(stage)
                .map_err(SettingError::Thresholds)?,
            es: Some(s.es_config(&experiment.es)),
        })
    }

    /// An evaluation of `policy` (its action filter in force) on `sim`: every reward
    /// weight off, as `eval::run_fixed_policy` runs it.
    pub fn evaluation(sim: SimConfig, policy: &PolicyParams) -> Setting {
        Setting {
            sim,
            template: policy.clone(),
            weights: RewardWeights::default(),
            thresholds: RewardThresholds::default(),
            es: None,
        }
    }
}

/// Why [`Setting::of_stage`] could not build a stage's setting.
#[derive(Debug)]
pub enum SettingError {
    /// The experiment has no such stage.
    NoSuchStage {
        /// The stage asked for.
        stage: usize,
        /// The experiment's name.
        experiment: String,
        /// Stages the experiment has.
        stages: usize,
    },
    /// The experiment's initial policy could not be built.
    Policy(crate::train::TrainError),
    /// The stage's `action_filter_hz` was refused.
    ActionFilter(rally_policy::FilterError),
    /// The stage's simulator configuration was refused.
    Simulator(crate::config::SimConfigError),
    /// The stage's reward thresholds were refused.
    Thresholds(crate::config::ThresholdsError),
}

impl std::fmt::Display for SettingError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            SettingError::NoSuchStage {
                stage,
                experiment,
                stages,
            } => write!(
                f,
                "stage {stage} of experiment \"{experiment}\", which has {stages}"
            ),
            SettingError::Policy(e) => write!(f, "{e}"),
            SettingError::ActionFilter(e) => write!(f, "action_filter_hz: {e}"),
            SettingError::Simulator(e) => write!(f, "{e}"),
            SettingError::Thresholds(e) => write!(f, "{e}"),
        }
    }
}

impl std::error::Error for SettingError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            SettingError::NoSuchStage { .. } => None,
            SettingError::Policy(e) => Some(e),
            SettingError::ActionFilter(e) => Some(e),
            SettingError::Simulator(e) => Some(e),
            SettingError::Thresholds(e) => Some(e),
        }
    }
}

/// The kind of job a follower serves, for [`ResolveError::UnexpectedOrder`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum JobKind {
    /// `trainer suite run`.
    Suite,
    /// `trainer train`.
    Training,
    /// `trainer eval`.
    Evaluation,
}

/// Why a follower could not resolve an order's [`Context`] to a [`Setting`] (the `resolve`
/// of [`serve`] in the `trainer` binary).
#[derive(Debug)]
pub enum ResolveError {
    /// The stage's setting could not be built.
    Stage(SettingError),
    /// The order names a run the suite's plan does not have.
    NoSuchRun {
        /// The run asked for.
        run: u32,
        /// Runs in the plan.
        runs: usize,
    },
    /// The order's context is not one the job serves (an evaluation's context other than
    /// its own counts as a training order, as the message says).
    UnexpectedOrder {
        /// The order's context.
        context: Context,
        /// The job this rank serves.
        job: JobKind,
    },
}

impl std::fmt::Display for ResolveError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ResolveError::Stage(e) => write!(f, "{e}"),
            ResolveError::NoSuchRun { run, runs } => write!(f, "run {run} of a plan of {runs}"),
            // Named by the job: the kind of order it does not serve.
            ResolveError::UnexpectedOrder { job, .. } => f.write_str(match job {
                JobKind::Suite => "an evaluation order in a suite run",
                JobKind::Training => "an evaluation order in a training job",
                JobKind::Evaluation => "a training order in an evaluation job",
            }),
        }
    }
}

impl std::error::Error for ResolveError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            ResolveError::Stage(e) => Some(e),
            ResolveError::NoSuchRun { .. } | ResolveError::UnexpectedOrder { .. } => None,
        }
    }
}

impl From<SettingError> for ResolveError {
    fn from(e: SettingError) -> Self {
        ResolveError::Stage(e)
    }
}

/// A transport failure, or what another rank reported; one line.
#[derive(Debug, Clone, PartialEq)]
pub enum DistributedError {
    /// The transport failed (its own one-line message).
    Transport(String),
    /// Rank 0's message could not be read on this rank.
    Message(WireError),
    /// Rank `rank` reported an error, or sent bytes that are not a reply.
    Reply {
        /// The rank that sent the reply.
        rank: usize,
        /// What was wrong.
        error: ReplyError,
    },
    /// Rank `rank` sent outcomes for another number of jobs than its share.
    ShareSize {
        /// The rank that sent them.
        rank: usize,
        /// Outcomes it sent.
        sent: usize,
        /// Jobs of its share.
        share: usize,
    },
    /// The job was refused at the start (rank 0's verdict, which every rank receives as text).
    Refused(String),
}

impl std::fmt::Display for DistributedError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            DistributedError::Transport(message) | DistributedError::Refused(message) => {
                f.write_str(message)
            }
            DistributedError::Message(e) => write!(f, "a message from rank 0: {e}"),
            DistributedError::Reply { rank, error } => write!(f, "rank {rank}: {error}"),
            DistributedError::ShareSize { rank, sent, share } => {
                write!(f, "rank {rank} sent {sent} outcomes for a share of {share}")
            }
        }
    }
}

impl std::error::Error for DistributedError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            DistributedError::Message(e) => Some(e),
            DistributedError::Reply { error, .. } => Some(error),
            _ => None,
        }
    }
}

/// Rank 0's end of the transport. A rank that does not answer within the transport's
/// time limit ends the job there (naming the rank): these calls return only with the
/// answers.
pub trait Coordinator {
    /// Ranks in the job, this one included.
    fn ranks(&self) -> usize;
    /// Sends `message` to every other rank.
    fn broadcast(&mut self, message: &[u8]) -> Result<(), DistributedError>;
    /// One message from each of ranks 1.., in rank order.
    fn gather(&mut self) -> Result<Vec<Vec<u8>>, DistributedError>;
}

/// The end of the transport on ranks 1...
pub trait Follower {
    /// This process's rank, 1 or more.
    fn rank(&self) -> usize;
    /// Ranks in the job, rank 0 included.
    fn ranks(&self) -> usize;
    /// The next broadcast of rank 0.
    fn receive(&mut self) -> Result<Vec<u8>, DistributedError>;
    /// Sends `message` to rank 0 (its next `gather`).
    fn reply(&mut self, message: &[u8]) -> Result<(), DistributedError>;
}

/// What the batches of a run cost, as rank 0 saw it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Traffic {
    /// Batches run.
    pub batches: u64,
    /// Bytes rank 0 broadcast (each other rank receives them once).
    pub broadcast_bytes: u64,
    /// Bytes ranks 1.. sent back, all together.
    pub gathered_bytes: u64,
    /// Rank 0's own share of the rollouts.
    pub own_rollouts_s: f64,
    /// Encoding orders and decoding answers on rank 0.
    pub serialize_s: f64,
    /// In the broadcast.
    pub broadcast_s: f64,
    /// Waiting for the other ranks after its own share.
    pub wait_s: f64,
}

/// A trainer's or evaluation's link to the other ranks, on rank 0.
pub struct Distribution {
    link: Box<dyn Coordinator>,
    traffic: Traffic,
    /// Decoded outcomes of the other ranks, reused.
    received: Vec<EpisodeOutcome>,
}

impl Distribution {
    /// Rank 0's side of a job over `link`.
    pub fn new(link: Box<dyn Coordinator>) -> Self {
        Self {
            link,
            traffic: Traffic::default(),
            received: Vec::new(),
        }
    }

    /// Ranks in the job, rank 0 included.
    pub fn ranks(&self) -> usize {
        self.link.ranks()
    }

    /// What the batches so far cost.
    pub fn traffic(&self) -> Traffic {
        self.traffic
    }

    /// Tells every other rank that the work is over.
    pub fn stop(&mut self) -> Result<(), DistributedError> {
        self.link.broadcast(&encode_message(&Message::Stop))
    }

    /// The transport itself (for a handshake or the end of a job).
    pub fn link_mut(&mut self) -> &mut dyn Coordinator {
        self.link.as_mut()
    }

    /// Gives the transport back (for the next run of a suite, or the end of the job).
    pub fn into_link(self) -> Box<dyn Coordinator> {
        self.link
    }
}

/// Why a batch failed.
#[derive(Debug)]
pub enum BatchError {
    /// An episode could not be run on this rank.
    Environment(EnvironmentError),
    /// Another rank failed (its message names it) or the transport did.
    Distributed(DistributedError),
}

impl std::fmt::Display for BatchError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            BatchError::Environment(e) => write!(f, "{e}"),
            BatchError::Distributed(e) => write!(f, "{e}"),
        }
    }
}

impl std::error::Error for BatchError {}

impl From<EnvironmentError> for BatchError {
    fn from(e: EnvironmentError) -> Self {
        BatchError::Environment(e)
    }
}

/// Runs the batch `order` whose jobs are `jobs` (the expansion of `order.plan`): on
/// `pool` alone, or with `distribution` over every rank (this one, rank 0, runs the first
/// share). `outcomes[i]` is job i's result either way.
#[allow(clippy::too_many_arguments)]
pub fn run_batch<'a, E: Environment>(
    distribution: Option<&mut Distribution>,
    order: &Order<'_>,
    jobs: &[Job],
    pool: &mut WorkerPool<E>,
    directions: &(dyn Fn(usize) -> &'a [f32] + Sync),
    weights: &RewardWeights,
    thresholds: &RewardThresholds,
    outcomes: &mut Vec<EpisodeOutcome>,
) -> Result<(), BatchError> {
    debug_assert_eq!(jobs.len(), order.plan.len());
    for worker in pool.workers_mut() {
        worker.set_normalizer(order.normalizer);
    }
    let Some(distribution) = distribution else {
        pool.run(
            jobs,
            &order.theta,
            directions,
            weights,
            thresholds,
            outcomes,
        )?;
        return Ok(());
    };
    let ranks = distribution.ranks();
    if ranks == 1 {
        // `mpirun -n 1`: the rollouts alone, timed as a share.
        let started = Instant::now();
        pool.run(
            jobs,
            &order.theta,
            directions,
            weights,
            thresholds,
            outcomes,
        )?;
        distribution.traffic.own_rollouts_s += started.elapsed().as_secs_f64();
        distribution.traffic.batches += 1;
        return Ok(());
    }
    let traffic = &mut distribution.traffic;
    let started = Instant::now();
    let message = encode_message(&Message::Batch(order.clone()));
    let encoded = Instant::now();
    distribution
        .link
        .broadcast(&message)
        .map_err(BatchError::Distributed)?;
    let sent = Instant::now();
    let own = order.plan.job_range(share(order.plan.groups(), ranks, 0));
    pool.run(
        &jobs[own.clone()],
        &order.theta,
        directions,
        weights,
        thresholds,
        outcomes,
    )?;
    let rolled = Instant::now();
    let replies = distribution
        .link
        .gather()
        .map_err(BatchError::Distributed)?;
    let gathered = Instant::now();
    for (index, reply) in replies.iter().enumerate() {
        let rank = index + 1;
        let expected = order
            .plan
            .job_range(share(order.plan.groups(), ranks, rank));
        decode_reply(reply, order.detail, &mut distribution.received)
            .map_err(|error| BatchError::Distributed(DistributedError::Reply { rank, error }))?;
        if distribution.received.len() != expected.len() {
            return Err(BatchError::Distributed(DistributedError::ShareSize {
                rank,
                sent: distribution.received.len(),
                share: expected.len(),
            }));
        }
        outcomes.extend_from_slice(&distribution.received);
        traffic.gathered_bytes += reply.len() as u64;
    }
    let decoded = Instant::now();
    traffic.batches += 1;
    traffic.broadcast_bytes += message.len() as u64;
    traffic.serialize_s += (encoded - started).as_secs_f64() + (decoded - gathered).as_secs_f64();
    traffic.broadcast_s += (sent - encoded).as_secs_f64();
    traffic.own_rollouts_s += (rolled - sent).as_secs_f64();
    traffic.wait_s += (gathered - rolled).as_secs_f64();
    Ok(())
}

/// The loop of ranks 1..: runs its share of every batch rank 0 sends until it says stop.
/// `resolve` turns a batch's context into its setting (from the files this rank loaded);
/// `make_env` builds one environment of a setting. A failure of this rank's episodes or
/// setting is sent to rank 0 (as its one line: the error crosses the wire as text), which
/// ends the run with it; a transport failure returns.
pub fn serve<E: Environment, R: std::fmt::Display>(
    follower: &mut dyn Follower,
    threads: usize,
    resolve: &mut dyn FnMut(&Context) -> Result<Setting, R>,
    make_env: &dyn Fn(&Setting) -> Result<E, EnvironmentError>,
) -> Result<(), DistributedError> {
    let (rank, ranks) = (follower.rank(), follower.ranks());
    let mut current: Option<(Context, Setting, WorkerPool<E>)> = None;
    let mut pipeline = EsPipeline::default();
    let mut jobs = Vec::new();
    let mut outcomes = Vec::new();
    loop {
        let bytes = follower.receive()?;
        let order = match decode_message(&bytes).map_err(DistributedError::Message)? {
            Message::Stop => return Ok(()),
            Message::Batch(order) => order,
        };
        let result = (|| -> Result<(), ShareError<R>> {
            if current.as_ref().is_none_or(|(c, _, _)| *c != order.context) {
                current = None;
                let setting = resolve(&order.context).map_err(ShareError::Resolve)?;
                let workers = (0..threads.max(1))
                    .map(|_| {
                        Ok(Worker::paired(
                            make_env(&setting)?,
                            make_env(&setting)?,
                            &setting.template,
                        ))
                    })
                    .collect::<Result<Vec<_>, EnvironmentError>>()
                    .map_err(ShareError::Environment)?;
                current = Some((order.context, setting, WorkerPool::new(workers)));
            }
            let (_, setting, pool) = current.as_mut().expect("resolved above");
            let groups = share(order.plan.groups(), ranks, rank);
            let rows = groups.clone();
            jobs.clear();
            order.plan.jobs(groups, &mut jobs);
            let perturbations = match order.key {
                Some(key) => {
                    let es = setting.es.as_ref().ok_or(ShareError::NoEs)?;
                    // This rank's directions only (jobs of a training plan name them).
                    Some(pipeline.perturbations_rows(es, key, order.theta.len(), rows))
                }
                None => None,
            };
            for worker in pool.workers_mut() {
                worker.set_normalizer(order.normalizer);
            }
            let table = |k: usize| -> &[f32] { perturbations.map_or(&[], |p| p.direction(k)) };
            pool.run(
                &jobs,
                &order.theta,
                &table,
                &setting.weights,
                &setting.thresholds,
                &mut outcomes,
            )
            .map_err(ShareError::Environment)
        })();
        let reply = match result {
            Ok(()) => encode_reply(Ok(&outcomes), order.detail),
            // The wire boundary: rank 0 receives the error as its one line.
            Err(error) => encode_reply(Err(&error.to_string()), order.detail),
        };
        follower.reply(&reply)?;
    }
}

/// Why a follower could not run its share of a batch (sent to rank 0 as its one line).
#[derive(Debug)]
enum ShareError<R> {
    /// The order's context could not be resolved to a setting.
    Resolve(R),
    /// An environment could not be built or an episode could not be run.
    Environment(EnvironmentError),
    /// The order carries a perturbation key for a setting without ES settings.
    NoEs,
}

impl<R: std::fmt::Display> std::fmt::Display for ShareError<R> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ShareError::Resolve(e) => write!(f, "{e}"),
            ShareError::Environment(e) => write!(f, "{e}"),
            ShareError::NoEs => f.write_str("an order with perturbations for a setting without ES"),
        }
    }
}

/// The start of every distributed command: every rank sends rank 0 the digest of what it
/// loaded (experiment files, the arguments that decide results), or why it could not load
/// it, and rank 0 refuses the job on every rank if any rank failed or differs from it.
/// `what` names what the digest covers, for the message.
pub fn handshake_coordinator(
    link: &mut dyn Coordinator,
    own: Result<&str, &str>,
    what: &str,
) -> Result<(), DistributedError> {
    let replies = link.gather()?;
    let mut problems = Vec::new();
    let mut differing = Vec::new();
    if let Err(message) = own {
        problems.push(message.to_string());
    }
    for (index, reply) in replies.iter().enumerate() {
        let rank = index + 1;
        match reply.strip_prefix(b"!") {
            Some(error) => {
                problems.push(format!("rank {rank}: {}", String::from_utf8_lossy(error)))
            }
            None => {
                if let Ok(digest) = own
                    && reply.as_slice() != digest.as_bytes()
                {
                    differing.push(format!("rank {rank}"));
                }
            }
        }
    }
    if !differing.is_empty() {
        problems.push(format!(
            "{what} differs between ranks: {} loaded another than rank 0; every rank must load the same files with the same arguments",
            differing.join(", ")
        ));
    }
    if problems.is_empty() {
        link.broadcast(b"ok")?;
        return Ok(());
    }
    let message = problems.join("; ");
    link.broadcast(message.as_bytes())?;
    Err(DistributedError::Refused(message))
}

/// A follower's half of [`handshake_coordinator`]: `Err` with rank 0's verdict when the
/// job is refused.
pub fn handshake_follower(
    link: &mut dyn Follower,
    own: Result<&str, &str>,
) -> Result<(), DistributedError> {
    match own {
        Ok(digest) => link.reply(digest.as_bytes())?,
        Err(message) => link.reply(format!("!{message}").as_bytes())?,
    }
    let verdict = link.receive()?;
    if verdict == b"ok" {
        Ok(())
    } else {
        Err(DistributedError::Refused(
            String::from_utf8_lossy(&verdict).into_owned(),
        ))
    }
}

/// A hex digest of `text` (what a rank loaded, in a canonical form): four FNV-1a hashes of
/// the text, each behind its own lane byte, finalized: a 256-bit mismatch detector, not a
/// security measure.
pub fn digest(text: &str) -> String {
    (0u8..4)
        .map(|lane| {
            let mut hash = Fnv1a::new();
            hash.write(&[lane]);
            hash.write(text.as_bytes());
            format!("{:016x}", seeds::mix64(hash.value()))
        })
        .collect()
}

// ---- The wire format (little-endian, length-prefixed vectors) -------------------------

const MESSAGE_BATCH: u8 = 1;
const MESSAGE_STOP: u8 = 2;
const FLAG_HIT: u8 = 1;
const FLAG_SUCCESS: u8 = 2;
const FLAG_LEGAL: u8 = 4;
const FLAG_INVALID: u8 = 8;

#[derive(Default)]
struct Writer(Vec<u8>);

impl Writer {
    fn u8(&mut self, v: u8) {
        self.0.push(v);
    }
    fn u32(&mut self, v: u32) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn u64(&mut self, v: u64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn f32(&mut self, v: f32) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn f64(&mut self, v: f64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
}

struct Reader<'a> {
    bytes: &'a [u8],
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], WireError> {
        if self.bytes.len() < n {
            return Err(WireError::Truncated {
                needed: n,
                left: self.bytes.len(),
            });
        }
        let (head, rest) = self.bytes.split_at(n);
        self.bytes = rest;
        Ok(head)
    }
    fn u8(&mut self) -> Result<u8, WireError> {
        Ok(self.take(1)?[0])
    }
    fn u32(&mut self) -> Result<u32, WireError> {
        Ok(u32::from_le_bytes(
            self.take(4)?.try_into().expect("4 bytes"),
        ))
    }
    fn u64(&mut self) -> Result<u64, WireError> {
        Ok(u64::from_le_bytes(
            self.take(8)?.try_into().expect("8 bytes"),
        ))
    }
    fn f32(&mut self) -> Result<f32, WireError> {
        Ok(f32::from_le_bytes(
            self.take(4)?.try_into().expect("4 bytes"),
        ))
    }
    fn f64(&mut self) -> Result<f64, WireError> {
        Ok(f64::from_le_bytes(
            self.take(8)?.try_into().expect("8 bytes"),
        ))
    }
    /// A count of items of at least `item` bytes each, refused if the rest cannot hold them.
    fn count(&mut self, item: usize) -> Result<usize, WireError> {
        let n = self.u32()? as usize;
        if n.saturating_mul(item) > self.bytes.len() {
            return Err(WireError::CountTooLarge {
                count: n,
                item,
                left: self.bytes.len(),
            });
        }
        Ok(n)
    }
    fn end(&self) -> Result<(), WireError> {
        if self.bytes.is_empty() {
            Ok(())
        } else {
            Err(WireError::TrailingBytes {
                count: self.bytes.len(),
            })
        }
    }
}

/// Why bytes off the wire are not a message or reply of this format.
#[derive(Clone, Debug, PartialEq)]
pub enum WireError {
    /// A field needs more bytes than are left.
    Truncated {
        /// Bytes the field needs.
        needed: usize,
        /// Bytes left in the message.
        left: usize,
    },
    /// Bytes remain after the last field.
    TrailingBytes {
        /// How many.
        count: usize,
    },
    /// A vector's length prefix is more than the rest of the message can hold.
    CountTooLarge {
        /// The count read.
        count: usize,
        /// The least bytes of one item.
        item: usize,
        /// Bytes left in the message after the count.
        left: usize,
    },
    /// The first byte of a message is neither a batch nor a stop.
    UnknownMessageKind(u8),
    /// An order's context tag is neither a stage nor an evaluation.
    UnknownContextKind(u8),
    /// An order's detail tag is not one of [`Detail`]'s.
    UnknownDetail(u8),
    /// An order's job plan tag is not one of [`JobPlan`]'s.
    UnknownJobPlan(u8),
    /// An outcome's stroke tag is not none, forehand or backhand.
    UnknownStroke(u8),
    /// The first byte of a reply is neither outcomes nor an error.
    UnknownReplyKind(u8),
    /// An order's normalizer is not a valid one.
    Normalizer(rally_policy::NormalizerError),
}

impl std::fmt::Display for WireError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            WireError::Truncated { .. } => f.write_str("message ends early"),
            WireError::TrailingBytes { count } => write!(f, "{count} bytes after the end"),
            WireError::CountTooLarge { count, .. } => {
                write!(f, "a count of {count} that the message cannot hold")
            }
            WireError::UnknownMessageKind(kind) => write!(f, "unknown message kind {kind}"),
            WireError::UnknownContextKind(kind) => write!(f, "unknown context kind {kind}"),
            WireError::UnknownDetail(detail) => write!(f, "unknown detail {detail}"),
            WireError::UnknownJobPlan(plan) => write!(f, "unknown job plan {plan}"),
            WireError::UnknownStroke(stroke) => write!(f, "stroke {stroke} is not 0, 1 or 2"),
            WireError::UnknownReplyKind(kind) => write!(f, "unknown reply kind {kind}"),
            WireError::Normalizer(e) => write!(f, "{e}"),
        }
    }
}

impl std::error::Error for WireError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            WireError::Normalizer(e) => Some(e),
            _ => None,
        }
    }
}

/// Why a follower's reply gave no outcomes: it reported an error, or it is not a reply.
#[derive(Clone, Debug, PartialEq)]
pub enum ReplyError {
    /// The follower's one-line error, as it sent it (text: it crossed the wire).
    Reported(String),
    /// The bytes are not a reply of this format.
    Wire(WireError),
}

impl std::fmt::Display for ReplyError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ReplyError::Reported(message) => f.write_str(message),
            ReplyError::Wire(e) => write!(f, "{e}"),
        }
    }
}

impl std::error::Error for ReplyError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            ReplyError::Reported(_) => None,
            ReplyError::Wire(e) => Some(e),
        }
    }
}

impl From<WireError> for ReplyError {
    fn from(e: WireError) -> Self {
        ReplyError::Wire(e)
    }
}

/// The wire form of `message` (little-endian numbers).
pub fn encode_message(message: &Message<'_>) -> Vec<u8> {
    let mut w = Writer::default();
    let Message::Batch(order) = message else {
        w.u8(MESSAGE_STOP);
        return w.0;
    };
    w.u8(MESSAGE_BATCH);
    match order.context {
        Context::Stage { run, stage } => {
            w.u8(0);
            w.u32(run);
            w.u32(stage);
        }
        Context::Eval { run, disturbed } => {
            w.u8(1);
            w.u32(run);
            w.u32(u32::from(disturbed));
        }
    }
    w.u8(match order.detail {
        Detail::Summary => 0,
        Detail::Training => 1,
        Detail::Full => 2,
    });
    match order.key {
        Some(key) => {
            w.u8(1);
            w.u64(key);
        }
        None => w.u8(0),
    }
    match order.plan.as_ref() {
        JobPlan::Train {
            run_seed,
            update,
            directions,
            repeats,
            sigma,
            replays,
        } => {
            w.u8(0);
            w.u64(*run_seed);
            w.u64(*update);
            w.u32(*directions);
            w.u32(*repeats);
            w.f64(*sigma);
            w.u32(replays.len() as u32);
            for &(slot, seed) in replays {
                w.u32(slot);
                w.u64(seed);
            }
        }
        JobPlan::Check {
            run_seed,
            update,
            episodes,
        } => {
            w.u8(1);
            w.u64(*run_seed);
            w.u64(*update);
            w.u32(*episodes);
        }
        JobPlan::Eval {
            eval_seed,
            episodes,
        } => {
            w.u8(2);
            w.u64(*eval_seed);
            w.u64(*episodes);
        }
    }
    w.u32(order.theta.len() as u32);
    for &t in order.theta.iter() {
        w.f32(t);
    }
    let n = &order.normalizer;
    for &v in n.mean().iter().chain(n.std()) {
        w.f32(v);
    }
    match n.clip() {
        Some(clip) => {
            w.u8(1);
            w.f32(clip);
        }
        None => w.u8(0),
    }
    w.0
}

/// The inverse of [`encode_message`]; refuses unknown kinds, short messages and trailing bytes.
pub fn decode_message(bytes: &[u8]) -> Result<Message<'static>, WireError> {
    let mut r = Reader { bytes };
    match r.u8()? {
        MESSAGE_STOP => {
            r.end()?;
            return Ok(Message::Stop);
        }
        MESSAGE_BATCH => {}
        other => return Err(WireError::UnknownMessageKind(other)),
    }
    let context = match r.u8()? {
        0 => Context::Stage {
            run: r.u32()?,
            stage: r.u32()?,
        },
        1 => Context::Eval {
            run: r.u32()?,
            disturbed: r.u32()? != 0,
        },
        other => return Err(WireError::UnknownContextKind(other)),
    };
    let detail = match r.u8()? {
        0 => Detail::Summary,
        1 => Detail::Training,
        2 => Detail::Full,
        other => return Err(WireError::UnknownDetail(other)),
    };
    let key = match r.u8()? {
        0 => None,
        _ => Some(r.u64()?),
    };
    let plan = match r.u8()? {
        0 => {
            let (run_seed, update) = (r.u64()?, r.u64()?);
            let (directions, repeats, sigma) = (r.u32()?, r.u32()?, r.f64()?);
            let n = r.count(12)?;
            let mut replays = Vec::with_capacity(n);
            for _ in 0..n {
                replays.push((r.u32()?, r.u64()?));
            }
            JobPlan::Train {
                run_seed,
                update,
                directions,
                repeats,
                sigma,
                replays,
            }
        }
        1 => JobPlan::Check {
            run_seed: r.u64()?,
            update: r.u64()?,
            episodes: r.u32()?,
        },
        2 => JobPlan::Eval {
            eval_seed: r.u64()?,
            episodes: r.u64()?,
        },
        other => return Err(WireError::UnknownJobPlan(other)),
    };
    let n = r.count(4)?;
    let mut theta = Vec::with_capacity(n);
    for _ in 0..n {
        theta.push(r.f32()?);
    }
    let mut mean = [0.0f32; OBS_LEN];
    let mut std = [0.0f32; OBS_LEN];
    for v in mean.iter_mut().chain(std.iter_mut()) {
        *v = r.f32()?;
    }
    let clip = match r.u8()? {
        0 => None,
        _ => Some(r.f32()?),
    };
    r.end()?;
    let normalizer = Normalizer::new(mean, std, clip).map_err(WireError::Normalizer)?;
    Ok(Message::Batch(Order {
        context,
        plan: Cow::Owned(plan),
        key,
        theta: Cow::Owned(theta),
        normalizer,
        detail,
    }))
}

/// Bytes of one outcome on the wire.
pub fn record_bytes(detail: Detail) -> usize {
    let stats = 8 + 16 * OBS_LEN;
    match detail {
        Detail::Summary => 9,
        Detail::Training => 9 + stats,
        Detail::Full => 9 + stats + 4 + 8 + 8 + 24 + 17 * 8 + 24 + 16 * JOINT_COUNT + 1,
    }
}

fn write_outcome(w: &mut Writer, o: &EpisodeOutcome, detail: Detail) {
    w.f64(o.episode_return);
    let mut flags = 0;
    for (set, flag) in [
        (o.hit, FLAG_HIT),
        (o.success, FLAG_SUCCESS),
        (o.legal_success, FLAG_LEGAL),
        (o.invalid_state, FLAG_INVALID),
    ] {
        if set {
            flags |= flag;
        }
    }
    w.u8(flags);
    if detail == Detail::Summary {
        return;
    }
    w.u64(o.obs_stats.count());
    for &v in o.obs_stats.mean().iter().chain(o.obs_stats.m2()) {
        w.f64(v);
    }
    if detail == Detail::Training {
        return;
    }
    w.u32(o.arm_contacts);
    w.f64(o.max_acceleration_ratio);
    w.u64(o.steps as u64);
    w.f64(o.landing_x);
    w.f64(o.landing_y);
    w.f64(o.throw_vy);
    for v in o.terms.to_array() {
        w.f64(v);
    }
    w.f64(o.smoothness.velocity);
    w.f64(o.smoothness.acceleration);
    w.f64(o.smoothness.jerk);
    let (lowest, highest) = o.joint_range.bounds();
    for &v in lowest.iter().chain(highest) {
        w.f64(v);
    }
    w.u8(match o.stroke {
        None => 0,
        Some(Stroke::Forehand) => 1,
        Some(Stroke::Backhand) => 2,
    });
}

fn read_outcome(r: &mut Reader<'_>, detail: Detail) -> Result<EpisodeOutcome, WireError> {
    let episode_return = r.f64()?;
    let flags = r.u8()?;
    let mut outcome = EpisodeOutcome {
        episode_return,
        hit: flags & FLAG_HIT != 0,
        success: flags & FLAG_SUCCESS != 0,
        legal_success: flags & FLAG_LEGAL != 0,
        arm_contacts: 0,
        max_acceleration_ratio: 0.0,
        steps: 0,
        landing_x: 0.0,
        landing_y: 0.0,
        throw_vy: 0.0,
        invalid_state: flags & FLAG_INVALID != 0,
        stroke: None,
        terms: RewardTerms::default(),
        smoothness: EpisodeSmoothness {
            velocity: 0.0,
            acceleration: 0.0,
            jerk: 0.0,
        },
        joint_range: JointRange::default(),
        obs_stats: ObsStats::default(),
    };
    if detail == Detail::Summary {
        return Ok(outcome);
    }
    let count = r.u64()?;
    let mut mean = [0.0; OBS_LEN];
    let mut m2 = [0.0; OBS_LEN];
    for v in mean.iter_mut().chain(m2.iter_mut()) {
        *v = r.f64()?;
    }
    outcome.obs_stats = ObsStats::from_parts(count, mean, m2);
    if detail == Detail::Training {
        return Ok(outcome);
    }
    outcome.arm_contacts = r.u32()?;
    outcome.max_acceleration_ratio = r.f64()?;
    outcome.steps = r.u64()? as usize;
    outcome.landing_x = r.f64()?;
    outcome.landing_y = r.f64()?;
    outcome.throw_vy = r.f64()?;
    let mut terms = [0.0; REWARD_TERM_COUNT];
    for v in terms.iter_mut() {
        *v = r.f64()?;
    }
    outcome.terms = RewardTerms::from_array(terms);
    outcome.smoothness = EpisodeSmoothness {
        velocity: r.f64()?,
        acceleration: r.f64()?,
        jerk: r.f64()?,
    };
    let mut lowest = [0.0; JOINT_COUNT];
    let mut highest = [0.0; JOINT_COUNT];
    for v in lowest.iter_mut().chain(highest.iter_mut()) {
        *v = r.f64()?;
    }
    outcome.joint_range = JointRange::from_bounds(lowest, highest);
    outcome.stroke = match r.u8()? {
        0 => None,
        1 => Some(Stroke::Forehand),
        2 => Some(Stroke::Backhand),
        other => return Err(WireError::UnknownStroke(other)),
    };
    Ok(outcome)
}

/// A follower's answer: its share's outcomes, or the one-line error that stopped it.
pub fn encode_reply(result: Result<&[EpisodeOutcome], &str>, detail: Detail) -> Vec<u8> {
    let mut w = Writer::default();
    match result {
        Ok(outcomes) => {
            w.0.reserve(5 + outcomes.len() * record_bytes(detail));
            w.u8(0);
            w.u32(outcomes.len() as u32);
            for o in outcomes {
                write_outcome(&mut w, o, detail);
            }
        }
        Err(message) => {
            w.u8(1);
            w.0.extend_from_slice(message.as_bytes());
        }
    }
    w.0
}

/// Decodes a reply into `out` (cleared first); a reported error comes back as `Err`.
pub fn decode_reply(
    bytes: &[u8],
    detail: Detail,
    out: &mut Vec<EpisodeOutcome>,
) -> Result<(), ReplyError> {
    out.clear();
    let mut r = Reader { bytes };
    match r.u8()? {
        0 => {}
        1 => {
            return Err(ReplyError::Reported(
                String::from_utf8_lossy(r.bytes).into_owned(),
            ));
        }
        other => return Err(WireError::UnknownReplyKind(other).into()),
    }
    let n = r.count(record_bytes(detail))?;
    out.reserve(n);
    for _ in 0..n {
        out.push(read_outcome(&mut r, detail)?);
    }
    Ok(r.end()?)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn orders() -> Vec<Message<'static>> {
        let normalizer = Normalizer::new([0.5; OBS_LEN], [2.0; OBS_LEN], Some(5.0)).unwrap();
        let order = |context, plan, key, detail| {
            Message::Batch(Order {
                context,
                plan: Cow::Owned(plan),
                key,
                theta: Cow::Owned(vec![0.25, -1.0 / 3.0, f32::MIN_POSITIVE]),
                normalizer,
                detail,
            })
        };
        vec![
            order(
                Context::Stage { run: 3, stage: 1 },
                JobPlan::Train {
                    run_seed: u64::MAX,
                    update: 7,
                    directions: 5,
                    repeats: 2,
                    sigma: 0.03,
                    replays: vec![(1, 99), (8, u64::MAX >> 1)],
                },
                Some(0xDEAD_BEEF),
                Detail::Training,
            ),
            order(
                Context::Eval {
                    run: 0,
                    disturbed: true,
                },
                JobPlan::Eval {
                    eval_seed: 4242,
                    episodes: 2500,
                },
                None,
                Detail::Full,
            ),
            order(
                Context::Stage { run: 0, stage: 0 },
                JobPlan::Check {
                    run_seed: 1,
                    update: 10,
                    episodes: 200,
                },
                None,
                Detail::Summary,
            ),
            Message::Stop,
        ]
    }

    #[test]
    fn messages_round_trip_and_truncations_are_refused() {
        for message in orders() {
            let bytes = encode_message(&message);
            assert_eq!(decode_message(&bytes).unwrap(), message);
            for cut in 0..bytes.len() {
                assert!(decode_message(&bytes[..cut]).is_err(), "cut at {cut}");
            }
            let mut longer = bytes.clone();
            longer.push(0);
            assert!(decode_message(&longer).is_err());
        }
    }

    #[test]
    fn replies_round_trip_at_every_detail_and_carry_errors() {
        let mut stats = ObsStats::default();
        stats.push(&[0.125f64; OBS_LEN]).unwrap();
        stats.push(&[-3.0f64; OBS_LEN]).unwrap();
        let mut range = JointRange::default();
        range.include(&[0.5; JOINT_COUNT]);
        let outcome = EpisodeOutcome {
            episode_return: -1.0 / 7.0,
            hit: true,
            success: false,
            legal_success: true,
            arm_contacts: 3,
            max_acceleration_ratio: 0.75,
            steps: 151,
            landing_x: 0.1,
            landing_y: -0.6,
            throw_vy: -6.5,
            invalid_state: true,
            stroke: Some(Stroke::Backhand),
            terms: RewardTerms {
                st: 1.0,
                jrm: -0.5,
                ..RewardTerms::default()
            },
            smoothness: EpisodeSmoothness {
                velocity: 1.0,
                acceleration: 2.0,
                jerk: 3.0,
            },
            joint_range: range,
            obs_stats: stats,
        };
        let outcomes = [outcome, outcome];
        let mut back = Vec::new();
        let full = encode_reply(Ok(&outcomes), Detail::Full);
        assert_eq!(full.len(), 5 + 2 * record_bytes(Detail::Full));
        decode_reply(&full, Detail::Full, &mut back).unwrap();
        assert_eq!(back, outcomes);
        let training = encode_reply(Ok(&outcomes), Detail::Training);
        assert_eq!(training.len(), 5 + 2 * 193);
        decode_reply(&training, Detail::Training, &mut back).unwrap();
        assert_eq!(back[1].obs_stats, stats);
        assert_eq!(back[1].episode_return, outcome.episode_return);
        assert!(back[1].hit && back[1].invalid_state && !back[1].success);
        for cut in 0..training.len() {
            assert!(decode_reply(&training[..cut], Detail::Training, &mut back).is_err());
        }
        let error = encode_reply(Err("episode reset: bad"), Detail::Summary);
        assert_eq!(
            decode_reply(&error, Detail::Summary, &mut back),
            Err(ReplyError::Reported("episode reset: bad".into()))
        );
    }

    #[test]
    fn wire_errors_name_what_is_wrong() {
        use std::error::Error;
        assert_eq!(
            decode_message(&[]),
            Err(WireError::Truncated { needed: 1, left: 0 })
        );
        // A batch of a stage context whose run id (4 bytes) has only 2.
        let short = decode_message(&[MESSAGE_BATCH, 0, 7, 0]).unwrap_err();
        assert_eq!(short, WireError::Truncated { needed: 4, left: 2 });
        assert_eq!(short.to_string(), "message ends early");
        assert_eq!(
            decode_message(&[MESSAGE_STOP, 0, 0, 0]),
            Err(WireError::TrailingBytes { count: 3 })
        );
        assert_eq!(decode_message(&[9]), Err(WireError::UnknownMessageKind(9)));
        assert_eq!(
            decode_message(&[MESSAGE_BATCH, 5]),
            Err(WireError::UnknownContextKind(5))
        );
        let mut back = Vec::new();
        let huge = decode_reply(&[0, 0xff, 0xff, 0xff, 0xff], Detail::Summary, &mut back);
        assert_eq!(
            huge,
            Err(ReplyError::Wire(WireError::CountTooLarge {
                count: u32::MAX as usize,
                item: record_bytes(Detail::Summary),
                left: 0,
            }))
        );
        assert_eq!(
            huge.unwrap_err().to_string(),
            format!("a count of {} that the message cannot hold", u32::MAX)
        );
        assert_eq!(
            decode_reply(&[3], Detail::Summary, &mut back),
            Err(ReplyError::Wire(WireError::UnknownReplyKind(3)))
        );
        // An order whose normalizer std is 0 keeps the normalizer's error as its source.
        let Message::Batch(order) = &orders()[0] else {
            unreachable!()
        };
        let mut bytes = encode_message(&Message::Batch(order.clone()));
        let std_start = bytes.len() - (OBS_LEN * 4 + 5);
        bytes[std_start..std_start + 4].copy_from_slice(&0.0f32.to_le_bytes());
        let refused = decode_message(&bytes).unwrap_err();
        assert!(matches!(refused, WireError::Normalizer(_)), "{refused:?}");
        assert!(refused.source().is_some());
        let reported = DistributedError::Reply {
            rank: 2,
            error: ReplyError::Wire(WireError::TrailingBytes { count: 1 }),
        };
        assert_eq!(reported.to_string(), "rank 2: 1 bytes after the end");
        assert!(reported.source().is_some());
    }

    #[test]
    fn resolve_errors_read_as_the_messages_ranks_sent_before() {
        use std::error::Error;
        let eval = Context::Eval {
            run: 0,
            disturbed: false,
        };
        let stage = Context::Stage { run: 0, stage: 0 };
        for (context, job, message) in [
            (eval, JobKind::Suite, "an evaluation order in a suite run"),
            (
                eval,
                JobKind::Training,
                "an evaluation order in a training job",
            ),
            (
                stage,
                JobKind::Evaluation,
                "a training order in an evaluation job",
            ),
        ] {
            let error = ResolveError::UnexpectedOrder { context, job };
            assert_eq!(error.to_string(), message);
        }
        let missing = ResolveError::NoSuchRun { run: 4, runs: 3 };
        assert_eq!(missing.to_string(), "run 4 of a plan of 3");
        assert!(missing.source().is_none());
        let no_stage = ResolveError::from(SettingError::NoSuchStage {
            stage: 2,
            experiment: "toy".into(),
            stages: 1,
        });
        assert_eq!(
            no_stage.to_string(),
            "stage 2 of experiment \"toy\", which has 1"
        );
        assert!(no_stage.source().is_some());
    }

    #[test]
    fn a_plan_expands_to_the_jobs_one_process_runs() {
        let plan = JobPlan::Train {
            run_seed: 9,
            update: 4,
            directions: 3,
            repeats: 2,
            sigma: 0.05,
            replays: vec![(3, 77)],
        };
        let mut all = Vec::new();
        plan.jobs(0..3, &mut all);
        assert_eq!(all.len(), plan.len());
        // Direction 1, repeat 1 (slot 3) replays seed 77 with both signs.
        let replayed: Vec<usize> = (0..all.len()).filter(|&i| plan.replayed(i)).collect();
        assert_eq!(replayed, vec![5, 7]);
        assert_eq!((all[5].episode_seed, all[7].episode_seed), (77, 77));
        assert_eq!(all[5].direction, Some((1, 0.05)));
        assert_eq!(all[7].direction, Some((1, -0.05)));
        assert_eq!(all[0].episode_seed, seeds::train_episode(9, 4, 0, 0));
        // Any split of the groups concatenates to the whole.
        let mut pieces = Vec::new();
        for rank in 0..2 {
            plan.jobs(share(plan.groups(), 2, rank), &mut pieces);
        }
        assert_eq!(pieces, all);
    }
}
