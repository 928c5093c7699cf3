//! Evolution strategies, rewards, curricula and evaluation for Rally's policies.
//!
//! The data flows world -> episode record -> rewards -> returns -> ES update -> policy
//! parameters; modules follow that order.

pub mod config;
pub mod es;
pub mod metrics_log;
pub mod obs_stats;
pub mod plot;
pub mod rewards;
pub mod seeds;
pub mod smoothness;
pub mod trace;

pub use shm_schemas::robot::OBS_LEN;
