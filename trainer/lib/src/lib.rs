//! Evolution strategies, rewards, curricula and evaluation for Rally's policies.
//!
//! The data flows world -> episode record -> rewards -> returns -> ES update -> policy
//! parameters; modules follow that order.

/// `trainer bench`: rollout throughput of a fixed policy.
pub mod bench;
/// Run checkpoints of ES runs (JSON) and their atomic writing.
pub mod checkpoint;
/// Experiment files (TOML): the configuration of a training run.
pub mod config;
/// Rollouts spread over MPI ranks.
pub mod distributed;
/// Evolution strategies: perturbations, gradient estimate and optimizers.
pub mod es;
/// Evaluation of a fixed policy on the paper's columns.
pub mod eval;
/// Whole episodes as CSV, one row per control step (`trainer rollout`).
pub mod export;
/// The per-update metrics log (metrics.jsonl).
pub mod metrics_log;
/// Training curves to SVG.
pub mod plot;
/// Proximal policy optimization, the gradient-based baseline.
pub mod ppo;
/// Missed-throw replay of hard throws.
pub mod replay;
/// The paper's reward terms and their weights and thresholds.
pub mod rewards;
/// Episodes run by worker threads over environments.
pub mod rollout;
/// Derivation of every random stream from the run seed.
pub mod seeds;
/// The simulator as a training environment.
pub mod sim_env;
/// Velocity, acceleration and jerk figures of joint motion.
pub mod smoothness;
/// Forehand or backhand: the stroke of a hit.
pub mod stroke;
/// `trainer suite`: experiment folders run to the end and tabulated beside the paper.
pub mod suite;
/// The per-step data of one episode that rewards and metrics read.
pub mod trace;
/// The ES training loop of one run: checkpoints, checks, curriculum.
pub mod train;
/// Rollout episodes as a page to watch in 3-D (`trainer rollout --view-html`).
pub mod view;

pub use rally_contract::Observation;
pub use rally_contract::robot::OBS_LEN;
