//! `trainer suite`: every experiment of a folder, each over its seeds, run to the end one
//! after another and resumable at any point (each run checkpoints every few seconds); its
//! status with the time left; and the results page that sets the finished runs beside the
//! paper's tables.
//!
//! Layout: the folder holds experiment files (`*.toml`) and `paper-values.toml` (the
//! paper's tables, [`PaperTables`]). Run k of experiment NAME trains with the experiment's
//! seed + k in `RUNS/NAME/seed-k/` (a normal run directory: `trainer train --resume` works
//! on it), and leaves `final.safetensors` there when it finishes.

use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

use rally_policy::PolicyParams;
use rally_sim::{Disturbances, SimConfig};
use serde::{Deserialize, Serialize};

use crate::checkpoint::Checkpoint;
use crate::config::Algorithm;
use crate::config::{Experiment, ExperimentError};
use crate::eval::{EvalReport, evaluate};
use crate::metrics_log::{UpdateMetrics, read_metrics};
use crate::ppo::{PpoCheckpoint, PpoTrainer};
use crate::rollout::{EnvironmentError, Worker, WorkerPool};
use crate::sim_env::SimEnvironment;
use crate::train::{RunEnd, TrainError, Trainer, initial_params};

/// The file of the paper's tables in a suite folder.
pub const PAPER_VALUES: &str = "paper-values.toml";
/// The experiment name a table row uses for untrained policies (the initial policies of the
/// first experiment of the suite that the row's table lists, seed by seed).
pub const RANDOM_ROW: &str = "random";
/// What the results page evaluates every finished run on.
pub const EVAL_EPISODES: usize = 2500;
/// Seed of the evaluation throws of the results page (`seeds::eval_episode`), fixed so cached
/// evaluations stay comparable.
pub const EVAL_SEED: u64 = 4242;

/// Why a suite could not be planned, run or tabulated; one line naming the file.
#[derive(Debug)]
pub enum SuiteError {
    /// The suite folder or one of its files is unusable (missing, malformed, inconsistent).
    Folder {
        /// The folder or file at fault.
        path: PathBuf,
        /// What is wrong with it.
        message: String,
    },
    /// An experiment file failed to load; the error names the file.
    Experiment(ExperimentError),
    /// A run failed to start, train or finish.
    Train {
        /// The run's label, `NAME/seed-K`.
        run: String,
        /// The trainer's error.
        error: RunTrainError,
    },
    /// Evaluating a finished run (or a random row's initial policy) failed.
    Eval {
        /// The run's label, `NAME/seed-K` or `random/seed-K`.
        run: String,
        /// The evaluation's error.
        error: RunEvalError,
    },
    /// Reading or writing a file failed.
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying I/O error.
        error: std::io::Error,
    },
}

impl std::fmt::Display for SuiteError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            SuiteError::Folder { path, message } => write!(f, "{}: {message}", path.display()),
            SuiteError::Experiment(e) => write!(f, "{e}"),
            SuiteError::Train { run, error } => write!(f, "run {run}: {error}"),
            SuiteError::Eval { run, error } => write!(f, "evaluating {run}: {error}"),
            SuiteError::Io { path, error } => write!(f, "{}: {error}", path.display()),
        }
    }
}

impl std::error::Error for SuiteError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            SuiteError::Experiment(e) => Some(e),
            SuiteError::Train { error, .. } => Some(error),
            SuiteError::Eval { error, .. } => Some(error),
            SuiteError::Io { error, .. } => Some(error),
            SuiteError::Folder { .. } => None,
        }
    }
}

/// Why a run of the suite failed to start, train or finish.
#[derive(Debug)]
pub enum RunTrainError {
    /// The trainer failed (or the run's PPO checkpoint could not be read).
    Train(TrainError),
    /// The run's ES checkpoint could not be read.
    Checkpoint(crate::checkpoint::CheckpointError),
    /// A PPO run was given several ranks.
    PpoOverRanks,
}

impl std::fmt::Display for RunTrainError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            RunTrainError::Train(e) => write!(f, "{e}"),
            RunTrainError::Checkpoint(e) => write!(f, "{e}"),
            RunTrainError::PpoOverRanks => f.write_str(
                "a PPO run needs one process (run the suite without mpirun, or with -n 1)",
            ),
        }
    }
}

impl std::error::Error for RunTrainError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            RunTrainError::Train(e) => Some(e),
            RunTrainError::Checkpoint(e) => Some(e),
            RunTrainError::PpoOverRanks => None,
        }
    }
}

/// Why evaluating a run of the suite (its final policy, or a random row's initial one)
/// failed.
#[derive(Debug)]
pub enum RunEvalError {
    /// The run's final policy could not be loaded.
    Policy(rally_policy::BlobError),
    /// A random row's initial policy could not be built.
    Initial(crate::train::TrainError),
    /// The evaluation's simulator configuration was refused.
    Simulator(crate::config::SimConfigError),
    /// An environment could not be built or an episode could not be run.
    Environment(EnvironmentError),
    /// The run's metrics log could not be read (for the paper table's curves).
    Metrics(crate::metrics_log::MetricsLogError),
}

