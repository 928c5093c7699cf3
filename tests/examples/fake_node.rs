//! A stand-in simulator and policy over the real serve loops and real iceoryx2, for the
//! runtime's own process-level tests (the real backends live in other crates, which the
//! runtime must not depend on).
//!
//! The fake world integrates the commanded velocities and moves the ball on a line; an
//! episode lasts `--episode-ticks` ticks. The fake policy's blob is `FAKEPOL1` followed by
//! eight little-endian f64 gains; it steers each joint towards a ball coordinate.

use std::process::ExitCode;

use clap::{Parser, Subcommand};
use rally_runtime::cli::{PolicyServeArgs, SimServeArgs};
use rally_runtime::loops::policy_loop::{PolicyBackend, PolicyLoopConfig, serve_policy};
use rally_runtime::loops::sim_loop::{
    EpisodeScore, Observation, SimBackend, SimLoopConfig, SimStep, serve_simulator,
};
use shm_schemas::frames::{FRAME_JOINT_COUNT, ObservationFrame};

#[derive(Parser)]
struct Cli {
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    Sim {
        #[command(flatten)]
        serve: SimServeArgs,
        #[arg(long, default_value_t = 50)]
        episode_ticks: u64,
        /// Make the world's state NaN at this tick of every episode.
        #[arg(long)]
        nan_at_tick: Option<u64>,
    },
    Policy {
        #[command(flatten)]
        serve: PolicyServeArgs,
        /// Answer every tick whose sequence number is a multiple of this (tick 0 excepted)
        /// only after sleeping `--slow-act-ms` in act: a policy too slow for its deadline.
        #[arg(long)]
        slow_act_every: Option<u64>,
        #[arg(long, default_value_t = 3)]
        slow_act_ms: u64,
        /// Refuse to act (`act` returns Err) on every tick whose sequence number is a
        /// multiple of this.
        #[arg(long)]
        refuse_every: Option<u64>,
    },
}

struct FakeWorld {
    episode_ticks: u64,
    nan_at_tick: Option<u64>,
    tick: u64,
    state: Observation,
    ball_velocity: [f64; 3],
}

impl SimBackend for FakeWorld {
    type Error = std::convert::Infallible;

    fn reset(&mut self, episode_seed: u64) -> Result<Observation, Self::Error> {
        let unit = |shift: u32| ((episode_seed >> shift) & 0xffff) as f64 / 65535.0;
        self.tick = 0;
        self.state = Observation {
            joints: [0.0; FRAME_JOINT_COUNT],
            ball: [unit(0) - 0.5, 2.0, 1.0],
        };
        self.ball_velocity = [unit(16) - 0.5, -4.0, unit(32)];
        Ok(self.state)
    }

    fn step(&mut self, velocities: &[f64; FRAME_JOINT_COUNT]) -> SimStep {
        let dt = 0.01;
        for (joint, v) in self.state.joints.iter_mut().zip(velocities) {
            *joint += v * dt;
        }
        for (b, v) in self.state.ball.iter_mut().zip(&self.ball_velocity) {
            *b += v * dt;
        }
        self.tick += 1;
        if self.nan_at_tick == Some(self.tick) {
            self.state.ball[1] = f64::NAN;
        }
        SimStep {
            state: self.state,
            done: self.tick >= self.episode_ticks,
        }
    }

    fn episode_score(&self) -> EpisodeScore {
        let hit = (self.state.joints[0] - self.state.ball[0]).abs() < 0.5;
        EpisodeScore {
            hit,
            success: hit && self.state.joints[1] > 0.0,
            legal_success: false,
        }
    }
}

const MAGIC: &[u8; 8] = b"FAKEPOL1";

/// Why a blob is not a fake policy.
#[derive(Debug)]
enum FakeBlobError {
    BadMagic,
    Length { len: usize, expected: usize },
    NonFiniteGain(usize),
}

impl std::fmt::Display for FakeBlobError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::BadMagic => write!(f, "not a fake policy blob (bad magic)"),
            Self::Length { len, expected } => {
                write!(f, "blob is {len} bytes, expected {expected}")
            }
            Self::NonFiniteGain(i) => write!(f, "gain {i} is not finite"),
        }
    }
}

