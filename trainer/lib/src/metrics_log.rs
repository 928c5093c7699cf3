//! The per-update metrics log of a run: one JSON object per line (metrics.jsonl).

use std::fs::{File, OpenOptions};
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

/// One line of metrics.jsonl. Rates are fractions in [0, 1].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UpdateMetrics {
    /// Updates done after this one (1 for the first).
    pub update: u64,
    /// Curriculum stage index.
    pub stage: usize,
    /// Training episodes so far, over the whole run.
    pub episodes: u64,
    /// Wall time of the run so far, seconds (summed over resumed sessions).
    pub wall_s: f64,
    /// Training episodes per second during this update.
    pub episodes_per_s: f64,
    /// Mean return, success and hit rate over this update's perturbed rollouts.
    pub mean_return: f64,
    /// Success rate over this update's perturbed rollouts.
    pub success: f64,
    /// Hit rate over this update's perturbed rollouts.
    pub hit: f64,
    /// Episodes of this update that the simulator ended with an invalid ball state.
    #[serde(default)]
    pub invalid_episodes: u64,
    /// The periodic check of the unperturbed policy, on updates where it ran.
    #[serde(default)]
    pub check_success: Option<f64>,
    /// Hit rate of the periodic check, on updates where it ran.
    #[serde(default)]
    pub check_hit: Option<f64>,
    /// Content hash (hex) of the best policy saved so far.
    #[serde(default)]
    pub best_hash: Option<String>,
    /// With missed-throw replay: this update's replayed episodes (left out of the rates
    /// above) and the seeds in the buffer after it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub replayed: Option<u64>,
    /// Seeds in the replay buffer after this update.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub replay_seeds: Option<u64>,
    /// PPO runs: losses, throughput and the like of this update.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ppo: Option<crate::ppo::PpoMetrics>,
}

/// Why the metrics log could not be read or written; names the file.
#[derive(Debug)]
pub enum MetricsLogError {
    /// Opening, reading or writing failed.
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying I/O error.
        error: std::io::Error,
    },
    /// A line is not an [`UpdateMetrics`] object.
    BadLine {
        /// The file.
        path: PathBuf,
        /// Its 1-based line number.
        line: usize,
        /// The parse error.
        message: String,
    },
}

impl std::fmt::Display for MetricsLogError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            MetricsLogError::Io { path, error } => write!(f, "{}: {error}", path.display()),
            MetricsLogError::BadLine {
                path,
                line,
                message,
            } => write!(f, "{}: line {line}: {message}", path.display()),
        }
    }
}

impl std::error::Error for MetricsLogError {}

/// Appends lines, flushing each so a killed run keeps everything up to its last update.
pub struct MetricsLog {
    path: PathBuf,
    file: File,
}

impl MetricsLog {
    /// Opens for appending, first dropping lines of updates after `keep_through` (a resumed
    /// run re-does the updates after its checkpoint, so their old lines must go).
    pub fn open(path: &Path, keep_through: u64) -> Result<MetricsLog, MetricsLogError> {
        let io = |error| MetricsLogError::Io {
            path: path.to_owned(),
            error,
        };
        if path.exists() {
            let kept: Vec<UpdateMetrics> = read_metrics(path)?
                .into_iter()
                .filter(|m| m.update <= keep_through)
                .collect();
            let mut text = String::new();
            for m in &kept {
                text.push_str(&serde_json::to_string(m).expect("metrics serialize"));
                text.push('\n');
            }
            std::fs::write(path, text).map_err(io)?;
        }
        let file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .map_err(io)?;
        Ok(MetricsLog {
            path: path.to_owned(),
            file,
        })
    }

    /// Writes `metrics` as one line and flushes it.
    pub fn append(&mut self, metrics: &UpdateMetrics) -> Result<(), MetricsLogError> {
        let mut line = serde_json::to_string(metrics).expect("metrics serialize");
        line.push('\n');
        self.file
            .write_all(line.as_bytes())
            .and_then(|()| self.file.flush())
            .map_err(|error| MetricsLogError::Io {
                path: self.path.clone(),
                error,
            })
    }
}

/// Every update's metrics in `path`, in file order; blank lines are skipped.
pub fn read_metrics(path: &Path) -> Result<Vec<UpdateMetrics>, MetricsLogError> {
    let file = File::open(path).map_err(|error| MetricsLogError::Io {
        path: path.to_owned(),
        error,
    })?;
    let mut out = Vec::new();
    for (index, line) in BufReader::new(file).lines().enumerate() {
        let line = line.map_err(|error| MetricsLogError::Io {
            path: path.to_owned(),
            error,
        })?;
        if line.trim().is_empty() {
            continue;
        }
        out.push(
            serde_json::from_str(&line).map_err(|e| MetricsLogError::BadLine {
                path: path.to_owned(),
                line: index + 1,
                message: e.to_string(),
            })?,
        );
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn metrics(update: u64) -> UpdateMetrics {
        UpdateMetrics {
            update,
            stage: 0,
            episodes: update * 10,
            wall_s: update as f64,
            episodes_per_s: 10.0,
            mean_return: 0.5,
            success: 0.25,
            hit: 0.75,
            invalid_episodes: 0,
            check_success: update.is_multiple_of(2).then_some(0.5),
            check_hit: None,
            best_hash: None,
            replayed: None,
            replay_seeds: None,
            ppo: None,
        }
    }

    #[test]
    fn lines_round_trip_and_resume_drops_later_updates() {
        let dir = std::env::temp_dir().join(format!("rally-metrics-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("metrics.jsonl");
        let _ = std::fs::remove_file(&path);
        let mut log = MetricsLog::open(&path, 0).unwrap();
        for u in 1..=4 {
            log.append(&metrics(u)).unwrap();
        }
        drop(log);
        assert_eq!(
            read_metrics(&path).unwrap(),
            (1..=4).map(metrics).collect::<Vec<_>>()
        );
        let mut log = MetricsLog::open(&path, 2).unwrap();
        log.append(&metrics(3)).unwrap();
        assert_eq!(
            read_metrics(&path).unwrap(),
            (1..=3).map(metrics).collect::<Vec<_>>()
        );
        std::fs::write(&path, "{\"update\": 1}\n").unwrap();
        let error = read_metrics(&path).unwrap_err().to_string();
        assert!(error.contains("line 1"), "{error}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
