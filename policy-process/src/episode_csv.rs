//! CSV in and out of `policy-process infer`: one episode of observations in,
//! one row of actions per observation out.

use std::fmt;
use std::io::Write;
use std::path::Path;

use rally_policy::robot::{JOINT_COUNT, OBS_LEN};

/// Why the observation file was refused.
#[derive(Debug, PartialEq)]
pub enum CsvError {
    Io {
        path: String,
        message: String,
    },
    Empty {
        path: String,
    },
    WrongFieldCount {
        line: usize,
        found: usize,
    },
    NotANumber {
        line: usize,
        field: usize,
        text: String,
    },
    NonFinite {
        line: usize,
        field: usize,
    },
}

impl fmt::Display for CsvError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Io { path, message } => write!(f, "cannot read {path}: {message}"),
            Self::Empty { path } => write!(f, "{path} holds no observation rows"),
            Self::WrongFieldCount { line, found } => write!(
                f,
                "input line {line} has {found} fields, expected {OBS_LEN} (8 joints, ball x y z)"
            ),
            Self::NotANumber { line, field, text } => {
                write!(
                    f,
                    "input line {line} field {field}: `{text}` is not a number"
                )
            }
            Self::NonFinite { line, field } => {
                write!(f, "input line {line} field {field} is not finite")
            }
        }
    }
}

/// Observations with their 1-based line numbers, in file order. The first
/// non-blank line is a header when none of its fields is a number; blank lines are skipped.
pub fn read_observations(path: &Path) -> Result<Vec<(usize, [f32; OBS_LEN])>, CsvError> {
    let shown = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|e| CsvError::Io {
        path: shown.clone(),
        message: e.to_string(),
    })?;
    let mut rows = Vec::new();
    let mut seen_first_line = false;
    for (index, raw) in text.lines().enumerate() {
        let line = index + 1;
        if raw.trim().is_empty() {
            continue;
        }
        let fields: Vec<&str> = raw.split(',').map(str::trim).collect();
        if !seen_first_line {
            seen_first_line = true;
            if fields.iter().all(|field| field.parse::<f32>().is_err()) {
                continue;
            }
        }
        if fields.len() != OBS_LEN {
            return Err(CsvError::WrongFieldCount {
                line,
                found: fields.len(),
            });
        }
        let mut observation = [0.0f32; OBS_LEN];
        for (field, (value, text)) in observation.iter_mut().zip(&fields).enumerate() {
            *value = text.parse().map_err(|_| CsvError::NotANumber {
                line,
                field: field + 1,
                text: text.to_string(),
            })?;
            if !value.is_finite() {
                return Err(CsvError::NonFinite {
                    line,
                    field: field + 1,
                });
            }
        }
        rows.push((line, observation));
    }
    if rows.is_empty() {
        return Err(CsvError::Empty { path: shown });
    }
    Ok(rows)
}

/// A header line, then one row per step; values printed exactly (shortest
/// representation that reads back to the same f32).
pub fn write_actions(out: &mut impl Write, actions: &[[f32; JOINT_COUNT]]) -> std::io::Result<()> {
    writeln!(out, "a_x,a_y,a_j1,a_j2,a_j3,a_j4,a_j5,a_j6")?;
    for row in actions {
        let line: Vec<String> = row.iter().map(f32::to_string).collect();
        writeln!(out, "{}", line.join(","))?;
    }
    Ok(())
}
