//! Experiment files: TOML with every table closed to unknown fields, then value checks.
//! Every refusal names the file and the field, on one line.

use std::fmt;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use rally_policy::{ArchError, Architecture, CnnSpec, MlpSpec};
use rally_sim::{BallDistribution, SimConfig};

use crate::es::{EsConfig, OptimizerConfig};
use crate::ppo::PpoConfig;
use crate::replay::ReplayConfig;
use crate::rewards::{RewardThresholds, RewardWeights};

/// The largest `policy.init_scale`: a multiple of the architecture's own initial weights.
/// Beyond it every unit saturates, and a large enough scale overflows the f32 weights.
pub const MAX_INIT_SCALE: f64 = 100.0;

/// One experiment: policy architecture, ES settings, simulator disturbances, reward
/// thresholds and the curriculum.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Experiment {
    /// The experiment's name: names its suite runs (`RUNS/NAME/seed-K`) and is kept in its
    /// checkpoints.
    pub name: String,
    /// The run seed every random stream derives from.
    pub seed: u64,
    /// The `[policy]` table: architecture, initial weights, observation clip, action filter.
    pub policy: PolicyConfig,
    /// The learning algorithm (absent: ES).
    #[serde(default)]
    pub algorithm: Algorithm,
    /// ES settings; required with `algorithm = "es"`, absent with PPO (whose runs never
    /// read it; the placeholder is ES's paper settings).
    #[serde(default = "EsConfig::placeholder")]
    pub es: EsConfig,
    /// PPO settings; required with `algorithm = "ppo"`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ppo: Option<PpoConfig>,
    /// The `[training]` table: updates, threads, checkpoint and check cadence.
    pub training: TrainingConfig,
    /// Passed to the simulator's `SimConfig` (disturbances, noise, delays); absent = defaults.
    #[serde(default)]
    pub simulator: toml::Table,
    /// The `[rewards]` table: thresholds of the reward terms (absent: the defaults).
    #[serde(default)]
    pub rewards: RewardThresholds,
    /// The curriculum, `[[stages]]` in order; at least one.
    pub stages: Vec<Stage>,
    /// How `trainer suite` runs this experiment (absent: as the suite's `--seeds` says).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub suite: Option<SuiteSettings>,
}

/// Which learner `trainer train` runs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Algorithm {
    /// Evolution strategies (the default; settings in `[es]`).
    #[default]
    Es,
    /// Proximal policy optimization (settings in `[ppo]`, no `[es]`).
    Ppo,
}

/// An experiment's `[suite]` table.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SuiteSettings {
    /// Seeds the suite runs of it (run k uses the experiment's seed + k).
    pub seeds: usize,
    /// Where it comes in the suite: lower first, then by file name (default 100).
    #[serde(default = "default_suite_order")]
    pub order: u32,
    /// The throws the finished policy is evaluated on (default: the last stage's). The
    /// paper's Table VIII trains some rows on a ball range and scores all on the full table.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub eval_ball: Option<BallDistribution>,
}

fn default_suite_order() -> u32 {
    100
}

/// The policy network of `[policy.architecture]`, tagged by `kind`: `cnn` or `mlp`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum ArchitectureConfig {
    /// Gated dilated CNN: 3 layers' channels and gating flags.
    Cnn {
        /// Channels of the 3 convolution layers.
        channels: Vec<usize>,
        /// Per layer, whether it is gated (tanh x sigmoid) or plain tanh.
        gated: Vec<bool>,
    },
    /// MLP over the flattened 8-step window.
    Mlp {
        /// Widths of the hidden layers, input side first.
        hidden: Vec<usize>,
    },
}

/// An experiment's `[policy]` table.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyConfig {
    /// The network (`[policy.architecture]`).
    pub architecture: ArchitectureConfig,
    /// Standard deviation of the initial weights relative to 1/sqrt(fan-in) (0 = all zero).
    pub init_scale: f64,
    /// Clip of normalized observations (absent = no clip).
    #[serde(default)]
    pub observation_clip: Option<f32>,
    /// Butterworth low-pass cutoff on the actions in Hz (absent = no filter).
    #[serde(default)]
    pub action_filter_hz: Option<f64>,
}

/// An experiment's `[training]` table.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainingConfig {
    /// Total updates of the run over all stages.
    pub updates: u64,
    /// Worker threads (0 = one per core).
    #[serde(default)]
    pub threads: usize,
    /// Write a checkpoint every this many updates.
    pub checkpoint_every: u64,
    /// Evaluate the unperturbed policy every this many updates (best policy, stage ends).
    pub check_every: u64,
    /// Episodes of that periodic check.
    pub check_episodes: u32,
}

/// When a curriculum stage ends (whichever comes first); the last stage runs to the end.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EndCondition {
    /// After this many updates in the stage.
    #[serde(default)]
    pub updates: Option<u64>,
    /// As soon as a periodic check of the unperturbed policy reaches this success rate.
    #[serde(default)]
    pub success_at_least: Option<f64>,
}

/// One curriculum stage (`[[stages]]`): its throws, its end, its reward weights and overrides.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Stage {
    /// The stage's name, for logs and reports.
    pub name: String,
    /// forehand | full | range:A,B
    pub ball: BallDistribution,
    /// When the stage ends (absent: never before the run's end, for the last stage).
    #[serde(default)]
    pub end: EndCondition,
    /// Weights of the reward terms (`[stages.rewards]`); absent terms are off.
    pub rewards: RewardWeights,
    /// Overrides of `es.optimizer.learning_rate` and `es.sigma` in this stage (a later,
    /// finer stage takes smaller steps); the optimizer state carries over.
    #[serde(default)]
    pub learning_rate: Option<f64>,
    /// Override of `es.sigma` in this stage.
    #[serde(default)]
    pub sigma: Option<f64>,
    /// Override of `es.repeats` in this stage.
    #[serde(default)]
    pub repeats: Option<usize>,
    /// Override of `policy.action_filter_hz` in this stage (the policy's Butterworth filter
    /// on its actions; the cutoff is part of the blob the run writes).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action_filter_hz: Option<f64>,
    /// Overrides of `[rewards]` thresholds in this stage (a later stage can tighten the
    /// style limits); `paddle_table_min_distance` stays the experiment's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub thresholds: Option<toml::Table>,
    /// Missed-throw replay in this stage (absent = every episode is a fresh throw).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub replay: Option<ReplayConfig>,
}

