//! `trainer`: train ES policies, evaluate them, plot runs, measure rollout speed.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use rally_policy::PolicyParams;
use rally_sim::{BallDistribution, SimConfig};
use rally_trainer::config::{Algorithm, Experiment, MAX_THREADS, MAX_UPDATES};
use rally_trainer::metrics_log::{UpdateMetrics, read_metrics};
use rally_trainer::ppo::PpoTrainer;
use rally_trainer::rollout::{EnvironmentError, Worker, WorkerPool};
use rally_trainer::sim_env::SimEnvironment;
use rally_trainer::train::{RunEnd, Trainer, initial_params};
use rally_trainer::{bench, eval, plot};

#[cfg(feature = "mpi")]
mod mpi_link;
mod ranks;

use rally_trainer::distributed::{Context, Distribution, digest};
#[cfg(feature = "mpi")]
use rally_trainer::distributed::{JobKind, ResolveError, Setting};
#[cfg(feature = "mpi")]
use ranks::Part;

#[derive(Parser)]
#[command(name = "trainer", about = "Rally's ES trainer", version)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Train (or with --resume continue) the run described by an experiment file.
    Train {
        #[arg(long)]
        config: PathBuf,
        #[arg(long)]
        out: PathBuf,
        #[arg(long)]
        resume: bool,
        /// Worker threads (default: the experiment's, 0 = one per core).
        #[arg(long)]
        threads: Option<usize>,
        /// Stop after this many more updates (default: run to the experiment's total).
        #[arg(long)]
        updates: Option<u64>,
    },
    /// Evaluate a policy blob on fresh throws (seeds disjoint from any training seed).
    Eval {
        #[arg(long)]
        params: PathBuf,
        /// forehand | full | range:A,B
        #[arg(long, default_value = "forehand")]
        dist: BallDistribution,
        #[arg(long, default_value_t = 2500)]
        episodes: usize,
        #[arg(long)]
        seed: u64,
        /// Print JSON instead of the table.
        #[arg(long)]
        json: bool,
        /// Also print S and H by throw parameter (landing x, landing y, vy) bins.
        #[arg(long)]
        breakdown: bool,
        /// Take the simulator settings (disturbances, motor model) from this experiment file.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Evaluate under the paper's randomness injection (ball noise, observation and
        /// action delays; magnitudes in docs/SIMULATOR.md), replacing any disturbances.
        #[arg(long)]
        disturbed: bool,
        /// Evaluate with this action-filter cutoff (Hz) instead of the blob's; 0 = no filter.
        #[arg(long)]
        action_filter_hz: Option<f64>,
        #[arg(long, default_value_t = 0)]
        threads: usize,
    },
    /// Export whole evaluation episodes as CSV, one row per control step (the episodes
    /// `trainer eval` runs for the same --seed).
    Rollout {
        #[arg(long)]
        params: PathBuf,
        /// forehand | full | range:A,B
        #[arg(long, default_value = "forehand")]
        dist: BallDistribution,
        #[arg(long)]
        episodes: usize,
        #[arg(long)]
        seed: u64,
        /// The CSV, one row per control step.
        #[arg(long, required_unless_present = "view_html")]
        output: Option<PathBuf>,
        /// Also (or only) write the episodes as one HTML page that replays them in 3-D
        /// (the page of `rally view`; at most 1,000 episodes).
        #[arg(long)]
        view_html: Option<PathBuf>,
        /// Take the simulator settings from this experiment file.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Under the paper's randomness injection, as `trainer eval --disturbed`.
        #[arg(long)]
        disturbed: bool,
    },
    /// Run, follow and tabulate a suite of experiments (e.g. experiments/paper).
    Suite {
        #[command(subcommand)]
        command: SuiteCommand,
    },
    /// Draw a run's training curves (SVG).
    Plot {
        run: PathBuf,
        /// Default: RUN/curves.svg.
        #[arg(long)]
        output: Option<PathBuf>,
    },
    /// Rollout throughput with a fixed policy; prints JSON.
    Bench {
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
        #[arg(long, default_value_t = 0)]
        threads: usize,
        /// Policy to roll out (default: the ES architecture's seeded initialization).
        #[arg(long)]
        params: Option<PathBuf>,
        #[arg(long, default_value = "forehand")]
        dist: BallDistribution,
        /// Also run the first releases' robot (kinematic, no ball-arm contact),
        /// alternating with today's three times, and print both medians and their ratio.
        #[arg(long)]
        compare_first_release: bool,
    },
    /// Send a policy blob to a running policy process and report whether it was accepted.
    Publish {
        #[arg(long)]
        params: PathBuf,
        /// Instance of the running policy process (`--instance` of `rally` or of
        /// `policy-process serve`).
        #[arg(long)]
        instance: shm_schemas::frames::InstanceName,
        /// How long to wait for the policy process and its answer.
        #[arg(long, default_value_t = 10.0)]
        timeout_s: f64,
    },
}

