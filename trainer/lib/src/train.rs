//! A training run: the ES loop over the worker pool, the curriculum, periodic checks of the
//! unperturbed policy, checkpoints and the metrics log, in a run directory:
//!
//! RUN/experiment.toml          the experiment as run
//! RUN/metrics.jsonl            one line per update
//! RUN/best.safetensors         best unperturbed policy of the current stage
//! RUN/checkpoints/latest.json  ES state + curriculum position (exact resume)
//! RUN/checkpoints/latest.safetensors  the current policy

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use rally_policy::{
    Architecture, CnnSpec, MlpSpec, Normalizer, ObsStats, PolicyParams, Provenance,
};

use crate::checkpoint::{BestPolicy, CHECKPOINT_FORMAT, Checkpoint, CheckpointError};
use crate::config::{ArchitectureConfig, Experiment, ExperimentError};
use crate::distributed::{Context, Detail, Distribution, JobPlan, Order, run_batch};
use crate::es::{DirectionReturns, EsPipeline, EsState, ask};
use crate::metrics_log::{MetricsLog, MetricsLogError, UpdateMetrics};
use crate::replay::ReplayBuffer;
use crate::rollout::{Environment, EnvironmentError, EpisodeOutcome, Job, Worker, WorkerPool};
use crate::seeds;
use std::borrow::Cow;

/// Why a run could not start or continue.
#[derive(Debug)]
pub enum TrainError {
    /// The experiment file is unusable.
    Experiment(ExperimentError),
    /// The policy could not be built or saved.
    Policy(PolicyError),
    /// The PPO model's tensors failed (candle's error is the source).
    Model(crate::ppo::model::ModelError),
    /// A stage's reward thresholds were refused.
    Thresholds(crate::config::ThresholdsError),
    /// An episode could not be run.
    Environment(EnvironmentError),
    /// The checkpoint could not be read or written.
    Checkpoint(CheckpointError),
    /// The metrics log could not be read or written.
    Metrics(MetricsLogError),
    /// Reading or writing a file of the run directory failed.
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying I/O error.
        error: std::io::Error,
    },
    /// `--resume` without a checkpoint, or a fresh start over an existing run.
    RunDirectory {
        /// The run directory.
        path: PathBuf,
        /// What is wrong with it.
        message: String,
    },
    /// The ES update refused its inputs or produced non-finite parameters.
    Update(crate::es::TellError),
    /// Another rank failed, or the link to the other ranks did.
    Distributed(crate::distributed::DistributedError),
}

impl std::fmt::Display for TrainError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            TrainError::Experiment(e) => write!(f, "{e}"),
            TrainError::Policy(e) => write!(f, "policy: {e}"),
            TrainError::Model(e) => write!(f, "policy: {e}"),
            TrainError::Thresholds(e) => write!(f, "policy: {e}"),
            TrainError::Environment(e) => write!(f, "{e}"),
            TrainError::Checkpoint(e) => write!(f, "{e}"),
            TrainError::Metrics(e) => write!(f, "{e}"),
            TrainError::Io { path, error } => write!(f, "{}: {error}", path.display()),
            TrainError::RunDirectory { path, message } => {
                write!(f, "{}: {message}", path.display())
            }
            TrainError::Update(e) => write!(f, "ES update refused: {e}"),
            TrainError::Distributed(e) => write!(f, "{e}"),
        }
    }
}

impl std::error::Error for TrainError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            TrainError::Experiment(e) => Some(e),
            TrainError::Model(e) => Some(e),
            TrainError::Thresholds(e) => Some(e),
            TrainError::Environment(e) => Some(e),
            TrainError::Checkpoint(e) => Some(e),
            TrainError::Metrics(e) => Some(e),
            TrainError::Io { error, .. } => Some(error),
            TrainError::Update(e) => Some(e),
            TrainError::Distributed(e) => Some(e),
            TrainError::Policy(e) => Some(e),
            TrainError::RunDirectory { .. } => None,
        }
    }
}