impl std::fmt::Display for RunEvalError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            RunEvalError::Policy(e) => write!(f, "{e}"),
            RunEvalError::Initial(e) => write!(f, "{e}"),
            RunEvalError::Simulator(e) => write!(f, "{e}"),
            RunEvalError::Environment(e) => write!(f, "{e}"),
            RunEvalError::Metrics(e) => write!(f, "{e}"),
        }
    }
}

impl std::error::Error for RunEvalError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            RunEvalError::Policy(e) => Some(e),
            RunEvalError::Initial(e) => Some(e),
            RunEvalError::Simulator(e) => Some(e),
            RunEvalError::Environment(e) => Some(e),
            RunEvalError::Metrics(e) => Some(e),
        }
    }
}

/// One run of the suite: an experiment at one of its seeds.
#[derive(Clone, Debug)]
pub struct SuiteRun {
    /// The experiment with the run's seed.
    pub experiment: Experiment,
    /// The experiment file the run comes from.
    pub file: PathBuf,
    /// K: the run trains with the experiment's seed + K.
    pub seed_index: usize,
    /// The run directory, `RUNS/NAME/seed-K`.
    pub dir: PathBuf,
}

impl SuiteRun {
    /// `NAME/seed-K`.
    pub fn label(&self) -> String {
        format!("{}/seed-{}", self.experiment.name, self.seed_index)
    }

    /// Where a finished run leaves its final policy: `final.safetensors` in its directory.
    pub fn final_policy(&self) -> PathBuf {
        self.dir.join("final.safetensors")
    }
}

/// Where a run stands.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum RunState {
    /// No checkpoint yet.
    NotStarted,
    /// Checkpointed at `update` (of the experiment's `training.updates`) after `wall_s` seconds
    /// of training.
    InProgress {
        /// Updates done, of the experiment's `training.updates`.
        update: u64,
        /// Training wall time so far over all sessions (s).
        wall_s: f64,
    },
    /// All updates done and the final policy written, after `wall_s` seconds and `episodes`
    /// training episodes.
    Finished {
        /// Training wall time over all sessions (s).
        wall_s: f64,
        /// Training episodes the run took.
        episodes: u64,
    },
}

/// Whether `pattern` (`*` matches any run of characters) matches all of `name`.
pub fn matches(pattern: &str, name: &str) -> bool {
    let parts: Vec<&str> = pattern.split('*').collect();
    if parts.len() == 1 {
        return pattern == name;
    }
    let mut rest = name;
    for (index, part) in parts.iter().enumerate() {
        if index == 0 {
            let Some(after) = rest.strip_prefix(part) else {
                return false;
            };
            rest = after;
        } else if index == parts.len() - 1 {
            return rest.ends_with(part);
        } else {
            let Some(at) = rest.find(part) else {
                return false;
            };
            rest = &rest[at + part.len()..];
        }
    }
    true
}

/// The experiment files of `folder` (every `*.toml` but [`PAPER_VALUES`]), sorted.
pub fn experiment_files(folder: &Path) -> Result<Vec<PathBuf>, SuiteError> {
    let entries = std::fs::read_dir(folder).map_err(|error| SuiteError::Io {
        path: folder.to_owned(),
        error,
    })?;
    let mut files: Vec<PathBuf> = entries
        .filter_map(|entry| entry.ok().map(|e| e.path()))
        .filter(|path| {
            path.extension().is_some_and(|ext| ext == "toml")
                && path.file_name().is_some_and(|name| name != PAPER_VALUES)
        })
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(SuiteError::Folder {
            path: folder.to_owned(),
            message: "holds no experiment files (*.toml)".into(),
        });
    }
    Ok(files)
}

/// Every run of the suite in `folder`, in order: by the experiments' `[suite] order`, then
/// file name, seeds 0.. of each.
/// `seeds` overrides each experiment's `[suite] seeds` (1 without either); `only` keeps the
/// experiments whose name matches the pattern.
pub fn plan(
    folder: &Path,
    runs: &Path,
    seeds: Option<usize>,
    only: Option<&str>,
) -> Result<Vec<SuiteRun>, SuiteError> {
    let mut plan = Vec::new();
    let mut names = std::collections::BTreeMap::new();
    let mut experiments = experiment_files(folder)?
        .into_iter()
        .map(|file| {
            Experiment::load(&file)
                .map(|experiment| (file, experiment))
                .map_err(SuiteError::Experiment)
        })
        .collect::<Result<Vec<_>, _>>()?;
    experiments.sort_by_key(|(file, e)| (e.suite.as_ref().map_or(100, |s| s.order), file.clone()));
    for (file, experiment) in experiments {
        if let Some(other) = names.insert(experiment.name.clone(), file.clone()) {
            return Err(SuiteError::Folder {
                path: file,
                message: format!(
                    "experiment name \"{}\" is also {}'s",
                    experiment.name,
                    other.display()
                ),
            });
        }
        if only.is_some_and(|pattern| !matches(pattern, &experiment.name)) {
            continue;
        }
        let count = seeds
            .or(experiment.suite.as_ref().map(|s| s.seeds))
            .unwrap_or(1);
        for seed_index in 0..count {
            let mut run = experiment.clone();
            run.seed = experiment.seed.wrapping_add(seed_index as u64);
            plan.push(SuiteRun {
                dir: runs
                    .join(&experiment.name)
                    .join(format!("seed-{seed_index}")),
                experiment: run,
                file: file.clone(),
                seed_index,
            });
        }
    }
    if plan.is_empty() {
        return Err(SuiteError::Folder {
            path: folder.to_owned(),
            message: format!("no experiment matches --only {}", only.unwrap_or_default()),
        });
    }
    Ok(plan)
}

