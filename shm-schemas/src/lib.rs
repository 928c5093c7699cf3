//! Frames and the robot contract shared by the simulator and the policy.
//!
//! This crate depends on nothing of ours: it is the only place where the
//! simulator and the policy meet.
pub mod frames;
/// The robot contract, from `rally-contract` (which depends on nothing).
pub use rally_contract::{Observation, hash, robot, seeds};
