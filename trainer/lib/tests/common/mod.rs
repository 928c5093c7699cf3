//! A tiny deterministic environment for testing the training machinery fast: the ball sits
//! at a seed-dependent x; the episode "hits" when linear axis x ends near it. Its per-step
//! buffers are allocated once, like the simulator's. Also the helpers every trainer test
//! binary shares; each binary uses only some of this module.
#![allow(dead_code)]

use rally_contract::Observation;
use rally_contract::robot::{CONTROL_DT, JOINT_COUNT};
use rally_sim::BallDistribution;
use rally_trainer::config::Experiment;
use rally_trainer::rollout::{Environment, EnvironmentError};
use rally_trainer::trace::EpisodeTrace;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub const TOY_STEPS: usize = 25;

pub struct ToyEnv {
    target: f64,
    step: usize,
    positions: Vec<[f64; JOINT_COUNT]>,
    velocities: Vec<[f64; JOINT_COUNT]>,
    distance: Vec<f64>,
    collision: Vec<bool>,
    joints: [f64; JOINT_COUNT],
}

impl ToyEnv {
    pub fn new() -> Self {
        Self {
            target: 0.0,
            step: 0,
            positions: Vec::with_capacity(TOY_STEPS),
            velocities: Vec::with_capacity(TOY_STEPS),
            distance: Vec::with_capacity(TOY_STEPS),
            collision: Vec::with_capacity(TOY_STEPS),
            joints: [0.0; JOINT_COUNT],
        }
    }

    fn observation(&self) -> Observation {
        Observation {
            joints: self.joints,
            ball: [self.target, 1.0, 0.0],
        }
    }

    fn error(&self) -> f64 {
        (self.joints[0] - self.target).abs()
    }
}

impl Environment for ToyEnv {
    fn set_ball(&mut self, _ball: BallDistribution) -> Result<(), EnvironmentError> {
        Ok(())
    }

    fn reset(&mut self, episode_seed: u64) -> Result<Observation, EnvironmentError> {
        let mut rng = ChaCha8Rng::seed_from_u64(episode_seed);
        self.target = (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64 - 0.5;
        self.step = 0;
        self.joints = [0.0; JOINT_COUNT];
        self.joints[1] = -1.8;
        self.positions.clear();
        self.velocities.clear();
        self.distance.clear();
        self.collision.clear();
        Ok(self.observation())
    }

    fn step(
        &mut self,
        velocities: &[f64; JOINT_COUNT],
    ) -> Result<Option<Observation>, EnvironmentError> {
        if let Some(joint) = velocities.iter().position(|v| !v.is_finite()) {
            return Err(EnvironmentError::NonFiniteCommand { joint });
        }
        for (j, v) in self.joints.iter_mut().zip(velocities) {
            *j += v * CONTROL_DT * 4.0;
        }
        self.positions.push(self.joints);
        self.velocities.push(*velocities);
        self.distance.push(0.5);
        self.collision.push(false);
        self.step += 1;
        Ok((self.step < TOY_STEPS).then(|| self.observation()))
    }

    fn trace(&self) -> EpisodeTrace<'_> {
        let error = self.error();
        EpisodeTrace {
            joint_positions: &self.positions,
            joint_velocities: &self.velocities,
            paddle_table_distance: &self.distance,
            collision: &self.collision,
            hit: error < 0.3,
            success: error < 0.1,
            legal_success: error < 0.1,
            arm_contacts: 0,
            max_acceleration_ratio: 0.0,
            contact_step: None,
            return_table_distance: Some(error),
            landing_x: self.target,
            landing_y: -0.5,
            throw_vy: -5.0,
            invalid_state: false,
        }
    }
}

pub fn toy_experiment(updates: u64) -> Experiment {
    let source = format!(
        r#"
name = "toy"
seed = 11

[policy]
init_scale = 0.1
architecture = {{ kind = "cnn", channels = [8, 12, 8], gated = [true, true, false] }}

[es]
directions = 6
sigma = 0.05
repeats = 2
top_directions = 4
shaping = "standardize"
orthogonal = true
state_normalization = true
optimizer = {{ kind = "adam", learning_rate = 0.03 }}

[training]
updates = {updates}
checkpoint_every = 2
check_every = 2
check_episodes = 6

[[stages]]
name = "near"
ball = "range:0.1,0.3"
end = {{ updates = 3 }}
rewards = {{ dtr = 1.0, st = 0.5 }}

[[stages]]
name = "all"
ball = "full"
rewards = {{ dtr = 1.0, st = 0.5, v = 0.1 }}
"#
    );
    Experiment::parse(&source, std::path::Path::new("toy.toml")).unwrap()
}

/// A test's scratch directory; removed on drop, so a test that panics leaves nothing in
/// the temp dir either (only a killed test process does).
pub struct ScratchDir(std::path::PathBuf);

impl std::ops::Deref for ScratchDir {
    type Target = std::path::Path;

    fn deref(&self) -> &std::path::Path {
        &self.0
    }
}

impl Drop for ScratchDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// A fresh, empty directory under the system temp dir.
pub fn scratch_dir(name: &str) -> ScratchDir {
    let dir = std::env::temp_dir().join(format!("rally-trainer-{name}-{}", std::process::id()));
    // A killed run with a reused pid may have left one behind.
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    ScratchDir(dir)
}
