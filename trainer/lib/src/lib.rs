//! Evolution strategies, rewards, curricula and evaluation for Rally's policies.
//!
//! The data flows world -> episode record -> rewards -> returns -> ES update -> policy
//! parameters; modules follow that order.

pub mod bench;
pub mod checkpoint;
pub mod config;
pub mod distributed;
pub mod es;
pub mod eval;
pub mod export;
pub mod metrics_log;
pub mod plot;
pub mod ppo;
pub mod replay;
pub mod rewards;
pub mod rollout;
pub mod seeds;
pub mod sim_env;
pub mod smoothness;
pub mod stroke;
pub mod suite;
pub mod trace;
pub mod train;

pub use rally_contract::robot::OBS_LEN;