impl Stage {
    /// The ES settings in force during this stage.
    pub fn es_config(&self, es: &EsConfig) -> EsConfig {
        let mut config = es.clone();
        if let Some(sigma) = self.sigma {
            config.sigma = sigma;
        }
        if let Some(repeats) = self.repeats {
            config.repeats = repeats;
        }
        if let Some(rate) = self.learning_rate {
            match &mut config.optimizer {
                OptimizerConfig::Sgd { learning_rate }
                | OptimizerConfig::Adam { learning_rate, .. } => *learning_rate = rate,
            }
        }
        config
    }
}

/// The most worker threads a run takes (`training.threads`, `--threads`): each is a stack
/// and two simulators, and a few thousand exhaust the process's memory maps.
pub const MAX_THREADS: usize = 256;
/// The most updates a run takes (`training.updates`, `stages[i].end.updates`): the shipped
/// policy took 300,000 (4.8 h on 2 cores), so this is months of training.
pub const MAX_UPDATES: u64 = 100_000_000;
/// The most antithetic direction pairs of an update (`es.directions`).
pub const MAX_DIRECTIONS: usize = 100_000;
/// The most rollouts per perturbation and sign (`es.repeats`, `stages[i].repeats`).
pub const MAX_REPEATS: usize = 1_000;
/// The most episodes of one update, 2 x directions x repeats: the update holds a job and an
/// outcome for each.
pub const MAX_EPISODES_PER_UPDATE: usize = 10_000_000;
/// The most values of an update's perturbation matrix, directions x the policy's parameters
/// (f32, so 1 GiB).
pub const MAX_PERTURBATION_VALUES: usize = 1 << 28;
/// The most episodes of the periodic check (`training.check_episodes`).
pub const MAX_CHECK_EPISODES: u32 = 1_000_000;
/// The most seeds a replay buffer keeps (`stages[i].replay.capacity`; 8 bytes each).
pub const MAX_REPLAY_CAPACITY: usize = 10_000_000;

/// The number of network parameters of an architecture table, or why it is not one.
fn architecture_params(architecture: &ArchitectureConfig) -> Result<usize, ArchError> {
    let architecture = match architecture {
        ArchitectureConfig::Cnn { channels, gated } => {
            Architecture::Cnn(CnnSpec::new(channels, gated)?)
        }
        ArchitectureConfig::Mlp { hidden } => Architecture::Mlp(MlpSpec::new(hidden)?),
    };
    Ok(architecture.num_params())
}

/// Why an experiment file was refused.
#[derive(Debug)]
pub enum ExperimentError {
    /// The file could not be read.
    Read {
        /// The file.
        path: PathBuf,
        /// The underlying I/O error.
        error: std::io::Error,
    },
    /// The file is not valid TOML or does not fit the experiment's tables.
    Parse {
        /// The file.
        path: PathBuf,
        /// Where: the line, and the enclosing table and key when known.
        location: String,
        /// The TOML parser's message, on one line.
        message: String,
    },
    /// A value is out of range or inconsistent with another.
    Invalid {
        /// The file.
        path: PathBuf,
        /// The offending field's path, e.g. `stages[1].replay.fraction`.
        field: String,
        /// What is wrong with the value.
        message: String,
    },
}

impl fmt::Display for ExperimentError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ExperimentError::Read { path, error } => {
                write!(f, "{}: cannot read: {error}", path.display())
            }
            ExperimentError::Parse {
                path,
                location,
                message,
            } => write!(f, "{}: {location}: {message}", path.display()),
            ExperimentError::Invalid {
                path,
                field,
                message,
            } => write!(f, "{}: {field}: {message}", path.display()),
        }
    }
}

impl std::error::Error for ExperimentError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            ExperimentError::Read { error, .. } => Some(error),
            ExperimentError::Parse { .. } | ExperimentError::Invalid { .. } => None,
        }
    }
}

/// A TOML deserialization error as one line (what the experiment's messages quote).
fn toml_message(e: &toml::de::Error) -> String {
    e.message().trim().replace('\n', " ")
}

/// Why [`Experiment::stage_thresholds`] could not merge a stage's `thresholds` over
/// `[rewards]`.
#[derive(Debug)]
pub enum ThresholdsError {
    /// `[rewards]` could not be written as a table to merge over.
    Rewards(toml::ser::Error),
    /// The merged table is not a valid set of thresholds (an unknown key, a wrong type).
    Merged {
        /// The stage whose `thresholds` were merged.
        stage: usize,
        /// The TOML deserializer's error.
        error: toml::de::Error,
    },
}

impl fmt::Display for ThresholdsError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ThresholdsError::Rewards(e) => write!(f, "{e}"),
            ThresholdsError::Merged { error, .. } => f.write_str(&toml_message(error)),
        }
    }
}

impl std::error::Error for ThresholdsError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            ThresholdsError::Rewards(e) => Some(e),
            ThresholdsError::Merged { error, .. } => Some(error),
        }
    }
}

/// Why [`Experiment::sim_config`] could not build a stage's simulator configuration.
#[derive(Debug)]
pub enum SimConfigError {
    /// The `[simulator]` table does not fit the simulator's configuration (an unknown key,
    /// a wrong type).
    Table(toml::de::Error),
    /// `simulator.paddle_table_distance_cap` is below `rewards.paddle_table_min_distance`.
    DistanceCapBelowThreshold {
        /// The `paddle_table_distance_cap` given.
        cap: f64,
        /// `rewards.paddle_table_min_distance`.
        threshold: f64,
    },
    /// The simulator refused the configuration (its error names the field).
    Invalid(rally_sim::ConfigError),
}