/// Reads where `run` stands from its checkpoint.
pub fn state(run: &SuiteRun) -> Result<RunState, SuiteError> {
    let latest = run.dir.join("checkpoints/latest.json");
    if !latest.exists() {
        return Ok(RunState::NotStarted);
    }
    let train_error = |error: RunTrainError| SuiteError::Train {
        run: run.label(),
        error,
    };
    let (update, wall_s, episodes) = if run.experiment.algorithm == Algorithm::Ppo {
        let checkpoint =
            PpoCheckpoint::load(&latest).map_err(|e| train_error(RunTrainError::Train(e)))?;
        (
            checkpoint.ppo.update,
            checkpoint.wall_s,
            checkpoint.episodes,
        )
    } else {
        let checkpoint =
            Checkpoint::load(&latest).map_err(|e| train_error(RunTrainError::Checkpoint(e)))?;
        (checkpoint.es.update, checkpoint.wall_s, checkpoint.episodes)
    };
    if update >= run.experiment.training.updates && run.final_policy().exists() {
        Ok(RunState::Finished { wall_s, episodes })
    } else {
        Ok(RunState::InProgress { update, wall_s })
    }
}

/// The environments of a run's workers.
fn environment_factory(
    experiment: &Experiment,
) -> impl Fn() -> Result<SimEnvironment, EnvironmentError> + '_ {
    move || {
        let ball = experiment.stages[0].ball;
        SimEnvironment::new(
            experiment
                .sim_config(ball)
                .map_err(EnvironmentError::Settings)?,
        )
    }
}

/// What [`run_suite`] reports as it goes.
pub enum Progress<'a> {
    /// A run (index, of) starts or resumes at `update`.
    Started {
        /// Position of the run in the plan (0-based).
        index: usize,
        /// Number of runs in the plan.
        of: usize,
        /// The run.
        run: &'a SuiteRun,
        /// The update the run starts or resumes at (0 for a fresh run).
        update: u64,
    },
    /// An update of the current run finished.
    Update {
        /// The run.
        run: &'a SuiteRun,
        /// The update's metrics.
        metrics: &'a UpdateMetrics,
    },
    /// A run (index, of) finished after `wall_s` seconds of training in total.
    Finished {
        /// Position of the run in the plan (0-based).
        index: usize,
        /// Number of runs in the plan.
        of: usize,
        /// The run.
        run: &'a SuiteRun,
        /// Total training wall time of the run over all its sessions (s).
        wall_s: f64,
    },
}

/// Runs every unfinished run of `plan` to its end, one after another, resuming those with a
/// checkpoint; returns `Interrupted` as soon as `stop` interrupts one (its checkpoint is
/// written), `Finished` when all are done. With `distribution`, the ES runs' rollouts run
/// over every rank (which know run k as the plan's k-th, [`crate::distributed::Context`]);
/// PPO runs need one process.
pub fn run_suite(
    plan: &[SuiteRun],
    threads: usize,
    stop: &AtomicBool,
    distribution: &mut Option<crate::distributed::Distribution>,
    on_progress: &mut dyn FnMut(Progress),
) -> Result<RunEnd, SuiteError> {
    for (index, run) in plan.iter().enumerate() {
        let resume = match state(run)? {
            RunState::Finished { .. } => continue,
            RunState::NotStarted => false,
            RunState::InProgress { .. } => true,
        };
        let train = |e: TrainError| SuiteError::Train {
            run: run.label(),
            error: RunTrainError::Train(e),
        };
        let make = environment_factory(&run.experiment);
        let (end, wall_s) = if run.experiment.algorithm == Algorithm::Ppo {
            if distribution.as_ref().is_some_and(|d| d.ranks() > 1) {
                return Err(SuiteError::Train {
                    run: run.label(),
                    error: RunTrainError::PpoOverRanks,
                });
            }
            let mut trainer =
                PpoTrainer::start(run.experiment.clone(), &run.dir, resume, threads, &make)
                    .map_err(train)?;
            on_progress(Progress::Started {
                index,
                of: plan.len(),
                run,
                update: trainer.state().update,
            });
            let end = trainer
                .run(None, stop, &mut |metrics| {
                    on_progress(Progress::Update { run, metrics })
                })
                .map_err(train)?;
            (end, trainer.progress().wall_s)
        } else {
            let mut trainer =
                Trainer::start(run.experiment.clone(), &run.dir, resume, threads, &make)
                    .map_err(train)?;
            if let Some(d) = distribution.take() {
                trainer.distribute(d, index as u32);
            }
            on_progress(Progress::Started {
                index,
                of: plan.len(),
                run,
                update: trainer.state().update,
            });
            let end = trainer.run(None, stop, &mut |metrics| {
                on_progress(Progress::Update { run, metrics })
            });
            *distribution = trainer.take_distribution();
            let end = end.map_err(train)?;
            (end, trainer.progress().wall_s)
        };
        if end == RunEnd::Interrupted {
            return Ok(RunEnd::Interrupted);
        }
        let latest = run.dir.join("checkpoints/latest.safetensors");
        std::fs::copy(&latest, run.final_policy()).map_err(|error| SuiteError::Io {
            path: run.final_policy(),
            error,
        })?;
        on_progress(Progress::Finished {
            index,
            of: plan.len(),
            run,
            wall_s,
        });
    }
    Ok(RunEnd::Finished)
}