impl std::error::Error for FakeBlobError {}

/// Why the fake policy refused a tick (`--refuse-every`).
#[derive(Debug, Clone, Copy)]
struct Refused(u64);

impl std::fmt::Display for Refused {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "refused tick {}", self.0)
    }
}

struct FakePolicy {
    gains: [f64; FRAME_JOINT_COUNT],
    hash: u64,
    slow_act: Option<(u64, std::time::Duration)>,
    refuse_every: Option<u64>,
}

impl FakePolicy {
    fn from_blob(
        blob: &[u8],
        slow_act: Option<(u64, std::time::Duration)>,
        refuse_every: Option<u64>,
    ) -> Result<Self, FakeBlobError> {
        let expected = MAGIC.len() + 8 * FRAME_JOINT_COUNT;
        if blob.len() < MAGIC.len() || &blob[..MAGIC.len()] != MAGIC {
            return Err(FakeBlobError::BadMagic);
        }
        if blob.len() != expected {
            return Err(FakeBlobError::Length {
                len: blob.len(),
                expected,
            });
        }
        let mut gains = [0.0; FRAME_JOINT_COUNT];
        for (i, gain) in gains.iter_mut().enumerate() {
            let at = MAGIC.len() + 8 * i;
            *gain = f64::from_le_bytes(blob[at..at + 8].try_into().expect("8 bytes"));
            if !gain.is_finite() {
                return Err(FakeBlobError::NonFiniteGain(i));
            }
        }
        let hash = shm_schemas::hash::fnv1a(blob);
        Ok(Self {
            gains,
            hash,
            slow_act,
            refuse_every,
        })
    }
}

impl PolicyBackend for FakePolicy {
    fn param_hash(&self) -> u64 {
        self.hash
    }

    fn reset(&mut self) {}

    type ActError = Refused;

    fn act(
        &mut self,
        observation: &ObservationFrame,
        velocities: &mut [f64; FRAME_JOINT_COUNT],
    ) -> Result<(), Refused> {
        if let Some(every) = self.refuse_every
            && observation.sequence.is_multiple_of(every)
        {
            // What is left in `velocities` must not reach the robot.
            *velocities = [f64::NAN; FRAME_JOINT_COUNT];
            return Err(Refused(observation.sequence));
        }
        if let Some((every, pause)) = self.slow_act
            && observation.sequence > 0
            && observation.sequence.is_multiple_of(every)
        {
            std::thread::sleep(pause);
        }
        for (i, v) in velocities.iter_mut().enumerate() {
            *v = self.gains[i] * (observation.ball[i % 3] - observation.joints[i]);
        }
        Ok(())
    }
}

fn main() -> ExitCode {
    match Cli::parse().command {
        Cmd::Sim {
            serve,
            episode_ticks,
            nan_at_tick,
        } => {
            let world = FakeWorld {
                episode_ticks,
                nan_at_tick,
                tick: 0,
                state: Observation {
                    joints: [0.0; FRAME_JOINT_COUNT],
                    ball: [0.0; 3],
                },
                ball_velocity: [0.0; 3],
            };
            match serve_simulator(&SimLoopConfig::from(&serve), world) {
                Ok(_) => ExitCode::SUCCESS,
                Err(e) => {
                    eprintln!("fake sim: {e}");
                    ExitCode::from(if e.is_bad_input() { 2 } else { 1 })
                }
            }
        }
        Cmd::Policy {
            serve,
            slow_act_every,
            slow_act_ms,
            refuse_every,
        } => {
            let refuse_every = refuse_every.filter(|&every| every > 0);
            let slow_act = slow_act_every
                .filter(|&every| every > 0)
                .map(|every| (every, std::time::Duration::from_millis(slow_act_ms)));
            match serve_policy(&PolicyLoopConfig::from(&serve), move |blob: &[u8]| {
                FakePolicy::from_blob(blob, slow_act, refuse_every)
            }) {
                Ok(_) => ExitCode::SUCCESS,
                Err(e) => {
                    eprintln!("fake policy: {e}");
                    ExitCode::from(if e.is_bad_input() { 2 } else { 1 })
                }
            }
        }
    }
}
