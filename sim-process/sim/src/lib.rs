//! Rally's simulated table-tennis world (`rally_sim`).
//!
//! Data flows world -> observation -> (policy, elsewhere) -> command ->
//! world: [`World`] owns the ball, the robot and every per-episode buffer;
//! [`World::step`] takes the 8 joint velocities of the command contract
//! (`rally_contract::robot`) and returns the next [`Observation`].
//!
//! The ball flies in closed form between contacts (no drag, no spin: the
//! paper's model) and every contact is solved inside the control step, so
//! a step costs a few microseconds instead of a rigid-body pipeline's ten
//! physics substeps (docs/SIMULATOR.md has the figures).

pub mod ball;
pub mod bench;
pub mod collision;
pub mod command;
pub mod config;
pub mod contact;
pub mod disturbance;
pub mod kinematics;
pub mod motor;
pub mod paddle;
pub mod table;
pub mod throws;
pub mod world;

pub use ball::BallState;
pub use collision::CollisionFlags;
pub use config::{ConfigError, Disturbances, DragConfig, InitialPose, PosePerturbation, SimConfig};
pub use motor::{MotorConfig, MotorConfigError, MotorModel, Servo, StepMotion};
pub use throws::{
    BallDistribution, DistributionError, Throw, ThrowError, ThrowRanges, ThrowSampler,
};
pub use world::{
    BallEvent, EpisodeRecord, Observation, ReturnRules, StepEvents, StepResult, Termination, World,
    WorldError,
};