/// One line per run, and the estimated time left: the remaining updates at the mean wall
/// time per update of the runs with any progress (or "unknown" before the first).
pub fn status(plan: &[SuiteRun]) -> Result<String, SuiteError> {
    let mut lines = Vec::new();
    let (mut done_updates, mut done_wall, mut left_updates) = (0u64, 0.0, 0u64);
    let mut finished = 0;
    for run in plan {
        let total = run.experiment.training.updates;
        let line = match state(run)? {
            RunState::NotStarted => {
                left_updates += total;
                "not started".to_string()
            }
            RunState::InProgress { update, wall_s } => {
                done_updates += update;
                done_wall += wall_s;
                left_updates += total.saturating_sub(update);
                format!("in progress: update {update} of {total}, {:.0} s", wall_s)
            }
            RunState::Finished { wall_s, episodes } => {
                finished += 1;
                done_updates += total;
                done_wall += wall_s;
                format!(
                    "finished: {total} updates, {episodes} episodes, {:.0} s",
                    wall_s
                )
            }
        };
        lines.push(format!("{:<40} {line}", run.label()));
    }
    let left = if done_updates > 0 {
        let seconds = left_updates as f64 * done_wall / done_updates as f64;
        format!("about {:.1} h at the rate so far", seconds / 3600.0)
    } else {
        "time left unknown until a run has started".into()
    };
    lines.push(format!(
        "{finished} of {} runs finished; {left_updates} updates left, {left}",
        plan.len()
    ));
    Ok(lines.join("\n"))
}

/// The paper's tables (`paper-values.toml`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PaperTables {
    /// The tables, in page order.
    pub tables: Vec<PaperTable>,
}

/// One table of the paper, with the rows a suite experiment reproduces.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PaperTable {
    /// Short identifier, used in the curve file name `results-table-ID.svg`.
    pub id: String,
    /// The table's heading on the results page.
    pub title: String,
    /// Column names in `values` order (of [`TABLE_COLUMNS`]).
    pub columns: Vec<String>,
    /// Columns shown for Rally only, after the paper's (the paper has no such figure).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub rally_columns: Vec<String>,
    /// The table's rows, in the paper's order.
    pub rows: Vec<PaperRow>,
}

/// One row of a paper table: its label, the experiment that reproduces it and the paper's values.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PaperRow {
    /// The row's label as the paper prints it.
    pub row: String,
    /// The suite experiment (its `name`) that reproduces the row, or [`RANDOM_ROW`].
    pub experiment: String,
    /// For a [`RANDOM_ROW`]: the experiment whose untrained initial policies (one per seed)
    /// the row evaluates.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub initial_of: Option<String>,
    /// The paper's figure for each of the table's `columns`, in the same order (rates in %).
    pub values: Vec<f64>,
}

impl PaperRow {
    /// Where the row's results are kept: the experiment's name, or for a random row
    /// `random:EXPERIMENT` (each table's random row evaluates its own experiment's untrained
    /// policies, on that experiment's throws).
    pub fn result_key(&self) -> String {
        match &self.initial_of {
            Some(name) if self.experiment == RANDOM_ROW => format!("{RANDOM_ROW}:{name}"),
            _ => self.experiment.clone(),
        }
    }
}

impl PaperTables {
    /// Reads `path` and checks that every column is one of [`TABLE_COLUMNS`] and every row has
    /// one value per column.
    pub fn load(path: &Path) -> Result<PaperTables, SuiteError> {
        let text = std::fs::read_to_string(path).map_err(|error| SuiteError::Io {
            path: path.to_owned(),
            error,
        })?;
        let tables: PaperTables = toml::from_str(&text).map_err(|e| SuiteError::Folder {
            path: path.to_owned(),
            message: e.message().trim().replace('\n', " "),
        })?;
        for table in &tables.tables {
            if let Some(column) = table
                .columns
                .iter()
                .chain(&table.rally_columns)
                .find(|c| !TABLE_COLUMNS.contains(&c.as_str()))
            {
                return Err(SuiteError::Folder {
                    path: path.to_owned(),
                    message: format!(
                        "table {}: unknown column \"{column}\" (known: {})",
                        table.id,
                        TABLE_COLUMNS.join(", ")
                    ),
                });
            }
            for row in &table.rows {
                if row.values.len() != table.columns.len() {
                    return Err(SuiteError::Folder {
                        path: path.to_owned(),
                        message: format!(
                            "table {} row \"{}\": {} values for {} columns",
                            table.id,
                            row.row,
                            row.values.len(),
                            table.columns.len()
                        ),
                    });
                }
            }
        }
        Ok(tables)
    }
}