impl fmt::Display for SimConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SimConfigError::Table(e) => f.write_str(&toml_message(e)),
            SimConfigError::DistanceCapBelowThreshold { cap, threshold } => write!(
                f,
                "paddle_table_distance_cap {cap} is below rewards.paddle_table_min_distance {threshold}: PH would count saturated distances as too close"
            ),
            SimConfigError::Invalid(e) => write!(f, "{e}"),
        }
    }
}

impl std::error::Error for SimConfigError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            SimConfigError::Table(e) => Some(e),
            SimConfigError::DistanceCapBelowThreshold { .. } => None,
            SimConfigError::Invalid(e) => Some(e),
        }
    }
}

/// Where a TOML error is: its line and the table it sits in, so the message names the field.
fn locate(source: &str, offset: usize) -> String {
    let before = &source[..offset.min(source.len())];
    let line = before.matches('\n').count() + 1;
    let table = before
        .lines()
        .rev()
        .map(str::trim)
        .find(|l| l.starts_with('['))
        .map(|l| format!(" in {l}"))
        .unwrap_or_default();
    let line_start = before.rfind('\n').map_or(0, |i| i + 1);
    let key = source[line_start..]
        .lines()
        .next()
        .and_then(|l| l.split_once('=').map(|(k, _)| k))
        .map(str::trim)
        .filter(|k| !k.is_empty() && !k.starts_with('['))
        .map(|k| format!(" at `{k}`"))
        .unwrap_or_default();
    format!("line {line}{table}{key}")
}

/// `config` with paddle-table distances saturating at the PH threshold: the rewards only
/// ask whether a distance is below it, which an exact distance and one saturated at the
/// threshold answer alike, and the simulator settles far more poses by a bound when the cap
/// is close (the edge search runs only within the cap).
pub fn rollout_sim_config(config: SimConfig, thresholds: &RewardThresholds) -> SimConfig {
    SimConfig {
        paddle_table_distance_cap: thresholds.paddle_table_min_distance,
        ..config
    }
}

impl Experiment {
    /// Reads, parses and checks the experiment file `path`.
    pub fn load(path: &Path) -> Result<Experiment, ExperimentError> {
        let source = std::fs::read_to_string(path).map_err(|error| ExperimentError::Read {
            path: path.to_owned(),
            error,
        })?;
        Experiment::parse(&source, path)
    }

    /// Parses and checks `source`, the text of `path` (which the errors name).
    pub fn parse(source: &str, path: &Path) -> Result<Experiment, ExperimentError> {
        let experiment: Experiment =
            toml::from_str(source).map_err(|e: toml::de::Error| ExperimentError::Parse {
                path: path.to_owned(),
                location: e
                    .span()
                    .map(|s| locate(source, s.start))
                    .unwrap_or_else(|| "top level".into()),
                message: toml_message(&e),
            })?;
        let has_es = source
            .parse::<toml::Table>()
            .map(|t| t.contains_key("es"))
            .unwrap_or(true);
        let invalid = |field: &str, message: &str| ExperimentError::Invalid {
            path: path.to_owned(),
            field: field.into(),
            message: message.into(),
        };
        match experiment.algorithm {
            Algorithm::Es if !has_es => {
                return Err(invalid(
                    "es",
                    "missing table (required with algorithm = \"es\")",
                ));
            }
            Algorithm::Ppo if has_es => {
                return Err(invalid(
                    "es",
                    "not used with algorithm = \"ppo\" (PPO settings go in [ppo])",
                ));
            }
            _ => {}
        }
        experiment
            .validate()
            .map_err(|(field, message)| ExperimentError::Invalid {
                path: path.to_owned(),
                field,
                message,
            })?;
        Ok(experiment)
    }

    /// Whether update `done` (counted from 1) runs the check episodes: every
    /// `check_every` updates and the last.
    pub fn is_check_update(&self, done: u64) -> bool {
        done.is_multiple_of(self.training.check_every) || done == self.training.updates
    }

    /// Whether stage `stage`, begun after update `stage_start_update`, ends after update
    /// `done`: its `end.updates` have run, or this update's check (`check_success`, when
    /// it ran) reached `end.success_at_least`. The last stage never ends.
    pub fn stage_ends(
        &self,
        stage: usize,
        stage_start_update: u64,
        done: u64,
        check_success: Option<f64>,
    ) -> bool {
        if stage + 1 >= self.stages.len() {
            return false;
        }
        let end = &self.stages[stage].end;
        let checked = matches!(
            (end.success_at_least, check_success),
            (Some(threshold), Some(success)) if success >= threshold
        );
        let ran = end.updates.is_some_and(|n| done - stage_start_update >= n);
        checked || ran
    }

    /// The action filter cutoff in force in stage `stage` (None: no filter).
    pub fn stage_action_filter_hz(&self, stage: usize) -> Option<f64> {
        self.stages
            .get(stage)
            .and_then(|s| s.action_filter_hz)
            .or(self.policy.action_filter_hz)
    }

    /// The reward thresholds in force in stage `stage`: the experiment's `[rewards]` with the
    /// stage's `thresholds` over them.
    pub fn stage_thresholds(&self, stage: usize) -> Result<RewardThresholds, ThresholdsError> {
        let Some(overrides) = self.stages.get(stage).and_then(|s| s.thresholds.as_ref()) else {
            return Ok(self.rewards.clone());
        };
        let mut table = toml::Table::try_from(&self.rewards).map_err(ThresholdsError::Rewards)?;
        for (key, value) in overrides {
            table.insert(key.clone(), value.clone());
        }
        table
            .try_into()
            .map_err(|error| ThresholdsError::Merged { stage, error })
    }

