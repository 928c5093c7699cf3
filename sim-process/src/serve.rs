//! `sim-process serve`: the simulator end of the 100 Hz loop. The runtime's serve loop owns
//! the clock and the transport; this module only adapts [`World`] to its [`SimBackend`].

use clap::Args;
use rally_runtime::cli::SimServeArgs;
use rally_runtime::loops::sim_loop::{
    EpisodeScore, Observation, SimBackend, SimLoopConfig, SimStep, serve_simulator,
};
use rally_runtime::record::recorder::SceneSource;
use rally_sim::{BallDistribution, SimConfig, ThrowError, World};
use shm_schemas::robot::JOINT_COUNT;

use crate::scene::Scene;

#[derive(Args)]
pub struct ServeArgs {
    #[command(flatten)]
    pub serve: SimServeArgs,
    /// Ball distribution of the throws: forehand, backhand, full or range:A,B.
    #[arg(long, default_value = "forehand")]
    pub dist: BallDistribution,
}

pub struct WorldBackend {
    world: World,
}

/// The world `serve` steps, of ball distribution `dist` (`replay-world` re-simulates it).
pub fn world_backend(dist: BallDistribution) -> Result<WorldBackend, rally_sim::WorldError> {
    let config = SimConfig {
        distribution: dist,
        ..SimConfig::default()
    };
    Ok(WorldBackend {
        world: World::new(config)?,
    })
}

impl SimBackend for WorldBackend {
    type Error = ThrowError;

    fn reset(&mut self, episode_seed: u64) -> Result<Observation, ThrowError> {
        self.world.reset(episode_seed)
    }

    fn step(&mut self, velocities: &[f64; JOINT_COUNT]) -> SimStep {
        let result = self.world.step(velocities);
        SimStep {
            state: result.observation,
            done: result.done,
        }
    }

    fn model_description(&self) -> String {
        self.world.config().robot_model()
    }

    fn recording_scene(&self) -> Option<Box<dyn SceneSource>> {
        Some(Box::new(Scene::new(self.world.config().ball_radius)))
    }

    fn episode_score(&self) -> EpisodeScore {
        let record = self.world.record();
        EpisodeScore {
            hit: record.hit,
            success: record.success,
            legal_success: record.legal_success,
        }
    }
}

/// Runs the loop; the error is the one-line message and whether it was bad input.
fn serve(args: &ServeArgs) -> Result<(), (String, bool)> {
    let world = world_backend(args.dist).map_err(|e| (e.to_string(), true))?;
    serve_simulator(&SimLoopConfig::from(&args.serve), world)
        .map(|_| ())
        .map_err(|e| (e.to_string(), e.is_bad_input()))
}

/// Runs the loop and maps its outcome to the exit code (2 for bad input, 1 for a failed run).
pub fn run(args: &ServeArgs) -> std::process::ExitCode {
    match serve(args) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err((message, bad_input)) => rally_cli::fail(
            "sim-process",
            message,
            if bad_input {
                rally_cli::BAD_INPUT
            } else {
                rally_cli::RUN_FAILED
            },
        ),
    }
}