/// Why the run's policy could not be built, filtered or saved.
#[derive(Debug)]
pub enum PolicyError {
    /// An architecture field (`field`) was refused.
    Architecture {
        /// The experiment's field: `policy.architecture` or `ppo.value_channels`.
        field: &'static str,
        /// The policy library's reason.
        error: rally_policy::ArchError,
    },
    /// An action-filter cutoff (`field`) was refused.
    ActionFilter {
        /// The experiment's field.
        field: &'static str,
        /// The policy library's reason.
        error: rally_policy::FilterError,
    },
    /// A flat parameter vector did not fit the architecture.
    Weights(rally_policy::FlatError),
    /// A blob could not be written.
    Save(rally_policy::SaveError),
    /// `algorithm = "ppo"` without a `[ppo]` table.
    NoPpoTable,
    /// PPO was asked to train an architecture other than the gated CNN.
    PpoNeedsCnn,
}

impl std::fmt::Display for PolicyError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            PolicyError::Architecture { field, error } => write!(f, "{field}: {error}"),
            PolicyError::ActionFilter { field, error } => write!(f, "{field}: {error}"),
            PolicyError::Weights(e) => write!(f, "{e}"),
            PolicyError::Save(e) => write!(f, "{e}"),
            PolicyError::NoPpoTable => write!(f, "ppo: the experiment has no [ppo] table"),
            PolicyError::PpoNeedsCnn => {
                write!(f, "policy.architecture: PPO trains the gated CNN only")
            }
        }
    }
}

impl std::error::Error for PolicyError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            PolicyError::Architecture { error, .. } => Some(error),
            PolicyError::ActionFilter { error, .. } => Some(error),
            PolicyError::Weights(e) => Some(e),
            PolicyError::Save(e) => Some(e),
            PolicyError::NoPpoTable | PolicyError::PpoNeedsCnn => None,
        }
    }
}

impl From<PolicyError> for TrainError {
    fn from(e: PolicyError) -> Self {
        TrainError::Policy(e)
    }
}

impl From<rally_policy::FlatError> for TrainError {
    fn from(e: rally_policy::FlatError) -> Self {
        TrainError::Policy(PolicyError::Weights(e))
    }
}

impl From<rally_policy::SaveError> for TrainError {
    fn from(e: rally_policy::SaveError) -> Self {
        TrainError::Policy(PolicyError::Save(e))
    }
}

impl From<EnvironmentError> for TrainError {
    fn from(e: EnvironmentError) -> Self {
        TrainError::Environment(e)
    }
}
impl From<crate::distributed::BatchError> for TrainError {
    fn from(e: crate::distributed::BatchError) -> Self {
        match e {
            crate::distributed::BatchError::Environment(e) => TrainError::Environment(e),
            crate::distributed::BatchError::Distributed(e) => TrainError::Distributed(e),
        }
    }
}
impl From<CheckpointError> for TrainError {
    fn from(e: CheckpointError) -> Self {
        TrainError::Checkpoint(e)
    }
}
impl From<MetricsLogError> for TrainError {
    fn from(e: MetricsLogError) -> Self {
        TrainError::Metrics(e)
    }
}

/// The architecture an experiment asks for.
pub fn architecture(experiment: &Experiment) -> Result<Architecture, TrainError> {
    let invalid = |error| {
        TrainError::Policy(PolicyError::Architecture {
            field: "policy.architecture",
            error,
        })
    };
    Ok(match &experiment.policy.architecture {
        ArchitectureConfig::Cnn { channels, gated } => {
            Architecture::Cnn(CnnSpec::new(channels, gated).map_err(invalid)?)
        }
        ArchitectureConfig::Mlp { hidden } => {
            Architecture::Mlp(MlpSpec::new(hidden).map_err(invalid)?)
        }
    })
}

/// The run's initial policy: PyTorch-default initialization from the run seed, scaled by
/// `policy.init_scale`, with the experiment's action filter.
pub fn initial_params(experiment: &Experiment) -> Result<PolicyParams, TrainError> {
    let mut params = PolicyParams::initialize(
        architecture(experiment)?,
        seeds::derive(&[experiment.seed, 0x494E_4954]),
    );
    let scaled: Vec<f32> = params
        .flat()
        .iter()
        .map(|&w| (f64::from(w) * experiment.policy.init_scale) as f32)
        .collect();
    params.set_flat(&scaled)?;
    params
        .set_action_filter_hz(experiment.policy.action_filter_hz)
        .map_err(|error| {
            TrainError::Policy(PolicyError::ActionFilter {
                field: "policy.action_filter_hz",
                error,
            })
        })?;
    Ok(params)
}

