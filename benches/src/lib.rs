//! Benchmarks live in src/bin; this library holds what the simulator benchmarks share.

use rally_sim::{SimConfig, World};

/// Steps to time: the first command-line argument, or `default`. Bad input is one line on
/// stderr and exit code 2.
pub fn steps_argument(default: usize) -> usize {
    match std::env::args().nth(1) {
        None => default,
        Some(text) => match text.parse::<usize>() {
            Ok(n) if n > 0 => n,
            _ => {
                eprintln!("error: STEPS must be a positive integer, got {text:?}");
                std::process::exit(2);
            }
        },
    }
}

/// A world with the paper's default configuration (exit code 2 if it cannot be built).
pub fn default_world() -> World {
    World::new(SimConfig::default()).unwrap_or_else(|error| {
        eprintln!("error: {error}");
        std::process::exit(2);
    })
}

pub mod fuzz;
pub mod fuzz_structured;
