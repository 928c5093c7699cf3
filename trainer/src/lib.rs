//! Evolution strategies, rewards, curricula and evaluation for Rally's policies.
//!
//! The data flows world -> episode record -> rewards -> returns -> ES update -> policy
//! parameters; modules follow that order.

pub mod es;
pub mod obs_stats;
pub mod seeds;

/// Observation length: 8 joint positions and the ball position.
pub const OBS_LEN: usize = 11;