/// The frozen normalizer of an update: from the statistics so far, identity before any.
/// Channels with (almost) no spread get std 1 rather than a floor (unlike
/// `ObsStats::to_normalizer`), so a channel that was constant so far is not magnified
/// 1e8-fold once it starts to vary; the shipped policies were trained with this rule.
pub fn normalizer(experiment: &Experiment, stats: &ObsStats) -> Normalizer {
    let identity = Normalizer::identity();
    if !experiment.es.state_normalization || stats.count() < 2 {
        return identity
            .with_clip(experiment.policy.observation_clip)
            .expect("validated clip");
    }
    let std = stats.variance().map(|variance| {
        let std = variance.sqrt();
        (if std > 1e-8 { std } else { 1.0 }) as f32
    });
    Normalizer::new(
        stats.mean().map(|m| m as f32),
        std,
        experiment.policy.observation_clip,
    )
    .unwrap_or(identity)
}

/// The policy blob of an ES state.
pub fn policy_params(
    experiment: &Experiment,
    template: &PolicyParams,
    state: &EsState,
) -> Result<PolicyParams, TrainError> {
    let mut params = template.clone();
    params.set_flat(&state.theta)?;
    params.set_normalizer(normalizer(experiment, &state.obs_stats));
    params.set_provenance(Provenance {
        training_step: Some(state.update),
        parent: None,
    });
    Ok(params)
}

/// Success and hit rate and mean return of a batch.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct BatchSummary {
    /// Episodes in the batch.
    pub episodes: usize,
    /// Mean episode return.
    pub mean_return: f64,
    /// Success rate, fraction in [0, 1].
    pub success: f64,
    /// Hit rate, fraction in [0, 1].
    pub hit: f64,
}

/// The [`BatchSummary`] of `outcomes` (all zero for none).
pub fn summarize(outcomes: &[EpisodeOutcome]) -> BatchSummary {
    summarize_of(outcomes.iter())
}

/// [`summarize`] over the episodes that were not replays.
fn summarize_fresh(outcomes: &[EpisodeOutcome], replayed: &[bool]) -> BatchSummary {
    summarize_of(
        outcomes
            .iter()
            .zip(replayed)
            .filter(|(_, replayed)| !**replayed)
            .map(|(outcome, _)| outcome),
    )
}

fn summarize_of<'a>(outcomes: impl Iterator<Item = &'a EpisodeOutcome>) -> BatchSummary {
    let (mut episodes, mut total_return, mut successes, mut hits) = (0usize, 0.0, 0usize, 0usize);
    for o in outcomes {
        episodes += 1;
        total_return += o.episode_return;
        successes += usize::from(o.success);
        hits += usize::from(o.hit);
    }
    let n = episodes.max(1) as f64;
    BatchSummary {
        episodes,
        mean_return: total_return / n,
        success: successes as f64 / n,
        hit: hits as f64 / n,
    }
}

/// One training algorithm as its run loop sees it: ES ([`Trainer`]) and PPO
/// ([`crate::ppo::PpoTrainer`]) share [`run_updates`].
pub(crate) trait UpdateSteps {
    /// The experiment being trained.
    fn experiment(&self) -> &Experiment;
    /// Updates done so far.
    fn updates_done(&self) -> u64;
    /// One update.
    fn step(&mut self) -> Result<UpdateMetrics, TrainError>;
    /// Appends an update's metrics to the run's log.
    fn log_update(&mut self, metrics: &UpdateMetrics) -> Result<(), TrainError>;
    /// Writes the run's checkpoint.
    fn checkpoint(&self) -> Result<(), TrainError>;
}

/// Runs updates until the experiment's total, `max_updates` more, or `stop` is set (checked
/// between updates); checkpoints every `checkpoint_every` updates and whenever it returns.
pub(crate) fn run_updates(
    trainer: &mut impl UpdateSteps,
    max_updates: Option<u64>,
    stop: &AtomicBool,
    on_update: &mut dyn FnMut(&UpdateMetrics),
) -> Result<RunEnd, TrainError> {
    let total = trainer.experiment().training.updates;
    let target = match max_updates {
        Some(n) => (trainer.updates_done() + n).min(total),
        None => total,
    };
    let mut end = RunEnd::Finished;
    while trainer.updates_done() < target {
        if stop.load(Ordering::Relaxed) {
            end = RunEnd::Interrupted;
            break;
        }
        let metrics = trainer.step()?;
        trainer.log_update(&metrics)?;
        on_update(&metrics);
        if trainer
            .updates_done()
            .is_multiple_of(trainer.experiment().training.checkpoint_every)
        {
            trainer.checkpoint()?;
        }
    }
    trainer.checkpoint()?;
    Ok(end)
}

