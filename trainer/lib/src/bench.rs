//! `trainer bench`: rollout throughput of a fixed policy, the figure the speed targets use.

use std::time::Instant;

use rally_policy::PolicyParams;
use serde::Serialize;

use crate::eval::run_fixed_policy;
use crate::rollout::{Environment, EnvironmentError, Job, WorkerPool};
use crate::seeds;

/// Rollout throughput of a fixed policy over one bench run.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct BenchReport {
    /// Episodes finished per second of wall time.
    pub episodes_per_s: f64,
    /// Control steps simulated per second of wall time.
    pub control_steps_per_s: f64,
    /// Worker threads of the pool.
    pub threads: usize,
    /// Episodes run.
    pub episodes: u64,
    /// Wall time measured (s); at least the requested time, as batches are not cut.
    pub seconds: f64,
}

/// Runs batches of `16 x threads` episodes until `seconds` have passed (the clock is read
/// between batches only).
pub fn bench<E: Environment>(
    pool: &mut WorkerPool<E>,
    params: &PolicyParams,
    seconds: f64,
) -> Result<BenchReport, EnvironmentError> {
    let batch = 16 * pool.threads();
    let mut jobs = Vec::with_capacity(batch);
    let mut outcomes = Vec::with_capacity(batch);
    let (mut episodes, mut steps) = (0u64, 0u64);
    let started = Instant::now();
    while started.elapsed().as_secs_f64() < seconds {
        jobs.clear();
        jobs.extend((0..batch as u64).map(|i| Job {
            direction: None,
            episode_seed: seeds::check_episode(0xBE4C, episodes + i, 0),
        }));
        run_fixed_policy(pool, params, &jobs, &mut outcomes)?;
        episodes += outcomes.len() as u64;
        steps += outcomes.iter().map(|o| o.steps as u64).sum::<u64>();
    }
    let elapsed = started.elapsed().as_secs_f64();
    Ok(BenchReport {
        episodes_per_s: episodes as f64 / elapsed,
        control_steps_per_s: steps as f64 / elapsed,
        threads: pool.threads(),
        episodes,
        seconds: elapsed,
    })
}