#[derive(clap::Args)]
struct SuiteSelection {
    /// The folder of experiment files (and paper-values.toml).
    folder: PathBuf,
    /// Seeds per experiment (default: each file's [suite] seeds, else 1).
    #[arg(long)]
    seeds: Option<usize>,
    /// Only experiments whose name matches (`*` matches anything).
    #[arg(long)]
    only: Option<String>,
    /// Where the runs live (default: FOLDER/runs).
    #[arg(long)]
    runs: Option<PathBuf>,
}

impl SuiteSelection {
    fn plan(&self) -> Result<Vec<rally_trainer::suite::SuiteRun>, Failure> {
        if let Some(seeds) = self.seeds
            && !(1..=100).contains(&seeds)
        {
            return Err(bad_input(format!(
                "--seeds must be in 1..=100, got {seeds}"
            )));
        }
        let runs = self
            .runs
            .clone()
            .unwrap_or_else(|| self.folder.join("runs"));
        rally_trainer::suite::plan(&self.folder, &runs, self.seeds, self.only.as_deref())
            .map_err(bad_input)
    }
}

#[derive(Subcommand)]
enum SuiteCommand {
    /// Run every unfinished run to its end, resuming those with a checkpoint.
    Run {
        #[command(flatten)]
        selection: SuiteSelection,
        #[arg(long, default_value_t = 0)]
        threads: usize,
    },
    /// What is done, what is left, and the estimated time left.
    Status {
        #[command(flatten)]
        selection: SuiteSelection,
    },
    /// Evaluate every finished run and write the results page beside the paper's tables.
    Table {
        #[command(flatten)]
        selection: SuiteSelection,
        #[arg(long, value_enum, default_value_t = TableFormat::Md)]
        format: TableFormat,
        /// The page (Markdown; with --format json the JSON goes to stdout as well).
        #[arg(long, default_value = "docs/RESULTS.md")]
        output: PathBuf,
        #[arg(long, default_value_t = rally_trainer::suite::EVAL_EPISODES)]
        episodes: usize,
        #[arg(long, default_value_t = 0)]
        threads: usize,
    },
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum TableFormat {
    Md,
    Json,
}

fn suite(command: SuiteCommand) -> Result<String, Failure> {
    use rally_trainer::suite::{self, Progress};
    match command {
        SuiteCommand::Run { selection, threads } => {
            let threads = thread_count(threads)?;
            let loaded = selection.plan();
            let part = ranks::join(
                loaded
                    .as_ref()
                    .map(|plan| {
                        let mut text = String::from("suite\n");
                        for run in plan {
                            text += &format!("{}\n{}\n", run.label(), run.experiment.to_toml());
                        }
                        digest(&text)
                    })
                    .map_err(Failure::clone),
                "the suite (its experiment files, --seeds, --only)",
            )?;
            let plan = loaded?;
            #[cfg(feature = "mpi")]
            if let Part::Follow(mpi) = part {
                return ranks::follow(mpi, threads, &mut |context| match *context {
                    Context::Stage { run, stage } => match plan.get(run as usize) {
                        Some(r) => Ok(Setting::of_stage(&r.experiment, stage as usize)?),
                        None => Err(ResolveError::NoSuchRun {
                            run,
                            runs: plan.len(),
                        }),
                    },
                    Context::Eval { .. } => Err(ResolveError::UnexpectedOrder {
                        context: *context,
                        job: JobKind::Suite,
                    }),
                });
            }
            let mut distribution = part.distribution();
            let stop = stop_on_ctrl_c();
            let mut last_line = std::time::Instant::now();
            let end = suite::run_suite(&plan, threads, stop, &mut distribution, &mut |progress| {
                match progress {
                    Progress::Started {
                        index,
                        of,
                        run,
                        update,
                    } => println!(
                        "suite: run {} of {of}: {} from update {update} of {}",
                        index + 1,
                        run.label(),
                        run.experiment.training.updates
                    ),
                    Progress::Update { run, metrics } => {
                        if last_line.elapsed().as_secs_f64() >= 10.0 {
                            last_line = std::time::Instant::now();
                            let check = metrics
                                .check_success
                                .map(|s| format!(", check success {:.1}%", 100.0 * s))
                                .unwrap_or_default();
                            println!(
                                "  {}: update {} of {}, {:.0} ep/s, success {:.1}%, hit {:.1}%{check}",
                                run.label(),
                                metrics.update,
                                run.experiment.training.updates,
                                metrics.episodes_per_s,
                                100.0 * metrics.success,
                                100.0 * metrics.hit
                            );
                        }
                    }
                    Progress::Finished {
                        index,
                        of,
                        run,
                        wall_s,
                    } => println!(
                        "suite: run {} of {of}: {} finished ({:.0} s in all)",
                        index + 1,
                        run.label(),
                        wall_s
                    ),
                }
            });
            if let Some(mut d) = distribution {
                d.stop().map_err(failed)?;
            }
            let end = end.map_err(failed)?;
            let status = suite::status(&plan).map_err(failed)?;
            Ok(match end {
                RunEnd::Finished => format!(
                    "{status}
suite finished"
                ),
                RunEnd::Interrupted => format!(
                    "{status}
suite interrupted, checkpoint written"
                ),
            })
        }
        SuiteCommand::Status { selection } => suite::status(&selection.plan()?).map_err(failed),
        SuiteCommand::Table {
            selection,
            format,
            output,
            episodes,
            threads,
        } => {
            check_episodes(episodes)?;
            let threads = thread_count(threads)?;
            let plan = selection.plan()?;
            let paper = suite::PaperTables::load(&selection.folder.join(suite::PAPER_VALUES))
                .map_err(bad_input)?;
            if let Some(parent) = output.parent()
                && !parent.as_os_str().is_empty()
                && !parent.is_dir()
            {
                return Err(bad_input(format!(
                    "--output {}: no such directory",
                    output.display()
                )));
            }
            let tables = suite::write_results_page(&plan, &paper, threads, episodes, &output)
                .map_err(failed)?;
            Ok(match format {
                TableFormat::Md => format!("wrote {}", output.display()),
                TableFormat::Json => serde_json::to_string(&tables).expect("serializes"),
            })
        }
    }
}

/// A failure and its exit code: 2 for bad input, 1 for failures while working. An empty
/// message prints nothing (a rank of an MPI job whose rank 0 says why).
#[derive(Clone)]
struct Failure {
    code: u8,
    message: String,
}

fn bad_input(message: impl std::fmt::Display) -> Failure {
    Failure {
        code: 2,
        message: message.to_string(),
    }
}

fn failed(message: impl std::fmt::Display) -> Failure {
    Failure {
        code: 1,
        message: message.to_string(),
    }
}

/// The worker threads of `--threads` (0 = one per core), refused above
/// [`MAX_THREADS`]: each thread is a stack and two simulators, and a few thousand of them
/// exhaust the process's memory maps before the first rollout.
fn thread_count(requested: usize) -> Result<usize, Failure> {
    if requested > MAX_THREADS {
        return Err(bad_input(format!(
            "--threads must be at most {MAX_THREADS} (0 = one per core), got {requested}"
        )));
    }
    Ok(if requested > 0 {
        requested
    } else {
        std::thread::available_parallelism().map_or(1, |n| n.get())
    })
}

fn sim_pool(
    config: SimConfig,
    params: &PolicyParams,
    threads: usize,
) -> Result<WorkerPool<SimEnvironment>, EnvironmentError> {
    let workers = (0..threads)
        .map(|_| {
            let first = SimEnvironment::new(config.clone())?;
            let second = SimEnvironment::new(config.clone())?;
            Ok(Worker::paired(first, second, params))
        })
        .collect::<Result<Vec<_>, EnvironmentError>>()?;
    Ok(WorkerPool::new(workers))
}

/// Ctrl-C (SIGINT) stops a run after its current update, which then writes a checkpoint;
/// a second one kills. SIGTERM keeps its default: under mpirun it is how the launcher ends
/// every rank at once (docs/TRAINER.md, "Beyond one machine").
fn stop_on_ctrl_c() -> &'static std::sync::atomic::AtomicBool {
    rally_cli::stop::install(&[libc::SIGINT], rally_cli::stop::SecondSignal::Kills)
}