    /// The simulator configuration of a stage: the `[simulator]` table over the simulator's
    /// defaults, with the stage's ball distribution, and paddle-table distances computed
    /// only as far as the PH penalty looks ([`rollout_sim_config`]) unless the table sets
    /// `paddle_table_distance_cap` itself.
    pub fn sim_config(&self, ball: BallDistribution) -> Result<SimConfig, SimConfigError> {
        let mut config: SimConfig = self
            .simulator
            .clone()
            .try_into()
            .map_err(SimConfigError::Table)?;
        config.distribution = ball;
        if self.simulator.contains_key("paddle_table_distance_cap") {
            let threshold = self.rewards.paddle_table_min_distance;
            if config.paddle_table_distance_cap < threshold {
                return Err(SimConfigError::DistanceCapBelowThreshold {
                    cap: config.paddle_table_distance_cap,
                    threshold,
                });
            }
        } else {
            config = rollout_sim_config(config, &self.rewards);
        }
        config.validate().map_err(SimConfigError::Invalid)?;
        Ok(config)
    }

    /// The experiment as TOML (`RUN/experiment.toml`); a PPO experiment without its placeholder
    /// `[es]`.
    pub fn to_toml(&self) -> String {
        if self.algorithm == Algorithm::Ppo {
            // A PPO experiment has no [es] table (its placeholder is never written).
            let mut table = toml::Table::try_from(self).expect("an experiment always serializes");
            table.remove("es");
            return toml::to_string(&table).expect("an experiment always serializes");
        }
        toml::to_string(self).expect("an experiment always serializes")
    }

