//! The simulator as the trainer's [`Environment`].

use rally_contract::Observation;
use rally_contract::robot::JOINT_COUNT;
use rally_sim::{BallDistribution, SimConfig, Termination, World};

use crate::rollout::{Environment, EnvironmentError};
use crate::trace::EpisodeTrace;

/// A `rally_sim::World` behind the [`Environment`] trait, with the per-step collision flags the
/// traces need.
pub struct SimEnvironment {
    config: SimConfig,
    world: World,
    /// Per-step "touched itself or the table", kept here because the record stores both
    /// flags separately; capacity for a whole episode is reserved once.
    collision: Vec<bool>,
}

impl SimEnvironment {
    /// The simulator's record of the current (or last) episode.
    pub fn record(&self) -> &rally_sim::EpisodeRecord {
        self.world.record()
    }

    /// The simulator configuration the environment was built with.
    pub fn config(&self) -> &SimConfig {
        &self.config
    }

    /// [`Environment::step`] with the simulator's whole answer: a caller that shows the
    /// episode's last observation and its events (the Python binding) needs more than
    /// the trait gives.
    pub fn step_world(&mut self, velocities: &[f64; JOINT_COUNT]) -> rally_sim::StepResult {
        let result = self.world.step(velocities);
        self.collision
            .push(result.collisions.table || result.collisions.self_collision);
        result
    }

    /// A fresh world of `config`; `EnvironmentError::Config` when the simulator rejects it.
    pub fn new(config: SimConfig) -> Result<Self, EnvironmentError> {
        let world = World::new(config.clone()).map_err(EnvironmentError::World)?;
        Ok(Self {
            collision: Vec::with_capacity(config.time_limit_steps + 1),
            config,
            world,
        })
    }
}

impl Environment for SimEnvironment {
    fn set_ball(&mut self, ball: BallDistribution) -> Result<(), EnvironmentError> {
        if self.config.distribution != ball {
            let mut config = self.config.clone();
            config.distribution = ball;
            *self = SimEnvironment::new(config)?;
        }
        Ok(())
    }

    fn reset(&mut self, episode_seed: u64) -> Result<Observation, EnvironmentError> {
        let observation = self
            .world
            .reset(episode_seed)
            .map_err(EnvironmentError::Reset)?;
        self.collision.clear();
        Ok(observation)
    }

    fn step(
        &mut self,
        velocities: &[f64; JOINT_COUNT],
    ) -> Result<Option<Observation>, EnvironmentError> {
        let result = self.step_world(velocities);
        Ok((!result.done).then_some(result.observation))
    }

    fn trace(&self) -> EpisodeTrace<'_> {
        let record = self.world.record();
        let invalid_state = record.termination == Termination::InvalidBallState;
        EpisodeTrace {
            joint_positions: &record.joint_positions,
            joint_velocities: &record.joint_velocities,
            paddle_table_distance: &record.paddle_table_distances,
            collision: &self.collision,
            hit: record.hit,
            success: record.success && !invalid_state,
            legal_success: record.legal_success && !invalid_state,
            arm_contacts: record.arm_contacts,
            max_acceleration_ratio: record.max_acceleration_ratio,
            // The record counts steps from 1; the trace indexes them from 0.
            contact_step: record.contact_step.map(|step| step.saturating_sub(1)),
            return_table_distance: record.min_return_distance,
            landing_x: record.throw.target.x,
            landing_y: record.throw.target.y,
            throw_vy: record.throw.velocity.y,
            invalid_state,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::error::Error;

    #[test]
    fn a_refused_configuration_keeps_the_simulator_s_error() {
        let config = SimConfig {
            ball_radius: -1.0,
            ..SimConfig::default()
        };
        let Err(error) = SimEnvironment::new(config) else {
            panic!("a negative ball radius was accepted");
        };
        assert!(
            matches!(
                error,
                EnvironmentError::World(rally_sim::WorldError::InvalidConfig(_))
            ),
            "{error:?}"
        );
        let source = error.source().expect("the simulator's error is kept");
        assert!(source.to_string().contains("ball_radius"), "{source}");
        assert!(
            error.to_string().starts_with("simulator configuration: "),
            "{error}"
        );
    }
}