impl<E: Environment> UpdateSteps for Trainer<E> {
    fn experiment(&self) -> &Experiment {
        &self.experiment
    }
    fn updates_done(&self) -> u64 {
        self.progress.es.update
    }
    fn step(&mut self) -> Result<UpdateMetrics, TrainError> {
        self.update()
    }
    fn log_update(&mut self, metrics: &UpdateMetrics) -> Result<(), TrainError> {
        Ok(self.log.append(metrics)?)
    }
    fn checkpoint(&self) -> Result<(), TrainError> {
        self.write_checkpoint()
    }
}

/// An ES training run in its run directory: the experiment, the worker pool, the ES state and
/// curriculum position, and the metrics log.
pub struct Trainer<E> {
    experiment: Experiment,
    run_dir: PathBuf,
    pool: WorkerPool<E>,
    pipeline: EsPipeline,
    template: PolicyParams,
    progress: Checkpoint,
    log: MetricsLog,
    jobs: Vec<Job>,
    /// Per training job: whether it replays a missed throw.
    replayed: Vec<bool>,
    outcomes: Vec<EpisodeOutcome>,
    /// The other ranks, when the rollouts run over several processes, and this run's
    /// index among the runs they know ([`Context::Stage`]).
    distribution: Option<Distribution>,
    run_index: u32,
}

/// How a call to [`Trainer::run`] ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RunEnd {
    /// The updates asked for are done (all of the experiment's without `max_updates`).
    Finished,
    /// `stop` was set; the run's checkpoint is written and it can be resumed.
    Interrupted,
}