/// A finished run's evaluation (clean and disturbed), cached in the run directory.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunResult {
    /// The run's label, `NAME/seed-K`.
    pub label: String,
    /// Content hash of the evaluated policy; a cached result is reused only when it matches.
    pub policy_hash: String,
    /// Training episodes the run took.
    pub episodes_trained: u64,
    /// Training wall time (s).
    pub wall_s: f64,
    /// Evaluation throws, clean and disturbed each.
    pub eval_episodes: usize,
    /// Seed of the evaluation throws ([`EVAL_SEED`]).
    pub eval_seed: u64,
    /// S: success rate on clean throws, fraction in [0, 1].
    pub success: f64,
    /// H: hit rate on clean throws, fraction in [0, 1].
    pub hit: f64,
    /// Success rate by the rules (`EvalReport::legal_success`), fraction in [0, 1].
    pub legal_success: f64,
    /// J, in the paper's reading ([`EvalReport`]).
    pub jerk: f64,
    /// A, in the paper's reading ([`EvalReport`]).
    pub accel: f64,
    /// V, in the paper's reading ([`EvalReport`]).
    pub vel: f64,
    /// JR: sum over joints of the position range (m plus rad).
    pub joint_range: f64,
    /// Success rate under the paper's disturbances, fraction in [0, 1].
    pub disturbed_success: f64,
    /// Hit rate under the paper's disturbances, fraction in [0, 1].
    pub disturbed_hit: f64,
    /// Rates by side and the bimodality fractions (`EvalReport`); absent from evaluations
    /// cached before they were recorded.
    #[serde(default)]
    pub success_forehand: Option<f64>,
    /// Hit rate of forehand-side throws, fraction; `None` when none went there or not recorded.
    #[serde(default)]
    pub hit_forehand: Option<f64>,
    /// Success rate of backhand-side throws, fraction; `None` when none went there or not recorded.
    #[serde(default)]
    pub success_backhand: Option<f64>,
    /// Hit rate of backhand-side throws, fraction; `None` when none went there or not recorded.
    #[serde(default)]
    pub hit_backhand: Option<f64>,
    /// Of the returned forehand-side throws, the fraction returned with a forehand stroke.
    #[serde(default)]
    pub forehand_strokes_forehand_side: Option<f64>,
    /// Of the returned backhand-side throws, the fraction returned with a backhand stroke.
    #[serde(default)]
    pub backhand_strokes_backhand_side: Option<f64>,
}

/// The paper's columns a results table can show, and Rally's figure for each (rates in %):
/// S, H, J, A, V, JR, the side rates S-F, H-F, S-B, H-B, and Rally's bimodality columns
/// F-F and B-B (the per cent of a side's returns played with that side's stroke).
pub const TABLE_COLUMNS: [&str; 12] = [
    "S", "H", "J", "A", "V", "JR", "S-F", "H-F", "S-B", "H-B", "F-F", "B-B",
];

impl RunResult {
    /// The figure of `column` (one of [`TABLE_COLUMNS`]); `None` when the run has none.
    pub fn column(&self, column: &str) -> Option<f64> {
        let percent = |rate: Option<f64>| rate.map(|r| 100.0 * r);
        match column {
            "S" => Some(100.0 * self.success),
            "H" => Some(100.0 * self.hit),
            "J" => Some(self.jerk),
            "A" => Some(self.accel),
            "V" => Some(self.vel),
            "JR" => Some(self.joint_range),
            "S-F" => percent(self.success_forehand),
            "H-F" => percent(self.hit_forehand),
            "S-B" => percent(self.success_backhand),
            "H-B" => percent(self.hit_backhand),
            "F-F" => percent(self.forehand_strokes_forehand_side),
            "B-B" => percent(self.backhand_strokes_backhand_side),
            _ => None,
        }
    }
}

fn evaluate_policy(
    experiment: &Experiment,
    policy: &PolicyParams,
    disturbed: bool,
    threads: usize,
    episodes: usize,
) -> Result<EvalReport, RunEvalError> {
    let last = experiment.stages.len() - 1;
    let ball = experiment
        .suite
        .as_ref()
        .and_then(|s| s.eval_ball)
        .unwrap_or(experiment.stages[last].ball);
    let mut config: SimConfig = experiment
        .sim_config(ball)
        .map_err(RunEvalError::Simulator)?;
    if disturbed {
        config.disturbances = Disturbances::paper();
    }
    let workers = (0..threads.max(1))
        .map(|_| {
            Ok(Worker::paired(
                SimEnvironment::new(config.clone())?,
                SimEnvironment::new(config.clone())?,
                policy,
            ))
        })
        .collect::<Result<Vec<_>, EnvironmentError>>()
        .map_err(RunEvalError::Environment)?;
    let mut pool = WorkerPool::new(workers);
    evaluate(&mut pool, policy, episodes, EVAL_SEED).map_err(RunEvalError::Environment)
}