    /// Value checks that the types cannot express, as (field path, message).
    pub fn validate(&self) -> Result<(), (String, String)> {
        let fail = |field: &str, message: String| Err((field.to_string(), message));
        match (self.algorithm, &self.ppo) {
            (Algorithm::Ppo, None) => {
                return fail(
                    "ppo",
                    "missing table (required with algorithm = \"ppo\")".into(),
                );
            }
            (Algorithm::Es, Some(_)) => {
                return fail(
                    "ppo",
                    "given but algorithm is \"es\" (set algorithm = \"ppo\")".into(),
                );
            }
            (Algorithm::Ppo, Some(ppo)) => {
                let ArchitectureConfig::Cnn { gated, .. } = &self.policy.architecture else {
                    return fail(
                        "policy.architecture",
                        "PPO trains the gated CNN only (kind = \"cnn\")".into(),
                    );
                };
                ppo.validate(gated)?;
                if self.policy.action_filter_hz.is_some()
                    || self.stages.iter().any(|s| s.action_filter_hz.is_some())
                {
                    return fail(
                        "policy.action_filter_hz",
                        "not supported with algorithm = \"ppo\"".into(),
                    );
                }
                if self.stages.iter().any(|s| s.replay.is_some()) {
                    return fail(
                        "stages.replay",
                        "not supported with algorithm = \"ppo\"".into(),
                    );
                }
            }
            (Algorithm::Es, None) => {}
        }
        let es = &self.es;
        if !(1..=MAX_DIRECTIONS).contains(&es.directions) {
            return fail(
                "es.directions",
                format!("must be in 1..={MAX_DIRECTIONS}, got {}", es.directions),
            );
        }
        if !(es.sigma > 0.0 && es.sigma.is_finite()) {
            return fail("es.sigma", format!("must be > 0, got {}", es.sigma));
        }
        if !(1..=MAX_REPEATS).contains(&es.repeats) {
            return fail(
                "es.repeats",
                format!("must be in 1..={MAX_REPEATS}, got {}", es.repeats),
            );
        }
        // Both are bounded above, so the product cannot overflow.
        let episodes = 2 * es.directions * es.repeats;
        if episodes > MAX_EPISODES_PER_UPDATE {
            return fail(
                "es.repeats",
                format!(
                    "2 x es.directions ({}) x repeats ({}) = {episodes} episodes per update, at most {MAX_EPISODES_PER_UPDATE}",
                    es.directions, es.repeats
                ),
            );
        }
        if es.top_directions == 0 || es.top_directions > es.directions {
            return fail(
                "es.top_directions",
                format!(
                    "must be in 1..=es.directions ({}), got {}",
                    es.directions, es.top_directions
                ),
            );
        }
        if !(es.weight_decay >= 0.0 && es.weight_decay.is_finite()) {
            return fail(
                "es.weight_decay",
                format!("must be >= 0, got {}", es.weight_decay),
            );
        }
        let lr = es.optimizer.learning_rate();
        if !(lr > 0.0 && lr.is_finite()) {
            return fail(
                "es.optimizer.learning_rate",
                format!("must be > 0, got {lr}"),
            );
        }
        if let OptimizerConfig::Adam {
            beta1,
            beta2,
            epsilon,
            ..
        } = es.optimizer
        {
            for (name, beta) in [("beta1", beta1), ("beta2", beta2)] {
                if !(0.0..1.0).contains(&beta) {
                    return fail(
                        &format!("es.optimizer.{name}"),
                        format!("must be in [0, 1), got {beta}"),
                    );
                }
            }
            if epsilon.is_nan() || epsilon <= 0.0 {
                return fail(
                    "es.optimizer.epsilon",
                    format!("must be > 0, got {epsilon}"),
                );
            }
        }

        let p = &self.policy;
        let params = architecture_params(&p.architecture)
            .map_err(|e| ("policy.architecture".to_string(), e.to_string()))?;
        if es.directions.saturating_mul(params) > MAX_PERTURBATION_VALUES {
            return fail(
                "es.directions",
                format!(
                    "{} directions of the policy's {params} parameters are {} perturbation values per update, at most {MAX_PERTURBATION_VALUES} (1 GiB)",
                    es.directions,
                    es.directions.saturating_mul(params)
                ),
            );
        }
        if es.orthogonal && es.directions > params {
            return fail(
                "es.directions",
                format!(
                    "orthogonal directions need at most as many directions as the policy has parameters ({params}), got {}",
                    es.directions
                ),
            );
        }
        if !(0.0..=MAX_INIT_SCALE).contains(&p.init_scale) {
            return fail(
                "policy.init_scale",
                format!("must be 0-{MAX_INIT_SCALE}, got {}", p.init_scale),
            );
        }
        if let Some(clip) = p.observation_clip
            && !(clip > 0.0 && clip.is_finite())
        {
            return fail(
                "policy.observation_clip",
                format!("must be > 0, got {clip}"),
            );
        }
        if let Some(hz) = p.action_filter_hz
            && !(hz > 0.0 && hz < 50.0)
        {
            return fail(
                "policy.action_filter_hz",
                format!("must be in (0, 50) Hz (below Nyquist at 100 Hz), got {hz}"),
            );
        }

        let t = &self.training;
        if !(1..=MAX_UPDATES).contains(&t.updates) {
            return fail(
                "training.updates",
                format!("must be in 1..={MAX_UPDATES}, got {}", t.updates),
            );
        }
        if t.threads > MAX_THREADS {
            return fail(
                "training.threads",
                format!(
                    "must be at most {MAX_THREADS} (0 = one per core), got {}",
                    t.threads
                ),
            );
        }
        if t.checkpoint_every == 0 {
            return fail("training.checkpoint_every", "must be >= 1, got 0".into());
        }
        if t.check_every == 0 {
            return fail("training.check_every", "must be >= 1, got 0".into());
        }
        if !(1..=MAX_CHECK_EPISODES).contains(&t.check_episodes) {
            return fail(
                "training.check_episodes",
                format!(
                    "must be in 1..={MAX_CHECK_EPISODES}, got {}",
                    t.check_episodes
                ),
            );
        }

        if let Some(suite) = &self.suite
            && !(1..=100).contains(&suite.seeds)
        {
            return fail(
                "suite.seeds",
                format!("must be in 1..=100, got {}", suite.seeds),
            );
        }
        validate_thresholds(&self.rewards, "rewards")?;
        for (i, stage) in self.stages.iter().enumerate() {
            if let Some(table) = &stage.thresholds {
                let at = format!("stages[{i}].thresholds");
                if table.contains_key("paddle_table_min_distance") {
                    return fail(
                        &format!("{at}.paddle_table_min_distance"),
                        "is the experiment's (the simulator's distance cap follows it)".into(),
                    );
                }
                let merged = self
                    .stage_thresholds(i)
                    .map_err(|e| (at.clone(), e.to_string()))?;
                validate_thresholds(&merged, &at)?;
            }
        }

        if self.simulator.contains_key("distribution") {
            return fail(
                "simulator.distribution",
                "the ball distribution is set per stage, as stages[i].ball".into(),
            );
        }
        self.sim_config(
            self.stages
                .first()
                .map_or(BallDistribution::Full, |s| s.ball),
        )
        .map_err(|e| ("simulator".to_string(), e.to_string()))?;

        if self.stages.is_empty() {
            return fail("stages", "at least one [[stages]] is needed".into());
        }
        let last = self.stages.len() - 1;
        for (i, stage) in self.stages.iter().enumerate() {
            let at = |field: &str| format!("stages[{i}].{field}");
            if let Some(n) = stage.end.updates
                && !(1..=MAX_UPDATES).contains(&n)
            {
                return fail(
                    &at("end.updates"),
                    format!("must be in 1..={MAX_UPDATES}, got {n}"),
                );
            }
            if let Some(s) = stage.end.success_at_least
                && !(0.0..=1.0).contains(&s)
            {
                return fail(
                    &at("end.success_at_least"),
                    format!("must be in [0, 1], got {s}"),
                );
            }
            if i < last && stage.end.updates.is_none() && stage.end.success_at_least.is_none() {
                return fail(
                    &at("end"),
                    "every stage but the last needs updates or success_at_least".into(),
                );
            }
            for (name, value) in [
                ("learning_rate", stage.learning_rate),
                ("sigma", stage.sigma),
            ] {
                if let Some(v) = value
                    && !(v > 0.0 && v.is_finite())
                {
                    return fail(&at(name), format!("must be > 0, got {v}"));
                }
            }
            if let Some(repeats) = stage.repeats {
                if !(1..=MAX_REPEATS).contains(&repeats) {
                    return fail(
                        &at("repeats"),
                        format!("must be in 1..={MAX_REPEATS}, got {repeats}"),
                    );
                }
                let episodes = 2 * es.directions * repeats;
                if episodes > MAX_EPISODES_PER_UPDATE {
                    return fail(
                        &at("repeats"),
                        format!(
                            "2 x es.directions ({}) x repeats ({repeats}) = {episodes} episodes per update, at most {MAX_EPISODES_PER_UPDATE}",
                            es.directions
                        ),
                    );
                }
            }
            if let Some(hz) = stage.action_filter_hz
                && !(hz > 0.0 && hz < 50.0)
            {
                return fail(
                    &at("action_filter_hz"),
                    format!("must be in (0, 50) Hz (below Nyquist at 100 Hz), got {hz}"),
                );
            }
            if let Some(replay) = &stage.replay {
                if let Err((field, message)) = replay.validate() {
                    return fail(&at(field), message);
                }
                if replay.capacity > MAX_REPLAY_CAPACITY {
                    return fail(
                        &at("replay.capacity"),
                        format!(
                            "must be in 1..={MAX_REPLAY_CAPACITY}, got {}",
                            replay.capacity
                        ),
                    );
                }
            }
            let w = &stage.rewards;
            for (name, value) in [
                ("st", w.st),
                ("ic", w.ic),
                ("bbr", w.bbr),
                ("ph", w.ph),
                ("ja", w.ja),
                ("v", w.v),
                ("a", w.a),
                ("j", w.j),
                ("cps", w.cps),
                ("dcps", w.dcps),
                ("cpt", w.cpt),
                ("dtr", w.dtr),
                ("landing_bonus", w.landing_bonus),
                ("jw", w.jw),
                ("vm", w.vm),
                ("am", w.am),
                ("jrm", w.jrm),
            ] {
                if !(value >= 0.0 && value.is_finite()) {
                    return fail(
                        &at(&format!("rewards.{name}")),
                        format!("weights are sizes, must be >= 0, got {value}"),
                    );
                }
            }
        }
        Ok(())
    }
}