impl<E: Environment> Trainer<E> {
    /// Starts a fresh run in `run_dir` (which must not hold a checkpoint) or, with
    /// `resume`, continues the one there. `make_env` builds one environment per thread.
    pub fn start(
        experiment: Experiment,
        run_dir: &Path,
        resume: bool,
        threads: usize,
        make_env: &dyn Fn() -> Result<E, EnvironmentError>,
    ) -> Result<Self, TrainError> {
        let checkpoints = run_dir.join("checkpoints");
        let latest = checkpoints.join("latest.json");
        let io = |path: &Path| {
            let path = path.to_owned();
            move |error| TrainError::Io { path, error }
        };
        let mut template = initial_params(&experiment)?;
        let progress = if resume {
            if !latest.exists() {
                return Err(TrainError::RunDirectory {
                    path: run_dir.to_owned(),
                    message: "--resume given but there is no checkpoints/latest.json".into(),
                });
            }
            let checkpoint = Checkpoint::load(&latest)?;
            if checkpoint.es.theta.len() != template.num_params() {
                return Err(TrainError::RunDirectory {
                    path: latest,
                    message: format!(
                        "checkpoint has {} parameters, the experiment's policy {}",
                        checkpoint.es.theta.len(),
                        template.num_params()
                    ),
                });
            }
            let robot = experiment
                .sim_config(experiment.stages[0].ball)
                .map_err(|message| TrainError::RunDirectory {
                    path: run_dir.to_owned(),
                    message: format!("simulator: {message}"),
                })?
                .robot_model();
            let first_release = rally_sim::SimConfig::default()
                .first_release_robot()
                .robot_model();
            let made_with = checkpoint.robot_model.as_deref().unwrap_or(&first_release);
            if made_with != robot {
                let hint = if checkpoint.robot_model.is_none() {
                    " (a checkpoint of the first releases: continue it with [simulator] motor = { model = \"kinematic\" } and ball_arm_contact = false)"
                } else {
                    ""
                };
                return Err(TrainError::RunDirectory {
                    path: latest,
                    message: format!(
                        "checkpoint was made with robot model \"{made_with}\", the experiment uses \"{robot}\"{hint}"
                    ),
                });
            }
            if checkpoint.stage >= experiment.stages.len() {
                return Err(TrainError::RunDirectory {
                    path: latest,
                    message: format!(
                        "checkpoint is in stage {} but the experiment has {} stages",
                        checkpoint.stage,
                        experiment.stages.len()
                    ),
                });
            }
            checkpoint
        } else {
            if latest.exists() {
                return Err(TrainError::RunDirectory {
                    path: run_dir.to_owned(),
                    message: "already holds a run: pass --resume or choose another --out".into(),
                });
            }
            Checkpoint {
                format: CHECKPOINT_FORMAT,
                experiment_name: experiment.name.clone(),
                seed: experiment.seed,
                es: EsState::new(&experiment.es, template.flat().to_vec()),
                stage: 0,
                stage_start_update: 0,
                episodes: 0,
                wall_s: 0.0,
                best: None,
                robot_model: Some(
                    experiment
                        .sim_config(experiment.stages[0].ball)
                        .map_err(|message| TrainError::RunDirectory {
                            path: run_dir.to_owned(),
                            message: format!("simulator: {message}"),
                        })?
                        .robot_model(),
                ),
                replay: ReplayBuffer::default(),
            }
        };
        std::fs::create_dir_all(&checkpoints).map_err(io(&checkpoints))?;
        let copy = run_dir.join("experiment.toml");
        std::fs::write(&copy, experiment.to_toml()).map_err(io(&copy))?;
        let log = MetricsLog::open(&run_dir.join("metrics.jsonl"), progress.es.update)?;

        let ball = experiment.stages[progress.stage].ball;
        template
            .set_action_filter_hz(experiment.stage_action_filter_hz(progress.stage))
            .map_err(|error| {
                TrainError::Policy(PolicyError::ActionFilter {
                    field: "action_filter_hz",
                    error,
                })
            })?;
        let mut workers = Vec::with_capacity(threads.max(1));
        for _ in 0..threads.max(1) {
            let (mut first, mut second) = (make_env()?, make_env()?);
            first.set_ball(ball)?;
            second.set_ball(ball)?;
            workers.push(Worker::paired(first, second, &template));
        }
        Ok(Self {
            experiment,
            run_dir: run_dir.to_owned(),
            pool: WorkerPool::new(workers),
            pipeline: EsPipeline::default(),
            template,
            progress,
            log,
            jobs: Vec::new(),
            replayed: Vec::new(),
            outcomes: Vec::new(),
            distribution: None,
            run_index: 0,
        })
    }

    /// Runs the rollouts over every rank of `distribution` from now on; the other ranks
    /// know this run as run `run_index` (0 for `trainer train`, the plan's index in a
    /// suite). Results are the same as without it.
    pub fn distribute(&mut self, distribution: Distribution, run_index: u32) {
        self.distribution = Some(distribution);
        self.run_index = run_index;
    }

    /// The distribution given to [`Trainer::distribute`], back.
    pub fn take_distribution(&mut self) -> Option<Distribution> {
        self.distribution.take()
    }

    /// The distribution given to [`Trainer::distribute`], if it still holds it.
    pub fn distribution(&self) -> Option<&Distribution> {
        self.distribution.as_ref()
    }

    /// The ES state (parameters, optimizer, update counter, observation statistics).
    pub fn state(&self) -> &EsState {
        &self.progress.es
    }

    /// The run's checkpoint data as of the last update: ES state, curriculum position,
    /// episodes, wall time.
    pub fn progress(&self) -> &Checkpoint {
        &self.progress
    }

    /// Runs updates until the experiment's total, `max_updates` more, or `stop` is set
    /// (checked between updates); writes a checkpoint every `checkpoint_every` updates and
    /// whenever it returns.
    pub fn run(
        &mut self,
        max_updates: Option<u64>,
        stop: &AtomicBool,
        on_update: &mut dyn FnMut(&UpdateMetrics),
    ) -> Result<RunEnd, TrainError> {
        run_updates(self, max_updates, stop, on_update)
    }