fn result_of(
    label: String,
    policy: &PolicyParams,
    clean: &EvalReport,
    disturbed: &EvalReport,
    episodes_trained: u64,
    wall_s: f64,
) -> RunResult {
    RunResult {
        label,
        policy_hash: policy.content_hash().to_string(),
        episodes_trained,
        wall_s,
        eval_episodes: clean.episodes,
        eval_seed: EVAL_SEED,
        success: clean.success,
        hit: clean.hit,
        legal_success: clean.legal_success,
        jerk: clean.jerk,
        accel: clean.accel,
        vel: clean.vel,
        joint_range: clean.joint_range,
        disturbed_success: disturbed.success,
        disturbed_hit: disturbed.hit,
        success_forehand: clean.success_forehand,
        hit_forehand: clean.hit_forehand,
        success_backhand: clean.success_backhand,
        hit_backhand: clean.hit_backhand,
        forehand_strokes_forehand_side: clean.forehand_strokes_forehand_side,
        backhand_strokes_backhand_side: clean.backhand_strokes_backhand_side,
    }
}

/// The evaluation of a finished run: read from `RUN/eval.json` when it was made of the
/// same final policy with the same episodes, else computed and written there.
pub fn run_result(
    run: &SuiteRun,
    threads: usize,
    episodes: usize,
) -> Result<Option<RunResult>, SuiteError> {
    let RunState::Finished {
        wall_s,
        episodes: trained,
    } = state(run)?
    else {
        return Ok(None);
    };
    let eval_error = |error: RunEvalError| SuiteError::Eval {
        run: run.label(),
        error,
    };
    let policy =
        rally_policy::load(run.final_policy()).map_err(|e| eval_error(RunEvalError::Policy(e)))?;
    let cache = run.dir.join("eval.json");
    if let Ok(text) = std::fs::read_to_string(&cache)
        && let Ok(cached) = serde_json::from_str::<RunResult>(&text)
        && cached.policy_hash == policy.content_hash().to_string()
        && cached.eval_episodes == episodes
        && cached.eval_seed == EVAL_SEED
    {
        return Ok(Some(cached));
    }
    let clean =
        evaluate_policy(&run.experiment, &policy, false, threads, episodes).map_err(eval_error)?;
    let disturbed =
        evaluate_policy(&run.experiment, &policy, true, threads, episodes).map_err(eval_error)?;
    let result = result_of(run.label(), &policy, &clean, &disturbed, trained, wall_s);
    let text = serde_json::to_string_pretty(&result).expect("serializes");
    std::fs::write(&cache, text).map_err(|error| SuiteError::Io { path: cache, error })?;
    Ok(Some(result))
}

/// The untrained (initial) policies of `experiment` at `seeds` seeds, evaluated.
pub fn random_results(
    experiment: &Experiment,
    seeds: usize,
    threads: usize,
    episodes: usize,
) -> Result<Vec<RunResult>, SuiteError> {
    (0..seeds)
        .map(|k| {
            let mut seeded = experiment.clone();
            seeded.seed = experiment.seed.wrapping_add(k as u64);
            let label = format!("{RANDOM_ROW}/seed-{k}");
            let eval_error = |error: RunEvalError| SuiteError::Eval {
                run: label.clone(),
                error,
            };
            let policy =
                initial_params(&seeded).map_err(|e| eval_error(RunEvalError::Initial(e)))?;
            let clean =
                evaluate_policy(&seeded, &policy, false, threads, episodes).map_err(eval_error)?;
            let disturbed =
                evaluate_policy(&seeded, &policy, true, threads, episodes).map_err(eval_error)?;
            Ok(result_of(
                label.clone(),
                &policy,
                &clean,
                &disturbed,
                0,
                0.0,
            ))
        })
        .collect()
}

/// Mean and range of one figure over a row's seeds.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Spread {
    /// Mean over the seeds.
    pub mean: f64,
    /// Smallest value.
    pub min: f64,
    /// Largest value.
    pub max: f64,
}

impl Spread {
    /// The spread of `values`; `None` when there are none.
    pub fn of(values: &[f64]) -> Option<Spread> {
        if values.is_empty() {
            return None;
        }
        let mean = values.iter().sum::<f64>() / values.len() as f64;
        let min = values.iter().copied().fold(f64::INFINITY, f64::min);
        let max = values.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        Some(Spread { mean, min, max })
    }

    fn text(&self, seeds: usize, decimals: usize) -> String {
        if seeds > 1 {
            format!(
                "{:.*} ({:.*}-{:.*})",
                decimals, self.mean, decimals, self.min, decimals, self.max
            )
        } else {
            format!("{:.*}", decimals, self.mean)
        }
    }
}

/// One table row of the results: the paper's values and Rally's over the finished seeds.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ResultRow {
    /// The row's label as the paper prints it.
    pub row: String,
    /// The suite experiment of the row, or [`RANDOM_ROW`].
    pub experiment: String,
    /// The paper's values, in the table's column order.
    pub paper: Vec<f64>,
    /// Each of the table's columns over the seeds (rates in %); `None` where no finished
    /// seed has the figure.
    pub rally: Vec<Option<Spread>>,
    /// Legal success rate (%).
    pub legal_success: Option<Spread>,
    /// Success rate under the paper's disturbances (%).
    pub disturbed_success: Option<Spread>,
    /// Training episodes (millions).
    pub episodes: Option<Spread>,
    /// Training wall time (h).
    pub wall_h: Option<Spread>,
    /// Seeds of the row with a finished result.
    pub seeds_finished: usize,
    /// Seeds the suite plans for the row.
    pub seeds_planned: usize,
}

