//! A run directory's checkpoint: the ES state and the curriculum position as JSON (exact:
//! floats round-trip bit for bit), plus the policy blob for anything that wants to play it.
//!
//! No random generator state is stored because none persists: every stream is derived
//! from (run seed, update, ...) when it is needed, so the update counter is the RNG state.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::es::EsState;
use crate::replay::ReplayBuffer;

/// Version of the checkpoint JSON this trainer writes and reads; `load` rejects any other.
pub const CHECKPOINT_FORMAT: u32 = 1;

/// The best unperturbed policy of the current stage so far, by the periodic check.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BestPolicy {
    /// The update at which the check found it.
    pub update: u64,
    /// The curriculum stage it was found in (0-based).
    pub stage: usize,
    /// Its check success rate, fraction in [0, 1].
    pub check_success: f64,
    /// Its check hit rate, fraction in [0, 1].
    pub check_hit: f64,
    /// Content hash (hex) of RUN/best.safetensors.
    pub hash: String,
}

/// An ES run's resumable state, `RUN/checkpoints/latest.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Checkpoint {
    /// [`CHECKPOINT_FORMAT`] at writing.
    pub format: u32,
    /// The experiment's `name` when the checkpoint was written.
    pub experiment_name: String,
    /// The run seed every random stream derives from.
    pub seed: u64,
    /// Parameters, optimizer state, update counter and observation statistics.
    pub es: EsState,
    /// Current curriculum stage and the update at which it started.
    pub stage: usize,
    /// The update at which the current stage started.
    pub stage_start_update: u64,
    /// Training episodes so far.
    pub episodes: u64,
    /// Wall time so far over all sessions, seconds.
    pub wall_s: f64,
    /// The best policy of the current stage, `None` before the first check.
    pub best: Option<BestPolicy>,
    /// The robot model the run trains on (`SimConfig::robot_model`). Absent in checkpoints
    /// of the first releases, whose robot was kinematic with no ball-arm contact.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub robot_model: Option<String>,
    /// Missed-throw replay seeds of the current stage (absent when the stage has none).
    #[serde(default, skip_serializing_if = "ReplayBuffer::is_empty")]
    pub replay: ReplayBuffer,
}

/// Why a checkpoint could not be written or read; names the file.
#[derive(Debug)]
pub enum CheckpointError {
    /// Reading, writing or renaming failed.
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying I/O error.
        error: std::io::Error,
    },
    /// The file is not a checkpoint of this format (bad JSON or another `format`).
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        message: String,
    },
}

impl std::fmt::Display for CheckpointError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            CheckpointError::Io { path, error } => write!(f, "{}: {error}", path.display()),
            CheckpointError::Format { path, message } => {
                write!(f, "{}: not a usable checkpoint: {message}", path.display())
            }
        }
    }
}

impl std::error::Error for CheckpointError {}

/// Writes `bytes` next to `path` and renames into place, so a crash mid-write never
/// leaves a torn checkpoint.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> Result<(), CheckpointError> {
    let io = |error| CheckpointError::Io {
        path: path.to_owned(),
        error,
    };
    let temporary = path.with_extension("tmp");
    std::fs::write(&temporary, bytes).map_err(io)?;
    std::fs::rename(&temporary, path).map_err(io)
}

impl Checkpoint {
    /// Writes the checkpoint as JSON to `path`, atomically ([`write_atomically`]).
    pub fn save(&self, path: &Path) -> Result<(), CheckpointError> {
        let text = serde_json::to_string(self).expect("a checkpoint always serializes");
        write_atomically(path, text.as_bytes())
    }

    /// Reads a checkpoint from `path`, rejecting another [`CHECKPOINT_FORMAT`].
    pub fn load(path: &Path) -> Result<Checkpoint, CheckpointError> {
        let text = std::fs::read_to_string(path).map_err(|error| CheckpointError::Io {
            path: path.to_owned(),
            error,
        })?;
        let checkpoint: Checkpoint =
            serde_json::from_str(&text).map_err(|e| CheckpointError::Format {
                path: path.to_owned(),
                message: e.to_string(),
            })?;
        if checkpoint.format != CHECKPOINT_FORMAT {
            return Err(CheckpointError::Format {
                path: path.to_owned(),
                message: format!(
                    "format {} (this trainer reads {CHECKPOINT_FORMAT})",
                    checkpoint.format
                ),
            });
        }
        Ok(checkpoint)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::es::OptimizerState;
    use rally_policy::ObsStats;

    #[test]
    fn checkpoints_round_trip_bit_exactly() {
        let mut obs_stats = ObsStats::default();
        obs_stats
            .push(&std::array::from_fn(|i| (i as f64).sin() / 3.0))
            .unwrap();
        obs_stats
            .push(&std::array::from_fn(|i| (i as f64).cos() * 1e-7))
            .unwrap();
        let checkpoint = Checkpoint {
            format: CHECKPOINT_FORMAT,
            experiment_name: "x".into(),
            seed: u64::MAX,
            es: EsState {
                theta: vec![0.1, -1.0 / 3.0, f32::MIN_POSITIVE, 1e-38],
                optimizer: OptimizerState::Adam {
                    steps: 7,
                    first_moment: vec![1.0 / 7.0, -2.0f64.sqrt(), 5e-324, 0.0],
                    second_moment: vec![std::f64::consts::PI, 1e300, 1e-300, 3.0],
                },
                update: 7,
                obs_stats,
            },
            stage: 1,
            stage_start_update: 3,
            episodes: 1234,
            wall_s: 12.345678901234567,
            best: Some(BestPolicy {
                update: 5,
                stage: 1,
                check_success: 0.123456789,
                check_hit: 0.9,
                hash: "ab".into(),
            }),
            robot_model: Some("motor servo; ball-arm contact on".into()),
            replay: crate::replay::ReplayBuffer {
                seeds: vec![u64::MAX >> 1, 3, 0x7FFF_0000_1234_5678],
                next: 1,
            },
        };
        let path = std::env::temp_dir().join(format!("rally-ckpt-{}.json", std::process::id()));
        checkpoint.save(&path).unwrap();
        let loaded = Checkpoint::load(&path).unwrap();
        assert_eq!(loaded, checkpoint);
        let bits = |s: &EsState| match &s.optimizer {
            OptimizerState::Adam { first_moment, .. } => {
                first_moment.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
            }
            OptimizerState::Sgd => vec![],
        };
        assert_eq!(bits(&loaded.es), bits(&checkpoint.es));
        let stats_bits = |s: &EsState| {
            let stats = &s.obs_stats;
            let words = stats.mean().iter().chain(stats.m2()).map(|v| v.to_bits());
            (stats.count(), words.collect::<Vec<_>>())
        };
        assert_eq!(stats_bits(&loaded.es), stats_bits(&checkpoint.es));
        std::fs::write(&path, "{\"format\": 99}").unwrap();
        assert!(Checkpoint::load(&path).is_err());
        std::fs::remove_file(&path).unwrap();
    }
}