/// The progress of `trainer train`: a bar with the recent updates' means on a terminal,
/// else a plain line every `check_every` updates.
struct ProgressLine {
    bar: ProgressBar,
    check_every: u64,
    recent: Recent,
}

impl ProgressLine {
    fn new(total: u64, position: u64, check_every: u64) -> Self {
        let bar = ProgressBar::new(total);
        bar.set_style(
            ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} updates {msg}")
                .expect("static template")
                .progress_chars("=> "),
        );
        bar.set_position(position);
        Self {
            bar,
            check_every,
            recent: Recent {
                window: Default::default(),
            },
        }
    }

    fn show(&mut self, m: &UpdateMetrics) {
        let line = self.recent.push(m);
        if self.bar.is_hidden() {
            if m.update.is_multiple_of(self.check_every) {
                println!("update {}: {line}", m.update);
            }
        } else {
            self.bar.set_position(m.update);
            self.bar.set_message(line);
        }
    }

    fn finish(&self) {
        self.bar.finish();
    }
}

/// How a training run ended, and its best check, for the final line.
fn run_end_words(
    end: RunEnd,
    best: Option<&rally_trainer::checkpoint::BestPolicy>,
) -> (&'static str, String) {
    let how = match end {
        RunEnd::Finished => "finished",
        RunEnd::Interrupted => "interrupted, checkpoint written",
    };
    let best = best
        .map(|b| {
            format!(
                ", best check success {:.1}% at update {} ({})",
                100.0 * b.check_success,
                b.update,
                b.hash
            )
        })
        .unwrap_or_default();
    (how, best)
}

/// Means of the last few updates, for the progress line.
struct Recent {
    window: std::collections::VecDeque<UpdateMetrics>,
}