/// One table of the results page: a paper table with Rally's figures beside each row.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ResultTable {
    /// The paper table's identifier ([`PaperTable::id`]).
    pub id: String,
    /// The table's heading.
    pub title: String,
    /// The paper's columns, then the Rally-only ones ([`PaperTable::rally_columns`]).
    pub columns: Vec<String>,
    /// The rows, in the paper's order.
    pub rows: Vec<ResultRow>,
}

/// Sets `results` (by experiment name) beside the paper's tables.
pub fn result_tables(
    paper: &PaperTables,
    results: &std::collections::BTreeMap<String, Vec<RunResult>>,
    planned: &std::collections::BTreeMap<String, usize>,
) -> Vec<ResultTable> {
    paper
        .tables
        .iter()
        .map(|table| ResultTable {
            id: table.id.clone(),
            title: table.title.clone(),
            columns: table
                .columns
                .iter()
                .chain(&table.rally_columns)
                .cloned()
                .collect(),
            rows: table
                .rows
                .iter()
                .map(|row| {
                    let key = row.result_key();
                    let runs = results.get(&key).map_or(&[][..], |r| &r[..]);
                    let column = |f: fn(&RunResult) -> f64| {
                        Spread::of(&runs.iter().map(f).collect::<Vec<_>>())
                    };
                    let named = |name: &str| {
                        Spread::of(
                            &runs
                                .iter()
                                .filter_map(|r| r.column(name))
                                .collect::<Vec<_>>(),
                        )
                    };
                    ResultRow {
                        row: row.row.clone(),
                        experiment: row.experiment.clone(),
                        paper: row.values.clone(),
                        rally: table
                            .columns
                            .iter()
                            .chain(&table.rally_columns)
                            .map(|c| named(c))
                            .collect(),
                        legal_success: column(|r| 100.0 * r.legal_success),
                        disturbed_success: column(|r| 100.0 * r.disturbed_success),
                        episodes: column(|r| r.episodes_trained as f64 / 1e6),
                        wall_h: column(|r| r.wall_s / 3600.0),
                        seeds_finished: runs.len(),
                        seeds_planned: planned.get(&key).copied().unwrap_or(0),
                    }
                })
                .collect(),
        })
        .collect()
}

/// The results page in Markdown: per table, the paper's value beside Rally's for each
/// column (Rally's as mean (min-max) over the finished seeds), then legal S, disturbed S,
/// episodes and wall time; rows with no finished run say so.
pub fn markdown(
    tables: &[ResultTable],
    protocol: &str,
    episodes: usize,
    curves: &std::collections::BTreeMap<String, String>,
) -> String {
    let mut out = format!(
        "# Results: the paper's tables, reproduced on Rally\n\n\
         Generated by `trainer suite table experiments/paper` from the finished runs of the \
         suite (every figure measured; edit the suite, not this page). Each Rally cell is \
         the mean over the row's finished seeds, with their range in brackets; every run \
         is evaluated on {episodes} throws whose seeds training never used (evaluation seed \
         {EVAL_SEED}), clean and under the paper's disturbances (`trainer eval --disturbed`).\n\n"
    );
    out += protocol;
    out += "\n";
    for table in tables {
        out += &format!("\n## {}\n\n| row |", table.title);
        for column in &table.columns {
            out += &format!(" {column} paper | {column} Rally |");
        }
        out += " legal S | disturbed S | episodes (M) | wall (h) | seeds |\n|---|";
        for _ in &table.columns {
            out += "---|---|";
        }
        out += "---|---|---|---|---|\n";
        for row in &table.rows {
            out += &format!("| {} |", row.row);
            for (index, column) in table.columns.iter().enumerate() {
                let is_rate = !matches!(column.as_str(), "J" | "A" | "V" | "JR");
                let decimals = if is_rate { 1 } else { 2 };
                let paper = row
                    .paper
                    .get(index)
                    .map_or_else(|| "-".into(), f64::to_string);
                let rally = match row.rally.get(index).copied().flatten() {
                    Some(spread) => spread.text(row.seeds_finished, decimals),
                    None if row.seeds_finished == 0 => "not run yet".into(),
                    None => "-".into(),
                };
                out += &format!(" {paper} | {rally} |");
            }
            let cell = |spread: &Option<Spread>, decimals: usize| {
                spread.map_or_else(|| "-".into(), |s| s.text(row.seeds_finished, decimals))
            };
            out += &format!(
                " {} | {} | {} | {} | {} of {} |\n",
                cell(&row.legal_success, 1),
                cell(&row.disturbed_success, 1),
                cell(&row.episodes, 1),
                cell(&row.wall_h, 2),
                row.seeds_finished,
                row.seeds_planned
            );
        }
        if let Some(svg) = curves.get(&table.id) {
            out += &format!("\n![training curves, {}]({svg})\n", table.title);
        }
    }
    out
}

