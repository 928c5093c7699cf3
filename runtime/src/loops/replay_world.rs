//! `rally replay --world`: re-simulates a recorded run's world and compares every recorded
//! observation with the re-simulated one, bit for bit. The world is the simulator's backend
//! ([`SimBackend`]), which the simulator's binary supplies (`sim-process replay-world`), so
//! the runtime links no physics; the stepping follows [`crate::loops::sim_loop::SimLoop`]'s
//! own rule: the world starts episode `e` from [`episode_seed`]`(seed, e)`, each tick steps
//! it with the command the simulator applied (the tick's answer read in time, the policy's
//! or the hot standby's, if its velocities are finite; the safe command otherwise: a miss),
//! and an episode ends when the world says it is done or its state is not finite.

use shm_schemas::frames::{
    FRAME_JOINT_COUNT, ObservationFrame, SAFE_VELOCITIES, observation_flags,
};

use crate::loops::sim_loop::{Observation, SimBackend, episode_seed};
use crate::plumbing::pacer::Mode;
use crate::record::reader::Recording;

/// What a re-simulation needs of the recorded run: the simulator's own options.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WorldRun {
    /// The run seed.
    pub seed: u64,
    /// Throws the run was to play (0: until its duration or a stop).
    pub throws: u64,
    /// The control period, microseconds (the observations' `sim_time_s` counts in it).
    pub period_us: u64,
    /// The pacing mode (the observations' `period_us` says it).
    pub mode: Mode,
}

/// The first observation that differs from the re-simulated one.
#[derive(Debug, Clone, PartialEq)]
pub struct WorldDivergence {
    /// Its tick.
    pub tick: u64,
    /// The first field that differs (`joints[3]`, `ball[2]`, `episode`, ...).
    pub field: String,
    /// The recorded value (an integer field in decimal, a float as `{:e}`, which tells
    /// every bit apart).
    pub recorded: String,
    /// The re-simulated value, written the same way.
    pub resimulated: String,
}

/// What a re-simulation found.
#[derive(Debug, Clone, PartialEq)]
pub struct WorldOutcome {
    /// Recorded observations compared.
    pub compared: u64,
    /// Of them, those that differ in any bit of any field.
    pub differing: u64,
    /// The first of them.
    pub first: Option<WorldDivergence>,
    /// Episodes re-simulated.
    pub episodes: u64,
    /// Recorded observations after the re-simulated run had ended (none in a whole
    /// recording).
    pub past_the_end: u64,
}

impl WorldOutcome {
    /// Whether every recorded observation was re-simulated bit for bit.
    pub fn identical(&self) -> bool {
        self.differing == 0 && self.past_the_end == 0
    }
}

/// Why a world cannot be re-simulated.
#[derive(Debug)]
pub enum WorldReplayError {
    /// The recording holds no observation.
    NoObservation,
    /// The world refused to start an episode.
    Reset {
        /// The episode.
        episode: u64,
        /// The world's reason.
        reason: String,
    },
}

impl std::fmt::Display for WorldReplayError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::NoObservation => write!(f, "it holds no observation to compare"),
            Self::Reset { episode, reason } => {
                write!(f, "the world could not start episode {episode}: {reason}")
            }
        }
    }
}

impl std::error::Error for WorldReplayError {}

/// The velocities the world was stepped with at each tick of `recording`, by tick: the
/// tick's command read in time if its velocities are finite, else the safe command. Ticks
/// with no such command (misses) are absent: the safe command.
pub fn applied_commands(
    recording: &Recording,
) -> std::collections::HashMap<u64, [f64; FRAME_JOINT_COUNT]> {
    recording
        .commands
        .iter()
        .zip(&recording.commands_on_time)
        .filter(|(_, on_time)| **on_time)
        .map(|(command, _)| {
            let velocities = if command.velocities.iter().all(|v| v.is_finite()) {
                command.velocities
            } else {
                SAFE_VELOCITIES
            };
            (command.answers_sequence, velocities)
        })
        .collect()
}

/// The first field of `recorded` that differs in any bit from `resimulated` (send and
/// deadline stamps are the clock's, not the world's, and are not compared).
pub fn first_field_difference(
    recorded: &ObservationFrame,
    resimulated: &ObservationFrame,
) -> Option<(String, String, String)> {
    let integers = [
        ("sequence", recorded.sequence, resimulated.sequence),
        ("episode", recorded.episode, resimulated.episode),
        (
            "flags",
            u64::from(recorded.flags),
            u64::from(resimulated.flags),
        ),
        (
            "period_us",
            u64::from(recorded.period_us),
            u64::from(resimulated.period_us),
        ),
    ];
    if let Some((name, a, b)) = integers.into_iter().find(|(_, a, b)| a != b) {
        return Some((name.to_string(), a.to_string(), b.to_string()));
    }
    let floats = std::iter::once((
        "sim_time_s".to_string(),
        recorded.sim_time_s,
        resimulated.sim_time_s,
    ))
    .chain((0..FRAME_JOINT_COUNT).map(|j| {
        (
            format!("joints[{j}]"),
            recorded.joints[j],
            resimulated.joints[j],
        )
    }))
    .chain((0..3).map(|k| (format!("ball[{k}]"), recorded.ball[k], resimulated.ball[k])));
    floats
        .into_iter()
        .find(|(_, a, b)| a.to_bits() != b.to_bits())
        .map(|(name, a, b)| (name, format!("{a:e}"), format!("{b:e}")))
}