impl Recent {
    fn push(&mut self, m: &UpdateMetrics) -> String {
        if self.window.len() == 10 {
            self.window.pop_front();
        }
        self.window.push_back(m.clone());
        let n = self.window.len() as f64;
        let mean = |f: fn(&UpdateMetrics) -> f64| self.window.iter().map(f).sum::<f64>() / n;
        // Rates over the window's wall time, so checks, checkpoints and a stage's own
        // episodes-per-update all count (a single update's rollout rate would not).
        let first = &self.window[0];
        let span_s = m.wall_s - first.wall_s;
        let (updates_per_s, episodes_per_s) = if self.window.len() > 1 && span_s > 0.0 {
            (
                (m.update - first.update) as f64 / span_s,
                (m.episodes - first.episodes) as f64 / span_s,
            )
        } else {
            (0.0, m.episodes_per_s)
        };
        let check = m
            .check_success
            .map(|s| format!(", check success {:.1}%", 100.0 * s))
            .unwrap_or_default();
        format!(
            "{updates_per_s:.2} upd/s, {episodes_per_s:.0} ep/s, success {:.1}%, hit {:.1}%, return {:.3}{check}",
            100.0 * mean(|m| m.success),
            100.0 * mean(|m| m.hit),
            mean(|m| m.mean_return),
        )
    }
}

fn train(
    config: &Path,
    out: &Path,
    resume: bool,
    threads: Option<usize>,
    updates: Option<u64>,
) -> Result<String, Failure> {
    if let Some(threads) = threads {
        thread_count(threads)?;
    }
    if let Some(n) = updates
        && n > MAX_UPDATES
    {
        return Err(bad_input(format!(
            "--updates must be at most {MAX_UPDATES}, got {n}"
        )));
    }
    let loaded = Experiment::load(config).map_err(bad_input);
    let part = ranks::join(
        loaded
            .as_ref()
            .map(|e| digest(&format!("train\n{}", e.to_toml())))
            .map_err(Failure::clone),
        "the experiment",
    )?;
    let experiment = loaded?;
    // The experiment's own `training.threads` was bounded when it was validated.
    let threads = thread_count(threads.unwrap_or(experiment.training.threads))?;
    #[cfg(feature = "mpi")]
    if let Part::Follow(mpi) = part {
        return ranks::follow(mpi, threads, &mut |context| match *context {
            Context::Stage { stage, .. } => Ok(Setting::of_stage(&experiment, stage as usize)?),
            Context::Eval { .. } => Err(ResolveError::UnexpectedOrder {
                context: *context,
                job: JobKind::Training,
            }),
        });
    }
    let mut distribution = part.distribution();
    let result = train_lead(experiment, out, resume, threads, updates, &mut distribution);
    if let Some(mut d) = distribution {
        d.stop().map_err(failed)?;
    }
    result
}

/// `trainer train` on the process that leads: alone, or rank 0 of an MPI job (which gets
/// `distribution` back to stop the other ranks).
fn train_lead(
    experiment: Experiment,
    out: &Path,
    resume: bool,
    threads: usize,
    updates: Option<u64>,
    distribution: &mut Option<Distribution>,
) -> Result<String, Failure> {
    let sim = experiment.clone();
    let make = move || {
        let ball = sim.stages[0].ball;
        SimEnvironment::new(sim.sim_config(ball).map_err(EnvironmentError::Settings)?)
    };
    let total = experiment.training.updates;
    let check_every = experiment.training.check_every;
    if experiment.algorithm == Algorithm::Ppo {
        if distribution.as_ref().is_some_and(|d| d.ranks() > 1) {
            return Err(bad_input(
                "a PPO experiment runs in one process: start it without mpirun, or with -n 1",
            ));
        }
        return train_ppo(experiment, out, resume, threads, updates, &make);
    }
    let mut trainer = Trainer::start(experiment, out, resume, threads, &make).map_err(bad_input)?;
    let first_update = trainer.state().update;
    if let Some(d) = distribution.take() {
        trainer.distribute(d, 0);
    }
    let stop = stop_on_ctrl_c();
    let mut progress = ProgressLine::new(total, trainer.state().update, check_every);
    let end = trainer.run(updates, stop, &mut |m| progress.show(m));
    *distribution = trainer.take_distribution();
    let end = end.map_err(failed)?;
    progress.finish();
    let p = trainer.progress();
    let traffic = distribution
        .as_ref()
        .map(|d| ranks::traffic_line(d, p.es.update - first_update))
        .unwrap_or_default();
    let (how, best) = run_end_words(end, p.best.as_ref());
    Ok(format!(
        "{how}: {} updates, {} episodes, {:.0} s{best}; checkpoint {}{traffic}",
        p.es.update,
        p.episodes,
        p.wall_s,
        out.join("checkpoints/latest.json").display()
    ))
}

