//! Throughput benchmark: full episodes under a fixed command pattern, one
//! world per thread.

use std::time::{Duration, Instant};

use serde::Serialize;

use crate::command::fixed_pattern;
use crate::config::SimConfig;
use crate::throws::ThrowError;
use crate::world::{World, WorldError};

/// What `sim-process bench` prints.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct BenchReport {
    /// Control steps simulated per second of wall time, over all threads.
    pub control_steps_per_s: f64,
    /// Episodes completed per second of wall time, over all threads.
    pub episodes_per_s: f64,
    /// Worker threads, one world each.
    pub threads: usize,
}

/// Why the benchmark could not run.
#[derive(Clone, Debug, PartialEq)]
pub enum BenchError {
    /// `seconds` must be finite and > 0.
    InvalidDuration(f64),
    /// `threads` must be at least 1.
    NoThreads,
    /// A world could not be built from the configuration.
    World(WorldError),
    /// A throw could not be sampled.
    Throw(ThrowError),
    /// A worker thread died.
    WorkerPanicked,
}

impl std::fmt::Display for BenchError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            BenchError::InvalidDuration(seconds) => {
                write!(f, "bench: --seconds must be finite and > 0, got {seconds}")
            }
            BenchError::NoThreads => write!(f, "bench: --threads must be at least 1"),
            BenchError::World(error) => write!(f, "bench: {error}"),
            BenchError::Throw(error) => write!(f, "bench: {error}"),
            BenchError::WorkerPanicked => write!(f, "bench: a worker thread panicked"),
        }
    }
}

impl std::error::Error for BenchError {}

/// Control steps and episodes one worker completed.
fn worker(config: SimConfig, thread: u64, duration: Duration) -> Result<(u64, u64), BenchError> {
    let mut world = World::new(config).map_err(BenchError::World)?;
    let started = Instant::now();
    let (mut steps, mut episodes) = (0u64, 0u64);
    // At least one episode, so that any duration yields a figure; the clock
    // is read once per episode, never inside the step loop.
    while episodes == 0 || started.elapsed() < duration {
        world
            .reset((thread << 32) | episodes)
            .map_err(BenchError::Throw)?;
        let mut step = 0;
        loop {
            let result = world.step(&fixed_pattern(step));
            step += 1;
            if result.done {
                break;
            }
        }
        steps += step as u64;
        episodes += 1;
    }
    Ok((steps, episodes))
}

/// Runs `threads` workers for `seconds` and reports their summed rates.
pub fn run(config: &SimConfig, seconds: f64, threads: usize) -> Result<BenchReport, BenchError> {
    if !(seconds.is_finite() && seconds > 0.0) {
        return Err(BenchError::InvalidDuration(seconds));
    }
    if threads == 0 {
        return Err(BenchError::NoThreads);
    }
    World::new(config.clone()).map_err(BenchError::World)?;
    let duration = Duration::from_secs_f64(seconds);
    let started = Instant::now();
    let handles: Vec<_> = (0..threads as u64)
        .map(|thread| {
            let config = config.clone();
            std::thread::spawn(move || worker(config, thread, duration))
        })
        .collect();
    let (mut steps, mut episodes) = (0u64, 0u64);
    for handle in handles {
        let (s, e) = handle.join().map_err(|_| BenchError::WorkerPanicked)??;
        steps += s;
        episodes += e;
    }
    let elapsed = started.elapsed().as_secs_f64();
    Ok(BenchReport {
        control_steps_per_s: steps as f64 / elapsed,
        episodes_per_s: episodes as f64 / elapsed,
        threads,
    })
}