    /// One ES update (plus the periodic check and a stage change when due).
    pub fn update(&mut self) -> Result<UpdateMetrics, TrainError> {
        let started = Instant::now();
        let experiment = &self.experiment;
        let stage = &experiment.stages[self.progress.stage];
        let es = &stage.es_config(&experiment.es);
        let replay = stage.replay;
        let state = &self.progress.es;
        let update = state.update;
        let key = seeds::es_key(experiment.seed, update);
        let direction_seeds = ask(es, key);

        // Jobs are ordered (direction, sign, repeat); both signs of a (direction, repeat)
        // replay the same missed throw, if any.
        let mut replays = Vec::new();
        if let Some(config) = replay {
            for d in 0..es.directions as u32 {
                for r in 0..es.repeats as u32 {
                    if let Some(seed) =
                        self.progress
                            .replay
                            .draw(&config, experiment.seed, update, d, r)
                    {
                        replays.push((d * es.repeats as u32 + r, seed));
                    }
                }
            }
        }
        let plan = JobPlan::Train {
            run_seed: experiment.seed,
            update,
            directions: es.directions as u32,
            repeats: es.repeats as u32,
            sigma: es.sigma,
            replays,
        };
        self.jobs.clear();
        plan.jobs(0..plan.groups(), &mut self.jobs);
        self.replayed.clear();
        self.replayed
            .extend((0..self.jobs.len()).map(|index| plan.replayed(index)));
        let order = Order {
            context: Context::Stage {
                run: self.run_index,
                stage: self.progress.stage as u32,
            },
            plan: Cow::Owned(plan),
            key: Some(key),
            theta: Cow::Borrowed(&state.theta),
            normalizer: normalizer(experiment, &state.obs_stats),
            detail: Detail::Training,
        };
        // Over several ranks, rank 0 needs only its own share's directions now (the step
        // regenerates the kept ones it lacks).
        let ranks = self.distribution.as_ref().map_or(1, |d| d.ranks());
        let perturbations = if ranks > 1 {
            let own = crate::distributed::share(es.directions, ranks, 0);
            self.pipeline
                .perturbations_rows(es, key, state.theta.len(), own)
        } else {
            self.pipeline.perturbations(es, key, state.theta.len())
        };
        let thresholds = experiment
            .stage_thresholds(self.progress.stage)
            .map_err(TrainError::Thresholds)?;
        run_batch(
            self.distribution.as_mut(),
            &order,
            &self.jobs,
            &mut self.pool,
            &|k| perturbations.direction(k),
            &stage.rewards,
            &thresholds,
            &mut self.outcomes,
        )?;

        // Jobs are ordered (direction, sign, repeat): average the repeats of each sign.
        let repeats = es.repeats;
        let mean = |chunk: &[EpisodeOutcome]| {
            chunk.iter().map(|o| o.episode_return).sum::<f64>() / repeats as f64
        };
        let returns: Vec<DirectionReturns> = self
            .outcomes
            .chunks_exact(2 * repeats)
            .map(|pair| DirectionReturns {
                plus: mean(&pair[..repeats]),
                minus: mean(&pair[repeats..]),
            })
            .collect();
        let mut observed = ObsStats::default();
        for outcome in &self.outcomes {
            observed.merge(&outcome.obs_stats);
        }
        let next = self
            .pipeline
            .tell(es, state, &direction_seeds, &returns, &observed)
            .map_err(TrainError::Update)?;
        let summary = summarize(&self.outcomes);
        // The logged training rates describe the stage's throw distribution, so they leave
        // the replayed (deliberately hard) throws out.
        let fresh = summarize_fresh(&self.outcomes, &self.replayed);
        if let Some(config) = replay {
            self.feed_replay(config.capacity, repeats);
        }
        self.progress.es = next;
        self.progress.episodes += summary.episodes as u64;

        let done = self.progress.es.update;
        let mut metrics = UpdateMetrics {
            update: done,
            stage: self.progress.stage,
            episodes: self.progress.episodes,
            wall_s: 0.0,
            episodes_per_s: 0.0,
            mean_return: fresh.mean_return,
            success: fresh.success,
            hit: fresh.hit,
            invalid_episodes: self.outcomes.iter().filter(|o| o.invalid_state).count() as u64,
            check_success: None,
            check_hit: None,
            best_hash: None,
            replayed: replay.map(|_| self.replayed.iter().filter(|&&r| r).count() as u64),
            replay_seeds: replay.map(|_| self.progress.replay.len() as u64),
            ppo: None,
        };
        let mut check_success = None;
        if self.experiment.is_check_update(done) {
            let check = self.check()?;
            metrics.check_success = Some(check.success);
            metrics.check_hit = Some(check.hit);
            check_success = Some(check.success);
        }
        let next_stage = self.experiment.stage_ends(
            self.progress.stage,
            self.progress.stage_start_update,
            done,
            check_success,
        );
        if next_stage {
            self.progress.stage += 1;
            self.progress.stage_start_update = done;
            self.progress.best = None;
            self.progress.replay.clear();
            let ball = self.experiment.stages[self.progress.stage].ball;
            self.template
                .set_action_filter_hz(self.experiment.stage_action_filter_hz(self.progress.stage))
                .map_err(|error| {
                    TrainError::Policy(PolicyError::ActionFilter {
                        field: "action_filter_hz",
                        error,
                    })
                })?;
            let filter = self.template.action_filter();
            for worker in self.pool.workers_mut() {
                worker.set_ball(ball)?;
                worker.set_action_filter(filter);
            }
        }
        let elapsed = started.elapsed().as_secs_f64();
        self.progress.wall_s += elapsed;
        metrics.wall_s = self.progress.wall_s;
        metrics.episodes_per_s = summary.episodes as f64 / elapsed.max(1e-9);
        metrics.best_hash = self.progress.best.as_ref().map(|b| b.hash.clone());
        Ok(metrics)
    }