/// Checks one set of reward thresholds; `prefix` names where they came from.
fn validate_thresholds(r: &RewardThresholds, prefix: &str) -> Result<(), (String, String)> {
    let fail = |field: &str, message: String| Err((field.to_string(), message));
    for (name, value) in [
        ("base_rotation_limit", r.base_rotation_limit),
        ("paddle_table_min_distance", r.paddle_table_min_distance),
        ("joint_limit_margin", r.joint_limit_margin),
        ("velocity_fraction", r.velocity_fraction),
        ("acceleration_fraction", r.acceleration_fraction),
        ("jerk_per_acceleration", r.jerk_per_acceleration),
        ("pose_centre_width", r.pose_centre_width),
        ("velocity_metric_scale", r.velocity_metric_scale),
        ("acceleration_metric_scale", r.acceleration_metric_scale),
        ("joint_range_metric_scale", r.joint_range_metric_scale),
    ] {
        if !(value > 0.0 && value.is_finite()) {
            return fail(
                &format!("{prefix}.{name}"),
                format!("must be > 0, got {value}"),
            );
        }
    }
    if r.joint_limit_margin >= 0.5 {
        return fail(
            &format!("{prefix}.joint_limit_margin"),
            format!("must be < 0.5 of the range, got {}", r.joint_limit_margin),
        );
    }
    // CPT tells the halves apart by the signs of J1 and J4 in the two reference poses.
    for (name, index) in [("J1", 0), ("J4", 3)] {
        if r.forehand_pose[index] * r.backhand_pose[index] >= 0.0 {
            return fail(
                &format!("{prefix}.backhand_pose"),
                format!("{name} must have the opposite sign of forehand_pose's (nonzero) {name}"),
            );
        }
    }
    for (name, pose) in [
        ("forehand_pose", &r.forehand_pose),
        ("backhand_pose", &r.backhand_pose),
    ] {
        if let Some(j) = pose.iter().position(|v| !v.is_finite()) {
            return fail(&format!("{prefix}.{name}[{j}]"), "must be finite".into());
        }
    }

    for (name, values) in [
        ("window_centre", &r.window_centre),
        ("window_half_width", &r.window_half_width),
    ] {
        if let Some(j) = values.iter().position(|v| !v.is_finite()) {
            return fail(&format!("{prefix}.{name}[{j}]"), "must be finite".into());
        }
    }
    if let Some(j) = r.window_half_width.iter().position(|&v| v <= 0.0) {
        return fail(
            &format!("{prefix}.window_half_width[{j}]"),
            "must be > 0".into(),
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOOD: &str = r#"
name = "t"
seed = 3

[policy]
init_scale = 0.1
architecture = { kind = "cnn", channels = [8, 12, 8], gated = [true, true, false] }

[es]
directions = 8
sigma = 0.02
repeats = 2
top_directions = 4
shaping = "standardize"
state_normalization = true
optimizer = { kind = "adam", learning_rate = 0.01 }

[training]
updates = 10
checkpoint_every = 5
check_every = 5
check_episodes = 20

[rewards]
paddle_table_min_distance = 0.04

[[stages]]
name = "one"
ball = "range:0.3,0.7"
end = { updates = 5 }
rewards = { st = 1.0, dcps = 0.5 }

[[stages]]
name = "two"
ball = "forehand"
rewards = { st = 1.0 }
"#;

    fn parse(source: &str) -> Result<Experiment, String> {
        Experiment::parse(source, Path::new("e.toml")).map_err(|e| e.to_string())
    }

    #[test]
    fn a_good_file_parses_with_defaults_and_round_trips() {
        let e = parse(GOOD).unwrap();
        assert_eq!(e.es.directions, 8);
        assert_eq!(e.rewards.paddle_table_min_distance, 0.04);
        assert_eq!(e.rewards.joint_limit_margin, 0.05);
        assert_eq!(
            e.stages[0].ball,
            BallDistribution::Range {
                inner: 0.3,
                outer: 0.7
            }
        );
        assert_eq!(e.stages[0].rewards.dcps, 0.5);
        assert_eq!(e.stages[1].rewards.cpt, 0.0);
        assert_eq!(e.stages[0].es_config(&e.es), e.es);
        let mut fine = e.stages[1].clone();
        fine.learning_rate = Some(0.001);
        fine.sigma = Some(0.01);
        fine.repeats = Some(7);
        let es = fine.es_config(&e.es);
        assert_eq!((es.sigma, es.optimizer.learning_rate()), (0.01, 0.001));
        assert_eq!(es.repeats, 7);
        assert_eq!(parse(&e.to_toml()).unwrap(), e);
    }

    #[test]
    fn unknown_fields_are_refused_naming_the_field() {
        let bad = GOOD.replace("sigma = 0.02", "sigma = 0.02\nsigmaa = 1");
        let message = parse(&bad).unwrap_err();
        assert!(message.contains("sigmaa"), "{message}");
        assert!(message.contains("[es]"), "{message}");
        assert!(!message.contains('\n'));
        let bad = GOOD.replace("st = 1.0, dcps", "stt = 1.0, dcps");
        assert!(parse(&bad).unwrap_err().contains("stt"));
    }

    #[test]
    fn bad_values_are_refused_naming_the_field() {
        for (from, to, expected) in [
            (
                "sigma = 0.02",
                "sigma = -0.1",
                "e.toml: es.sigma: must be > 0, got -0.1",
            ),
            ("directions = 8", "directions = 0", "es.directions"),
            (
                "top_directions = 4",
                "top_directions = 9",
                "es.top_directions",
            ),
            ("repeats = 2", "repeats = 0", "es.repeats"),
            (
                "learning_rate = 0.01",
                "learning_rate = 0.0",
                "es.optimizer.learning_rate",
            ),
            ("updates = 10", "updates = 0", "training.updates"),
            ("ball = \"forehand\"", "ball = \"left\"", "at `ball`"),
            ("range:0.3,0.7", "range:0.7,0.3", "at `ball`"),
            ("end = { updates = 5 }\n", "", "stages[0].end"),
            ("dcps = 0.5", "dcps = -0.5", "stages[0].rewards.dcps"),
            (
                "paddle_table_min_distance = 0.04",
                "joint_limit_margin = 0.7",
                "rewards.joint_limit_margin",
            ),
            ("init_scale = 0.1", "init_scale = -1.0", "policy.init_scale"),
            (
                "init_scale = 0.1",
                "init_scale = 1e308",
                "policy.init_scale",
            ),
            (
                "name = \"two\"",
                "name = \"two\"\nsigma = 0.0",
                "stages[1].sigma",
            ),
            (
                "name = \"two\"",
                "name = \"two\"\nlearning_rate = -1.0",
                "stages[1].learning_rate",
            ),
            (
                "name = \"two\"",
                "name = \"two\"\nreplay = { fraction = 1.5, capacity = 10 }",
                "stages[1].replay.fraction: must be in (0, 1), got 1.5",
            ),
            (
                "name = \"two\"",
                "name = \"two\"\nreplay = { fraction = 0.5, capacity = 0 }",
                "stages[1].replay.capacity",
            ),
            (
                "name = \"two\"",
                "name = \"two\"\nreplay = { fraction = 0.5, capacity = 9, on = \"x\" }",
                "unknown field `on`",
            ),
        ] {
            assert!(GOOD.contains(from), "{from}");
            let message = parse(&GOOD.replace(from, to)).unwrap_err();
            assert!(message.contains(expected), "{from} -> {to}: {message}");
        }
        let no_stages = GOOD.split("[[stages]]").next().unwrap();
        assert!(parse(no_stages).unwrap_err().contains("stages"));
    }

    #[test]
    fn counts_too_large_to_allocate_are_refused_naming_the_field() {
        let mlp = "architecture = { kind = \"mlp\", hidden = [256, 256, 256, 256] }";
        for (edits, expected) in [
            (
                vec![("directions = 8", "directions = 4000000000000")],
                "e.toml: es.directions: must be in 1..=100000, got 4000000000000",
            ),
            (
                vec![("repeats = 2", "repeats = 5000")],
                "es.repeats: must be in 1..=1000, got 5000",
            ),
            (
                vec![
                    ("directions = 8", "directions = 100000"),
                    ("repeats = 2", "repeats = 60"),
                ],
                "es.repeats: 2 x es.directions (100000) x repeats (60) = 12000000 episodes per update, at most 10000000",
            ),
            (
                vec![("check_episodes = 20", "check_episodes = 4000000000")],
                "training.check_episodes: must be in 1..=1000000, got 4000000000",
            ),
            (
                vec![("updates = 10", "updates = 1000000000000")],
                "training.updates: must be in 1..=100000000",
            ),
            (
                vec![("updates = 10", "updates = 10\nthreads = 100000")],
                "training.threads: must be at most 256",
            ),
            (
                vec![("end = { updates = 5 }", "end = { updates = 1000000000000 }")],
                "stages[0].end.updates: must be in 1..=100000000",
            ),
            (
                vec![("name = \"two\"", "name = \"two\"\nrepeats = 5000")],
                "stages[1].repeats: must be in 1..=1000, got 5000",
            ),
            (
                vec![(
                    "name = \"two\"",
                    "name = \"two\"\nreplay = { fraction = 0.5, capacity = 100000000000 }",
                )],
                "stages[1].replay.capacity: must be in 1..=10000000",
            ),
            (
                vec![
                    ("directions = 8", "directions = 2000"),
                    (
                        "shaping = \"standardize\"",
                        "shaping = \"standardize\"\northogonal = true",
                    ),
                ],
                "es.directions: orthogonal directions need at most as many directions as the policy has parameters (976), got 2000",
            ),
            (
                vec![
                    ("directions = 8", "directions = 100000"),
                    (
                        "architecture = { kind = \"cnn\", channels = [8, 12, 8], gated = [true, true, false] }",
                        mlp,
                    ),
                ],
                "es.directions: 100000 directions of the policy's",
            ),
            (
                vec![("channels = [8, 12, 8]", "channels = [8, 12]")],
                "policy.architecture:",
            ),
        ] {
            let mut text = GOOD.to_string();
            for (from, to) in &edits {
                assert!(text.contains(from), "{from}");
                text = text.replace(from, to);
            }
            let message = parse(&text).unwrap_err();
            assert!(message.contains(expected), "{edits:?}: {message}");
            assert!(!message.contains('\n'), "{message}");
        }
        // The largest values that fit are accepted.
        let largest = GOOD
            .replace("directions = 8", "directions = 100000")
            .replace("repeats = 2", "repeats = 50")
            .replace("check_episodes = 20", "check_episodes = 1000000")
            .replace("updates = 10", "updates = 100000000\nthreads = 256");
        parse(&largest).unwrap();
    }

    #[test]
    fn type_errors_name_the_line_and_table() {
        let message = parse(&GOOD.replace("repeats = 2", "repeats = \"two\"")).unwrap_err();
        assert!(
            message.contains("[es]") && message.contains("repeats"),
            "{message}"
        );
    }

    #[test]
    fn a_stage_ends_on_its_length_or_its_check_and_the_last_never() {
        // GOOD: 10 updates, checks every 5, stage 0 of 5 updates, then stage 1 (the last).
        let e = parse(GOOD).unwrap();
        assert!(e.is_check_update(5) && e.is_check_update(10));
        assert!(!e.is_check_update(4) && !e.is_check_update(7));
        assert!(!e.stage_ends(0, 0, 4, None));
        assert!(e.stage_ends(0, 0, 5, None));
        assert!(
            !e.stage_ends(0, 2, 6, None),
            "counted from the stage's start"
        );
        assert!(
            !e.stage_ends(1, 5, 1000, Some(1.0)),
            "the last stage never ends"
        );
        let by_check = GOOD.replace("end = { updates = 5 }", "end = { success_at_least = 0.8 }");
        let e = parse(&by_check).unwrap();
        assert!(!e.stage_ends(0, 0, 5, None), "no check, no end");
        assert!(!e.stage_ends(0, 0, 5, Some(0.79)));
        assert!(e.stage_ends(0, 0, 5, Some(0.8)));
    }

    #[test]
    fn a_stage_overrides_thresholds_and_bad_overrides_name_the_stage() {
        let tightened = GOOD.replace(
            "name = \"two\"\nball = \"forehand\"",
            "name = \"two\"\nball = \"forehand\"\nthresholds = { acceleration_fraction = 0.2, window_half_width = [0.5, 0.1, 0.6, 0.5, 0.5, 0.6, 0.6, 0.8] }",
        );
        let e = parse(&tightened).unwrap();
        assert_eq!(e.stage_thresholds(0).unwrap(), e.rewards);
        let two = e.stage_thresholds(1).unwrap();
        assert_eq!(two.acceleration_fraction, 0.2);
        assert_eq!(two.window_half_width[1], 0.1);
        // Everything else is the experiment's.
        assert_eq!(two.paddle_table_min_distance, 0.04);
        assert_eq!(two.velocity_fraction, e.rewards.velocity_fraction);
        for (bad, field) in [
            (
                "thresholds = { acceleration_fraction = -1.0 }",
                "stages[1].thresholds.acceleration_fraction",
            ),
            (
                "thresholds = { paddle_table_min_distance = 0.1 }",
                "stages[1].thresholds.paddle_table_min_distance",
            ),
            (
                "thresholds = { velocity_fractoin = 0.1 }",
                "velocity_fractoin",
            ),
            (
                "thresholds = { window_half_width = [0.5, 0.0, 0.6, 0.5, 0.5, 0.6, 0.6, 0.8] }",
                "window_half_width[1]",
            ),
        ] {
            let text = GOOD.replace(
                "name = \"two\"\nball = \"forehand\"",
                &format!("name = \"two\"\nball = \"forehand\"\n{bad}"),
            );
            let error = parse(&text).unwrap_err();
            assert!(error.contains(field), "{field}: {error}");
        }
    }

    #[test]
    fn simulator_table_reaches_the_simulator_and_is_checked() {
        let with_noise = GOOD.replace(
            "[rewards]",
            "[simulator]\ndisturbances = { ball_noise = 0.01 }\n\n[rewards]",
        );
        let e = parse(&with_noise).unwrap();
        let config = e.sim_config(BallDistribution::Forehand).unwrap();
        assert_eq!(config.disturbances.ball_noise, 0.01);
        assert_eq!(config.distribution, BallDistribution::Forehand);
        let unknown = GOOD.replace("[rewards]", "[simulator]\ngravityy = 1.0\n\n[rewards]");
        let message = parse(&unknown).unwrap_err();
        assert!(
            message.contains("simulator") && message.contains("gravityy"),
            "{message}"
        );
        let distribution = GOOD.replace(
            "[rewards]",
            "[simulator]\ndistribution = \"full\"\n\n[rewards]",
        );
        assert!(
            parse(&distribution)
                .unwrap_err()
                .contains("simulator.distribution")
        );
        // Rollouts compute paddle-table distances up to the PH threshold, unless the file
        // asks for more; less than the threshold would make PH wrong.
        assert_eq!(
            config.paddle_table_distance_cap,
            e.rewards.paddle_table_min_distance
        );
        let wider = GOOD.replace(
            "[rewards]",
            "[simulator]\npaddle_table_distance_cap = 0.2\n\n[rewards]",
        );
        let config = parse(&wider)
            .unwrap()
            .sim_config(BallDistribution::Forehand)
            .unwrap();
        assert_eq!(config.paddle_table_distance_cap, 0.2);
        let narrower = GOOD.replace(
            "[rewards]",
            "[simulator]\npaddle_table_distance_cap = 0.001\n\n[rewards]",
        );
        let message = parse(&narrower).unwrap_err();
        assert!(
            message.contains("simulator")
                && message.contains("below rewards.paddle_table_min_distance"),
            "{message}"
        );
    }

    #[test]
    fn stage_errors_are_typed_and_keep_their_cause() {
        use std::error::Error;
        let good = parse(GOOD).unwrap();
        let mut e = good.clone();
        e.simulator.insert(
            "paddle_table_distance_cap".into(),
            toml::Value::Float(0.001),
        );
        let threshold = e.rewards.paddle_table_min_distance;
        let error = e.sim_config(BallDistribution::Forehand).unwrap_err();
        assert!(
            matches!(
                error,
                SimConfigError::DistanceCapBelowThreshold { cap, threshold: t }
                    if cap == 0.001 && t == threshold
            ),
            "{error:?}"
        );
        let mut e = good.clone();
        e.simulator
            .insert("no_such_setting".into(), toml::Value::Integer(1));
        let error = e.sim_config(BallDistribution::Forehand).unwrap_err();
        assert!(matches!(error, SimConfigError::Table(_)), "{error:?}");
        assert!(error.source().is_some());
        assert!(!error.to_string().contains('\n'));
        let mut e = good.clone();
        e.simulator
            .insert("gravity".into(), toml::Value::Float(-1.0));
        let error = e.sim_config(BallDistribution::Forehand).unwrap_err();
        assert!(matches!(error, SimConfigError::Invalid(_)), "{error:?}");
        assert!(error.to_string().contains("gravity"), "{error}");
        let mut e = good;
        let mut overrides = toml::Table::new();
        overrides.insert("no_such_threshold".into(), toml::Value::Float(1.0));
        e.stages[0].thresholds = Some(overrides);
        let error = e.stage_thresholds(0).unwrap_err();
        assert!(
            matches!(error, ThresholdsError::Merged { stage: 0, .. }),
            "{error:?}"
        );
        assert!(error.source().is_some());
    }
}