/// One curve per table row: its name and (episodes in millions, mean check success %).
pub type Curves = Vec<(String, Vec<(f64, f64)>)>;

/// The check success over training of every run of the experiments a table names, for its
/// curves.
pub fn table_curves(table: &PaperTable, plan: &[SuiteRun]) -> Result<Curves, SuiteError> {
    let mut curves = Vec::new();
    for row in &table.rows {
        let mut by_update: std::collections::BTreeMap<u64, (f64, f64, usize)> = Default::default();
        for run in plan.iter().filter(|r| r.experiment.name == row.experiment) {
            let path = run.dir.join("metrics.jsonl");
            if !path.exists() {
                continue;
            }
            let metrics = read_metrics(&path).map_err(|e| SuiteError::Eval {
                run: run.label(),
                error: RunEvalError::Metrics(e),
            })?;
            for m in metrics {
                if let Some(check) = m.check_success {
                    let entry = by_update.entry(m.update).or_default();
                    entry.0 += m.episodes as f64 / 1e6;
                    entry.1 += 100.0 * check;
                    entry.2 += 1;
                }
            }
        }
        if !by_update.is_empty() {
            let points = by_update
                .values()
                .map(|&(episodes, check, n)| (episodes / n as f64, check / n as f64))
                .collect();
            curves.push((row.row.clone(), points));
        }
    }
    Ok(curves)
}

/// Every finished run's result (by experiment name, in seed order), the random rows'
/// untrained policies, and how many seeds each experiment plans.
#[allow(clippy::type_complexity)]
pub fn collect_results(
    plan: &[SuiteRun],
    paper: &PaperTables,
    threads: usize,
    episodes: usize,
) -> Result<
    (
        std::collections::BTreeMap<String, Vec<RunResult>>,
        std::collections::BTreeMap<String, usize>,
    ),
    SuiteError,
> {
    let mut results: std::collections::BTreeMap<String, Vec<RunResult>> = Default::default();
    let mut planned: std::collections::BTreeMap<String, usize> = Default::default();
    for run in plan {
        *planned.entry(run.experiment.name.clone()).or_default() += 1;
        if let Some(result) = run_result(run, threads, episodes)? {
            results
                .entry(run.experiment.name.clone())
                .or_default()
                .push(result);
        }
    }
    for row in paper.tables.iter().flat_map(|t| &t.rows) {
        let key = row.result_key();
        if row.experiment != RANDOM_ROW || results.contains_key(&key) {
            continue;
        }
        let Some(name) = &row.initial_of else {
            continue;
        };
        let Some(first) = plan.iter().find(|r| &r.experiment.name == name) else {
            continue;
        };
        let seeds = planned.get(name).copied().unwrap_or(1);
        let mut base = first.experiment.clone();
        base.seed = first.experiment.seed.wrapping_sub(first.seed_index as u64);
        planned.insert(key.clone(), seeds);
        results.insert(key, random_results(&base, seeds, threads, episodes)?);
    }
    Ok((results, planned))
}

/// The protocol paragraph of the results page.
pub const PROTOCOL: &str = "**Protocol** (experiments/paper/README.md): the paper's budget \
of 15,000 updates of 1,500 episodes (125 antithetic pairs x 6 repeats; 22.5M episodes, the \
paper's 22.7M), every direction kept, standardized returns, state normalization, plain \
gradient ascent at one step size and one sigma for every row, the paper's reward sets \
(sparse = ST; shaped = ST, IC, BBR, PH, V, A, J, JA) at one set of weights and thresholds, \
no replay and no snapshot picking: the final policy is the result. The robot is Rally's \
physically honest one (acceleration-limited servos, ball-arm contact); J, A, V and JR are \
in the reading calibrated on the paper's random rows (docs/TRAINER.md).\n";

/// Writes the results page (`output`, Markdown) and one SVG of training curves per table
/// (`table-ID.svg` next to it, linked from the page); returns the tables.
pub fn write_results_page(
    plan: &[SuiteRun],
    paper: &PaperTables,
    threads: usize,
    episodes: usize,
    output: &Path,
) -> Result<Vec<ResultTable>, SuiteError> {
    let (results, planned) = collect_results(plan, paper, threads, episodes)?;
    let tables = result_tables(paper, &results, &planned);
    let folder = output.parent().unwrap_or(Path::new("."));
    let mut svgs = std::collections::BTreeMap::new();
    for table in &paper.tables {
        let curves = table_curves(table, plan)?;
        if curves.is_empty() {
            continue;
        }
        let name = format!("results-table-{}.svg", table.id);
        crate::plot::plot_table_curves(&table.title, &curves, &folder.join(&name)).map_err(
            |e| SuiteError::Folder {
                path: folder.join(&name),
                message: e.to_string(),
            },
        )?;
        svgs.insert(table.id.clone(), name);
    }
    let page = markdown(&tables, PROTOCOL, episodes, &svgs);
    std::fs::write(output, page).map_err(|error| SuiteError::Io {
        path: output.to_owned(),
        error,
    })?;
    Ok(tables)
}