    /// Adds this update's fresh throws that both halves of their antithetic pair missed.
    /// Jobs are ordered (direction, sign, repeat), so repeat r of direction d has its plus
    /// half at 2*d*repeats + r and its minus half `repeats` later.
    fn feed_replay(&mut self, capacity: usize, repeats: usize) {
        for (pair, (outcomes, replayed)) in self
            .outcomes
            .chunks_exact(2 * repeats)
            .zip(self.replayed.chunks_exact(2 * repeats))
            .enumerate()
        {
            for r in 0..repeats {
                if !replayed[r] && !outcomes[r].hit && !outcomes[r + repeats].hit {
                    let seed = self.jobs[2 * pair * repeats + r].episode_seed;
                    self.progress.replay.push(seed, capacity);
                }
            }
        }
    }

    /// Episodes of the unperturbed policy on the current stage, on seeds no update uses;
    /// saves RUN/best.safetensors when it beats the stage's best.
    fn check(&mut self) -> Result<BatchSummary, TrainError> {
        let experiment = &self.experiment;
        let done = self.progress.es.update;
        let plan = JobPlan::Check {
            run_seed: experiment.seed,
            update: done,
            episodes: experiment.training.check_episodes,
        };
        self.jobs.clear();
        plan.jobs(0..plan.groups(), &mut self.jobs);
        let params = policy_params(experiment, &self.template, &self.progress.es)?;
        let stage = &self.experiment.stages[self.progress.stage];
        let thresholds = self
            .experiment
            .stage_thresholds(self.progress.stage)
            .map_err(TrainError::Thresholds)?;
        let order = Order {
            context: Context::Stage {
                run: self.run_index,
                stage: self.progress.stage as u32,
            },
            plan: Cow::Owned(plan),
            key: None,
            theta: Cow::Borrowed(&self.progress.es.theta),
            normalizer: *params.normalizer(),
            detail: Detail::Summary,
        };
        run_batch(
            self.distribution.as_mut(),
            &order,
            &self.jobs,
            &mut self.pool,
            &|_| &[],
            &stage.rewards,
            &thresholds,
            &mut self.outcomes,
        )?;
        let summary = summarize(&self.outcomes);
        let better = self.progress.best.as_ref().is_none_or(|best| {
            (summary.success, summary.hit) > (best.check_success, best.check_hit)
        });
        if better {
            let path = self.run_dir.join("best.safetensors");
            params.save(&path)?;
            self.progress.best = Some(BestPolicy {
                update: done,
                stage: self.progress.stage,
                check_success: summary.success,
                check_hit: summary.hit,
                hash: params.content_hash().to_string(),
            });
        }
        Ok(summary)
    }

    /// Writes `checkpoints/latest.safetensors` (the current policy), then
    /// `checkpoints/latest.json`.
    pub fn write_checkpoint(&self) -> Result<(), TrainError> {
        let dir = self.run_dir.join("checkpoints");
        let params = policy_params(&self.experiment, &self.template, &self.progress.es)?;
        params.save(dir.join("latest.safetensors"))?;
        self.progress.save(&dir.join("latest.json"))?;
        Ok(())
    }
}
