//! Whole episodes as CSV (`trainer rollout`): one row per control step with the joints'
//! positions, realised velocities and commands, the ball, and the step's events. The
//! episodes are the ones `trainer eval` runs for the same seed (same episode seeds, same
//! policy path), so an evaluation's figures can be recomputed from the rows.

use std::io::Write;

use rally_contract::robot::{CONTROL_DT, JOINT_COUNT, JOINT_NAMES};
use rally_policy::PolicyParams;
use rally_sim::EpisodeRecord;

use crate::rewards::{RewardThresholds, RewardWeights};
use crate::rollout::{EnvironmentError, EpisodeOutcome, Worker};
use crate::seeds;
use crate::sim_env::SimEnvironment;

/// Why an export failed.
#[derive(Debug)]
pub enum ExportError {
    /// An episode could not be run.
    Environment(EnvironmentError),
    /// Writing the CSV to its output failed.
    Write(std::io::Error),
}

impl std::fmt::Display for ExportError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ExportError::Environment(error) => write!(f, "{error}"),
            ExportError::Write(error) => write!(f, "writing the CSV: {error}"),
        }
    }
}

impl std::error::Error for ExportError {}

/// The CSV header: episode, step, t, then per joint q_, v_, cmd_, then the ball and the
/// events.
pub fn header() -> String {
    let mut columns = vec!["episode".to_string(), "step".into(), "t".into()];
    for prefix in ["q", "v", "cmd"] {
        for name in JOINT_NAMES {
            columns.push(format!("{prefix}_{name}"));
        }
    }
    columns.extend(["ball_x", "ball_y", "ball_z", "events"].map(String::from));
    columns.join(",")
}

/// Runs `episodes` evaluation episodes of `params` (the episode seeds of
/// `trainer eval --seed eval_seed`) on `worker` and writes one CSV row per control step to
/// `out`. `step` counts from 1 and `t` is the time at the step's end; positions,
/// velocities (the servo's realised ones) and the ball are the state then, `cmd_` the
/// command of that step. `events` names the step's ball events joined by `|` (empty
/// when none). Returns each episode's outcome.
pub fn export_episodes(
    worker: &mut Worker<SimEnvironment>,
    params: &PolicyParams,
    episodes: usize,
    eval_seed: u64,
    out: &mut dyn Write,
) -> Result<Vec<EpisodeOutcome>, ExportError> {
    writeln!(out, "{}", header()).map_err(ExportError::Write)?;
    let outcomes = run_episodes(
        worker,
        params,
        episodes,
        eval_seed,
        &mut |episode, record| write_rows(episode, record, out),
    )?;
    out.flush().map_err(ExportError::Write)?;
    Ok(outcomes)
}

/// Runs the episodes of [`export_episodes`] and shows each one's record to `each` (with
/// its number, from 0) as it ends; returns each episode's outcome.
pub fn run_episodes(
    worker: &mut Worker<SimEnvironment>,
    params: &PolicyParams,
    episodes: usize,
    eval_seed: u64,
    each: &mut dyn FnMut(usize, &EpisodeRecord) -> Result<(), ExportError>,
) -> Result<Vec<EpisodeOutcome>, ExportError> {
    worker.set_normalizer(*params.normalizer());
    worker.load_parameters(params.flat(), None);
    let mut outcomes = Vec::with_capacity(episodes);
    for episode in 0..episodes {
        let seed = seeds::eval_episode(eval_seed, episode as u64);
        let outcome = worker
            .run_episode(
                seed,
                &RewardWeights::default(),
                &RewardThresholds::default(),
            )
            .map_err(ExportError::Environment)?;
        each(episode, worker.environment().record())?;
        outcomes.push(outcome);
    }
    Ok(outcomes)
}

/// The CSV rows of episode `episode` (after [`header`]), one per control step.
pub fn write_rows(
    episode: usize,
    record: &EpisodeRecord,
    out: &mut dyn Write,
) -> Result<(), ExportError> {
    let mut line = String::new();
    for step in 0..record.steps() {
        use std::fmt::Write as _;
        line.clear();
        let t = (step + 1) as f64 * CONTROL_DT;
        let _ = write!(line, "{episode},{},{t}", step + 1);
        for values in [
            &record.joint_positions[step],
            &record.joint_velocities[step],
            &record.commands[step],
        ] {
            for value in values.iter().take(JOINT_COUNT) {
                let _ = write!(line, ",{value}");
            }
        }
        let ball = record.ball_positions[step];
        let _ = write!(line, ",{},{},{},", ball.x, ball.y, ball.z);
        for (index, event) in record.events[step].all().enumerate() {
            if index > 0 {
                line.push('|');
            }
            line.push_str(event.name());
        }
        writeln!(out, "{line}").map_err(ExportError::Write)?;
    }
    Ok(())
}