/// `trainer train` of a PPO experiment: the same progress line, metrics log and
/// checkpoints as ES, plus PPO's throughput in the final line.
fn train_ppo(
    experiment: Experiment,
    out: &Path,
    resume: bool,
    threads: usize,
    updates: Option<u64>,
    make: &dyn Fn() -> Result<SimEnvironment, EnvironmentError>,
) -> Result<String, Failure> {
    let total = experiment.training.updates;
    let check_every = experiment.training.check_every;
    let mut trainer =
        PpoTrainer::start(experiment, out, resume, threads, make).map_err(bad_input)?;
    let stop = stop_on_ctrl_c();
    let mut progress = ProgressLine::new(total, trainer.state().update, check_every);
    let mut throughput = (0.0, 0.0, 0u64);
    let end = trainer
        .run(updates, stop, &mut |m| {
            if let Some(p) = &m.ppo {
                throughput.0 += p.rollout_samples_per_s;
                throughput.1 += p.update_samples_per_s;
                throughput.2 += 1;
            }
            progress.show(m);
        })
        .map_err(failed)?;
    progress.finish();
    let p = trainer.progress();
    let (how, best) = run_end_words(end, p.best.as_ref());
    let n = throughput.2.max(1) as f64;
    Ok(format!(
        "{how}: {} PPO updates, {} episodes, {:.0} s, {:.0} samples/s rollouts, {:.0} samples/s update step{best}; checkpoint {}",
        p.ppo.update,
        p.episodes,
        p.wall_s,
        throughput.0 / n,
        throughput.1 / n,
        out.join("checkpoints/latest.json").display()
    ))
}

/// The simulator an evaluation runs: an experiment's `[simulator]` table or the defaults,
/// with the wanted ball distribution, and the paper's disturbances when asked.
fn evaluation_sim_config(
    dist: BallDistribution,
    config: Option<&Path>,
    disturbed: bool,
) -> Result<SimConfig, Failure> {
    let mut sim_config = match config {
        Some(path) => Experiment::load(path)
            .map_err(bad_input)?
            .sim_config(dist)
            .map_err(|e| bad_input(format!("{}: simulator: {e}", path.display())))?,
        None => SimConfig {
            distribution: dist,
            ..SimConfig::default()
        },
    };
    if disturbed {
        sim_config.disturbances = rally_sim::Disturbances::paper();
    }
    Ok(sim_config)
}

/// Largest episode count `eval` and `rollout` accept (an evaluation is a few thousand).
const MAX_EPISODES: usize = 10_000_000;

fn load_policy(params: &Path) -> Result<PolicyParams, Failure> {
    rally_policy::load(params).map_err(|e| bad_input(format!("{}: {e}", params.display())))
}