/// Re-simulates `run` with `world`, stepping it with the commands `recording` says were
/// applied, and compares each recorded observation with the one the simulator would have
/// sent (a tick the recorder dropped is stepped through all the same).
pub fn resimulate<B: SimBackend>(
    recording: &Recording,
    run: &WorldRun,
    world: &mut B,
) -> Result<WorldOutcome, WorldReplayError> {
    let last = recording
        .observations
        .iter()
        .map(|frame| frame.sequence)
        .max()
        .ok_or(WorldReplayError::NoObservation)?;
    let recorded: std::collections::HashMap<u64, &ObservationFrame> = recording
        .observations
        .iter()
        .map(|frame| (frame.sequence, frame))
        .collect();
    let applied = applied_commands(recording);
    let reset = |world: &mut B, episode: u64| -> Result<Observation, WorldReplayError> {
        world
            .reset(episode_seed(run.seed, episode))
            .map_err(|e| WorldReplayError::Reset {
                episode,
                reason: e.to_string(),
            })
    };
    let mut outcome = WorldOutcome {
        compared: 0,
        differing: 0,
        first: None,
        episodes: 1,
        past_the_end: 0,
    };
    let mut state = reset(world, 0)?;
    let (mut episode, mut tick_in_episode, mut flags) =
        (0u64, 0u64, observation_flags::EPISODE_START);
    let mut throws = 0u64;
    let mut sequence = 0u64;
    let mut ended = false;
    while sequence <= last {
        if ended {
            outcome.past_the_end += u64::from(recorded.contains_key(&sequence));
            sequence += 1;
            continue;
        }
        if let Some(frame) = recorded.get(&sequence) {
            let resimulated = ObservationFrame {
                sequence,
                episode,
                sim_time_s: tick_in_episode as f64 * run.period_us as f64 * 1e-6,
                send_ns: frame.send_ns,
                deadline_ns: frame.deadline_ns,
                joints: state.joints,
                ball: state.ball,
                flags,
                period_us: match run.mode {
                    Mode::Realtime => run.period_us as u32,
                    Mode::Lockstep => 0,
                },
            };
            outcome.compared += 1;
            if let Some((field, recorded, resimulated)) =
                first_field_difference(frame, &resimulated)
            {
                outcome.differing += 1;
                outcome.first.get_or_insert(WorldDivergence {
                    tick: sequence,
                    field,
                    recorded,
                    resimulated,
                });
            }
        }
        let velocities = applied.get(&sequence).copied().unwrap_or(SAFE_VELOCITIES);
        let step = world.step(&velocities);
        state = step.state;
        sequence += 1;
        tick_in_episode += 1;
        flags = 0;
        if step.done || !state.is_finite() {
            throws += 1;
            episode += 1;
            tick_in_episode = 0;
            if run.throws != 0 && throws >= run.throws {
                ended = true;
                continue;
            }
            state = reset(world, episode)?;
            outcome.episodes += 1;
            flags = observation_flags::EPISODE_START;
        }
    }
    Ok(outcome)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_first_differing_field_is_named_with_both_values() {
        let a = ObservationFrame {
            sequence: 4,
            joints: [0.5; FRAME_JOINT_COUNT],
            ball: [1.0, 2.0, 3.0],
            ..ObservationFrame::ZERO
        };
        assert_eq!(first_field_difference(&a, &a), None);
        let mut b = a;
        b.ball[2] = f64::from_bits(3.0f64.to_bits() + 1);
        b.send_ns = 99;
        assert_eq!(
            first_field_difference(&a, &b),
            Some((
                "ball[2]".to_string(),
                "3e0".to_string(),
                format!("{:e}", b.ball[2])
            ))
        );
        assert_ne!(format!("{:e}", b.ball[2]), "3e0");
        b.joints[6] = -0.5;
        assert_eq!(first_field_difference(&a, &b).unwrap().0, "joints[6]");
        b.episode = 1;
        assert_eq!(
            first_field_difference(&a, &b),
            Some(("episode".to_string(), "0".to_string(), "1".to_string()))
        );
    }
}