fn check_episodes(episodes: usize) -> Result<(), Failure> {
    if episodes == 0 || episodes > MAX_EPISODES {
        return Err(bad_input(format!(
            "--episodes must be in 1..={MAX_EPISODES}, got {episodes}"
        )));
    }
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn evaluate(
    params: &Path,
    dist: BallDistribution,
    episodes: usize,
    seed: u64,
    json: bool,
    breakdown: bool,
    config: Option<&Path>,
    disturbed: bool,
    action_filter_hz: Option<f64>,
    threads: usize,
) -> Result<String, Failure> {
    check_episodes(episodes)?;
    let threads = thread_count(threads)?;
    // A hierarchical blob is evaluated by one process: the distributed evaluation serves
    // single networks (a rank's order carries one network's parameters).
    if let Ok(rally_policy::PolicyBlob::Hierarchical(hierarchical)) =
        rally_policy::PolicyBlob::load(params)
    {
        if ranks::several_ranks() {
            return Err(bad_input(
                "a hierarchical blob is evaluated by one process: run trainer eval without mpirun",
            ));
        }
        if action_filter_hz.is_some() {
            return Err(bad_input(
                "--action-filter-hz applies to single-network blobs (a hierarchical blob's sub-networks carry their own)",
            ));
        }
        return evaluate_hierarchical(
            *hierarchical,
            dist,
            episodes,
            seed,
            json,
            breakdown,
            evaluation_sim_config(dist, config, disturbed)?,
            threads,
        );
    }
    let loaded = (|| {
        let mut policy = load_policy(params)?;
        if let Some(hz) = action_filter_hz {
            policy
                .set_action_filter_hz((hz != 0.0).then_some(hz))
                .map_err(|e| bad_input(format!("--action-filter-hz {hz}: {e}")))?;
        }
        let sim_config = evaluation_sim_config(dist, config, disturbed)?;
        Ok((policy, sim_config))
    })();
    let part = ranks::join(
        loaded
            .as_ref()
            .map(|(policy, sim)| {
                digest(&format!(
                    "eval\n{}\n{:?}\n{sim:?}\n{episodes}\n{seed}",
                    policy.content_hash(),
                    policy.action_filter_hz()
                ))
            })
            .map_err(Failure::clone),
        "the evaluation (policy, simulator, --episodes, --seed)",
    )?;
    let (policy, sim_config) = loaded?;
    let context = Context::Eval { run: 0, disturbed };
    #[cfg(feature = "mpi")]
    if let Part::Follow(mpi) = part {
        return ranks::follow(mpi, threads, &mut |c| {
            if *c == context {
                Ok(Setting::evaluation(sim_config.clone(), &policy))
            } else {
                Err(ResolveError::UnexpectedOrder {
                    context: *c,
                    job: JobKind::Evaluation,
                })
            }
        });
    }
    let mut distribution = part.distribution();
    let robot = sim_config.robot_model();
    let disturbances = sim_config.disturbances;
    let report = sim_pool(sim_config, &policy, threads)
        .map_err(bad_input)
        .and_then(|mut pool| {
            eval::evaluate_distributed(
                &mut pool,
                distribution.as_mut(),
                context,
                &policy,
                episodes,
                seed,
            )
            .map_err(failed)
        });
    if let Some(mut d) = distribution {
        d.stop().map_err(failed)?;
    }
    let report = report?;
    if json {
        let mut value = serde_json::to_value(&report).expect("report serializes");
        value["dist"] = dist.to_string().into();
        value["seed"] = seed.into();
        value["policy_hash"] = policy.content_hash().to_string().into();
        value["robot_model"] = robot.into();
        value["action_filter_hz"] =
            serde_json::to_value(policy.action_filter_hz()).expect("serializes");
        value["disturbances"] = serde_json::to_value(disturbances).expect("serializes");
        Ok(value.to_string())
    } else {
        Ok(format!(
            "policy {} on {dist}, {episodes} episodes, eval seed {seed}{}{}\nrobot: {robot}\n{}{}",
            policy.content_hash(),
            if disturbed { ", disturbed" } else { "" },
            match policy.action_filter_hz() {
                Some(hz) => format!(", action filter {hz} Hz"),
                None => String::new(),
            },
            report.table(),
            if breakdown {
                format!("\n{}", report.throw_table())
            } else {
                String::new()
            }
        ))
    }
}

/// `trainer eval` of a hierarchical blob: the same report, one policy copy per thread.
#[allow(clippy::too_many_arguments)]
fn evaluate_hierarchical(
    params: rally_policy::HierarchicalParams,
    dist: BallDistribution,
    episodes: usize,
    seed: u64,
    json: bool,
    breakdown: bool,
    sim_config: SimConfig,
    threads: usize,
) -> Result<String, Failure> {
    let robot = sim_config.robot_model();
    let disturbances = sim_config.disturbances;
    let disturbed = disturbances != rally_sim::Disturbances::default();
    let environments = (0..threads)
        .map(|_| SimEnvironment::new(sim_config.clone()))
        .collect::<Result<Vec<_>, _>>()
        .map_err(bad_input)?;
    let hash = params.content_hash();
    let blob = rally_policy::PolicyBlob::Hierarchical(Box::new(params));
    let policy = rally_policy::AnyPolicy::new(&blob);
    let report = eval::evaluate_policy(environments, &policy, episodes, seed).map_err(failed)?;
    if json {
        let mut value = serde_json::to_value(&report).expect("report serializes");
        value["dist"] = dist.to_string().into();
        value["seed"] = seed.into();
        value["policy_hash"] = hash.to_string().into();
        value["policy_kind"] = "hierarchical".into();
        value["robot_model"] = robot.into();
        value["disturbances"] = serde_json::to_value(disturbances).expect("serializes");
        return Ok(value.to_string());
    }
    Ok(format!(
        "policy {hash} ({}) on {dist}, {episodes} episodes, eval seed {seed}{}\nrobot: {robot}\n{}{}",
        blob.describe(),
        if disturbed { ", disturbed" } else { "" },
        report.table(),
        if breakdown {
            format!("\n{}", report.throw_table())
        } else {
            String::new()
        }
    ))
}

/// The most episodes `trainer rollout --view-html` puts in a page (about 50 MB of page).
const MAX_VIEW_EPISODES: usize = 1_000;

/// `trainer rollout`: the episodes of `trainer eval` as CSV rows and/or a page to watch.
/// Both outputs are created before the first episode runs, so a path that cannot be written
/// costs nothing.
#[allow(clippy::too_many_arguments)]
fn rollout(
    params: &Path,
    dist: BallDistribution,
    episodes: usize,
    seed: u64,
    output: Option<&Path>,
    view_html: Option<&Path>,
    config: Option<&Path>,
    disturbed: bool,
) -> Result<String, Failure> {
    check_episodes(episodes)?;
    if view_html.is_some() && episodes > MAX_VIEW_EPISODES {
        return Err(bad_input(format!(
            "--view-html holds at most {MAX_VIEW_EPISODES} episodes, got --episodes {episodes}"
        )));
    }
    // Neither output may be an input or the other output: creating it would empty it.
    let same_file = |a: &Path, b: &Path| match (a.canonicalize(), b.canonicalize()) {
        (Ok(a), Ok(b)) => a == b,
        _ => a == b,
    };
    for (flag, path) in [("--output", output), ("--view-html", view_html)] {
        let Some(path) = path else { continue };
        let inputs = [Some(("--params", params)), config.map(|c| ("--config", c))];
        if let Some((input, _)) = inputs
            .into_iter()
            .flatten()
            .find(|(_, p)| same_file(path, p))
        {
            return Err(bad_input(format!(
                "{flag} {} is the {input} file",
                path.display()
            )));
        }
    }
    if let (Some(csv), Some(page)) = (output, view_html)
        && same_file(csv, page)
    {
        return Err(bad_input(format!(
            "--output and --view-html are both {}",
            csv.display()
        )));
    }
    let policy = load_policy(params)?;
    let sim_config = evaluation_sim_config(dist, config, disturbed)?;
    let ball_radius = sim_config.ball_radius;
    let env = SimEnvironment::new(sim_config).map_err(bad_input)?;
    let mut worker = Worker::new(env, &policy);
    let create = |flag: &str, path: &Path| {
        std::fs::File::create(path)
            .map(std::io::BufWriter::new)
            .map_err(|e| bad_input(format!("{flag} {}: {e}", path.display())))
    };
    let mut csv = output.map(|path| create("--output", path)).transpose()?;
    let mut page = view_html
        .map(|path| create("--view-html", path))
        .transpose()?;
    let mut viewer = page.is_some().then(|| {
        let mut viewer = rally_trainer::view::EpisodeView::new(
            format!(
                "Rally: {}",
                params.file_name().map_or_else(
                    || params.display().to_string(),
                    |n| n.to_string_lossy().into_owned()
                )
            ),
            ball_radius,
        );
        viewer.set_source(format!(
            "trainer rollout, policy {}, {dist}, seed {seed}, {episodes} episodes{}",
            policy.content_hash(),
            if disturbed { ", disturbed" } else { "" }
        ));
        viewer
    });
    if let Some(csv) = csv.as_mut() {
        use std::io::Write;
        writeln!(csv, "{}", rally_trainer::export::header())
            .map_err(|e| failed(format!("writing the CSV: {e}")))?;
    }
    let outcomes = rally_trainer::export::run_episodes(
        &mut worker,
        &policy,
        episodes,
        seed,
        &mut |episode, record| {
            if let Some(csv) = csv.as_mut() {
                rally_trainer::export::write_rows(episode, record, csv)?;
            }
            if let Some(viewer) = viewer.as_mut() {
                viewer.add_episode(episode as u64, record);
            }
            Ok(())
        },
    )
    .map_err(failed)?;
    let rows: usize = outcomes.iter().map(|o| o.steps).sum();
    let mut wrote = Vec::new();
    if let (Some(mut csv), Some(path)) = (csv, output) {
        use std::io::Write;
        csv.flush()
            .map_err(|e| failed(format!("writing the CSV: {e}")))?;
        wrote.push(format!(
            "{} ({episodes} episodes, {rows} rows)",
            path.display()
        ));
    }
    if let (Some(page), Some(viewer), Some(path)) = (page.as_mut(), viewer, view_html) {
        let view = viewer.into_view();
        view.write_html(page)
            .map_err(|e| failed(format!("writing {}: {e}", path.display())))?;
        wrote.push(format!(
            "{} ({episodes} episodes, {} ticks, {} marks)",
            path.display(),
            view.ticks().len(),
            view.marks().len()
        ));
    }
    Ok(format!("wrote {}", wrote.join(" and ")))
}

fn run(cli: Cli) -> Result<String, Failure> {
    let distributed = matches!(
        cli.command,
        Command::Train { .. }
            | Command::Eval { .. }
            | Command::Suite {
                command: SuiteCommand::Run { .. }
            }
    );
    if !distributed && ranks::idle_rank() {
        // Under mpirun, the commands that do not run over MPI run on rank 0 alone.
        return Ok(String::new());
    }
    match cli.command {
        Command::Train {
            config,
            out,
            resume,
            threads,
            updates,
        } => train(&config, &out, resume, threads, updates),
        Command::Eval {
            params,
            dist,
            episodes,
            seed,
            json,
            breakdown,
            config,
            disturbed,
            action_filter_hz,
            threads,
        } => evaluate(
            &params,
            dist,
            episodes,
            seed,
            json,
            breakdown,
            config.as_deref(),
            disturbed,
            action_filter_hz,
            threads,
        ),
        Command::Rollout {
            params,
            dist,
            episodes,
            seed,
            output,
            view_html,
            config,
            disturbed,
        } => rollout(
            &params,
            dist,
            episodes,
            seed,
            output.as_deref(),
            view_html.as_deref(),
            config.as_deref(),
            disturbed,
        ),
        Command::Suite { command } => suite(command),
        Command::Plot { run, output } => {
            let metrics = read_metrics(&run.join("metrics.jsonl")).map_err(bad_input)?;
            let output = output.unwrap_or_else(|| run.join("curves.svg"));
            plot::plot_curves(&metrics, &output).map_err(bad_input)?;
            Ok(format!("wrote {}", output.display()))
        }
        Command::Bench {
            seconds,
            threads,
            params,
            dist,
            compare_first_release,
        } => {
            // As `sim-process bench` takes it: a benchmark of more than an hour is a typing
            // error, and one of 1e300 s would never end.
            if !(seconds > 0.0 && seconds <= MAX_BENCH_SECONDS) {
                return Err(bad_input(format!(
                    "--seconds must be in (0, {MAX_BENCH_SECONDS}], got {seconds:?}"
                )));
            }
            let threads = thread_count(threads)?;
            let policy = match params {
                Some(path) => rally_policy::load(&path)
                    .map_err(|e| bad_input(format!("{}: {e}", path.display())))?,
                None => initial_params(
                    &Experiment::parse(DEFAULT_BENCH_EXPERIMENT, Path::new("bench"))
                        .expect("built-in experiment is valid"),
                )
                .map_err(failed)?,
            };
            // The simulator as training runs it (paddle-table distances up to the PH
            // threshold of the default rewards).
            let config = rally_trainer::config::rollout_sim_config(
                SimConfig {
                    distribution: dist,
                    ..SimConfig::default()
                },
                &rally_trainer::rewards::RewardThresholds::default(),
            );
            let mut pool = sim_pool(config.clone(), &policy, threads).map_err(bad_input)?;
            if !compare_first_release {
                let report = bench::bench(&mut pool, &policy, seconds).map_err(failed)?;
                return Ok(serde_json::to_string(&report).expect("report serializes"));
            }
            let mut old_pool =
                sim_pool(config.first_release_robot(), &policy, threads).map_err(bad_input)?;
            let (mut honest, mut first) = (Vec::new(), Vec::new());
            for _ in 0..3 {
                let old = bench::bench(&mut old_pool, &policy, seconds).map_err(failed)?;
                first.push(old.control_steps_per_s);
                let new = bench::bench(&mut pool, &policy, seconds).map_err(failed)?;
                honest.push(new.control_steps_per_s);
            }
            let ratios: Vec<f64> = honest.iter().zip(&first).map(|(h, f)| h / f).collect();
            let median = |values: &[f64]| {
                let mut sorted = values.to_vec();
                sorted.sort_by(f64::total_cmp);
                sorted[sorted.len() / 2]
            };
            Ok(serde_json::json!({
                "threads": threads,
                "control_steps_per_s": median(&honest),
                "first_release_control_steps_per_s": median(&first),
                "ratio_per_pair": ratios,
                "median_ratio": median(&ratios),
            })
            .to_string())
        }
        Command::Publish {
            params,
            instance,
            timeout_s,
        } => {
            let timeout = rally_runtime::clock::seconds_option("--timeout-s", timeout_s)
                .map_err(bad_input)?;
            match rally_runtime::params::publish_file(&instance, &params, timeout) {
                Ok(verdict) => Ok(rally_runtime::params::describe_accepted(&verdict)),
                Err(e) if e.is_bad_input() => Err(bad_input(e)),
                Err(e) => Err(failed(e)),
            }
        }
    }
}

/// The longest `trainer bench --seconds` (per measurement), as `sim-process bench`'s.
const MAX_BENCH_SECONDS: f64 = 3600.0;

/// The policy `trainer bench` rolls out without --params: the ES architecture initialized
/// as a training run would be.
const DEFAULT_BENCH_EXPERIMENT: &str = include_str!("../../experiments/forehand.toml");

fn main() -> ExitCode {
    // PPO's update step (candle) runs its matmuls on one thread unless RAYON_NUM_THREADS
    // says otherwise: on these small networks splitting a matmul across the cores was
    // several times slower than one thread (docs/decisions/0007-ppo-autodiff.md); the
    // rollouts use every thread either way. Set before any thread exists.
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        // SAFETY: the process is still single-threaded here.
        unsafe { std::env::set_var("RAYON_NUM_THREADS", "1") };
    }
    let cli = match rally_cli::parse::<Cli>("trainer") {
        Ok(cli) => cli,
        Err(code) => return code,
    };
    match run(cli) {
        Ok(text) => {
            // A reader that went away (`| head`) is not a failure of the command; any other
            // write error is reported, not panicked on.
            use std::io::Write;
            let mut stdout = std::io::stdout().lock();
            // Ranks other than 0 print nothing (an empty text).
            let written = if text.is_empty() {
                Ok(())
            } else {
                writeln!(stdout, "{text}").and_then(|()| stdout.flush())
            };
            match written {
                Ok(()) => ExitCode::SUCCESS,
                Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => ExitCode::SUCCESS,
                Err(e) => {
                    eprintln!("trainer: cannot write standard output: {e}");
                    ExitCode::from(rally_cli::RUN_FAILED)
                }
            }
        }
        Err(failure) => {
            if !failure.message.is_empty() {
                eprintln!("trainer: {}", failure.message);
            }
            ExitCode::from(failure.code)
        }
    }
}
