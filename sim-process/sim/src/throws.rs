//! Ball throws by the paper's method: sample the start position, the target
//! landing point on the robot's half and the initial vertical speed, solve
//! for the horizontal velocity, and accept only throws with vy in the
//! configured range that clear the net.

use std::fmt;
use std::str::FromStr;

use glam::{DVec2, DVec3};
use rand::RngExt;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::ball::{BallState, Flight};
use crate::config::{ConfigError, SimConfig};
use crate::table::{NET_HEIGHT, TABLE_HALF_LENGTH, TABLE_HALF_WIDTH, over_table};

/// Rejection sampling gives up after this many consecutive rejected draws.
pub const MAX_THROW_ATTEMPTS: usize = 10_000;
/// Shooting iterations of the drag solver.
const SHOOTING_ITERATIONS: usize = 12;
/// The drag solver stops when the landing error is below this.
const SHOOTING_TOLERANCE: f64 = 1e-5;
/// Time step used to integrate a throw with drag.
const SHOOTING_DT: f64 = 0.0005;
/// A throw that has not landed after this long never will.
const MAX_FLIGHT_TIME: f64 = 5.0;

/// Where on the robot's half the throws land (the x of the landing point).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum BallDistribution {
    /// x1 in [-0.2, 0.7].
    Forehand,
    /// x1 in [-0.7, 0.2]: the forehand distribution mirrored in the centre line, the half a
    /// backhand sub-policy trains on (not one of the paper's distributions).
    Backhand,
    /// x1 in [-0.7, 0.7].
    Full,
    /// x1 in [-outer, -inner] U [inner, outer].
    Range {
        /// Smallest |x1| (m), >= 0.
        inner: f64,
        /// Largest |x1| (m), at most the table's half width (0.7625).
        outer: f64,
    },
}

impl BallDistribution {
    /// Draws the landing x.
    fn sample_x(&self, rng: &mut ChaCha8Rng) -> f64 {
        match *self {
            BallDistribution::Forehand => rng.random_range(-0.2..=0.7),
            BallDistribution::Backhand => rng.random_range(-0.7..=0.2),
            BallDistribution::Full => rng.random_range(-0.7..=0.7),
            BallDistribution::Range { inner, outer } => {
                let magnitude = rng.random_range(inner..=outer);
                if rng.random_bool(0.5) {
                    magnitude
                } else {
                    -magnitude
                }
            }
        }
    }

    /// A range needs 0 <= inner < outer <= the table's half width.
    pub fn validate(&self) -> Result<(), DistributionError> {
        match *self {
            BallDistribution::Range { inner, outer }
                if !(0.0 <= inner && inner < outer && outer <= TABLE_HALF_WIDTH) =>
            {
                Err(DistributionError::RangeOutOfBounds { inner, outer })
            }
            _ => Ok(()),
        }
    }

    /// Whether the paper starts this distribution from the forehand pose.
    pub fn is_forehand(&self) -> bool {
        matches!(self, BallDistribution::Forehand)
    }

    /// Whether this distribution starts from the backhand pose (the forehand's mirror).
    pub fn is_backhand(&self) -> bool {
        matches!(self, BallDistribution::Backhand)
    }
}

/// Why a distribution string was refused.
#[derive(Clone, Debug, PartialEq)]
pub enum DistributionError {
    /// The text is not a distribution's name nor `range:A,B`.
    Unknown(String),
    /// The text is `range:` but not followed by two comma-separated numbers.
    MalformedRange(String),
    /// Needs 0 <= a < b <= the table's half width.
    RangeOutOfBounds {
        /// Inner bound given (m).
        inner: f64,
        /// Outer bound given (m).
        outer: f64,
    },
}

impl fmt::Display for DistributionError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DistributionError::Unknown(text) => write!(
                f,
                "unknown ball distribution {text:?} (expected forehand, backhand, full or range:A,B)"
            ),
            DistributionError::MalformedRange(text) => write!(
                f,
                "malformed ball range {text:?} (expected range:A,B with two numbers)"
            ),
            DistributionError::RangeOutOfBounds { inner, outer } => write!(
                f,
                "ball range ({inner}, {outer}) must satisfy 0 <= A < B <= {TABLE_HALF_WIDTH}"
            ),
        }
    }
}

impl std::error::Error for DistributionError {}

impl FromStr for BallDistribution {
    type Err = DistributionError;

    fn from_str(text: &str) -> Result<Self, Self::Err> {
        match text {
            "forehand" => return Ok(BallDistribution::Forehand),
            "backhand" => return Ok(BallDistribution::Backhand),
            "full" => return Ok(BallDistribution::Full),
            _ => {}
        }
        let Some(bounds) = text.strip_prefix("range:") else {
            return Err(DistributionError::Unknown(text.to_string()));
        };
        let malformed = || DistributionError::MalformedRange(text.to_string());
        let (inner, outer) = bounds.split_once(',').ok_or_else(malformed)?;
        let inner: f64 = inner.trim().parse().map_err(|_| malformed())?;
        let outer: f64 = outer.trim().parse().map_err(|_| malformed())?;
        let distribution = BallDistribution::Range { inner, outer };
        distribution.validate()?;
        Ok(distribution)
    }
}

impl fmt::Display for BallDistribution {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            BallDistribution::Forehand => write!(f, "forehand"),
            BallDistribution::Backhand => write!(f, "backhand"),
            BallDistribution::Full => write!(f, "full"),
            BallDistribution::Range { inner, outer } => write!(f, "range:{inner},{outer}"),
        }
    }
}

impl Serialize for BallDistribution {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        serializer.collect_str(self)
    }
}

impl<'de> Deserialize<'de> for BallDistribution {
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        let text = String::deserialize(deserializer)?;
        text.parse().map_err(serde::de::Error::custom)
    }
}

/// Ranges of the throw parameters the paper does not give (Rally's choice,
/// docs/SIMULATOR.md), and the acceptance rule.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ThrowRanges {
    /// Start x of the ball centre (m, [low, high], uniform).
    pub x0: [f64; 2],
    /// Start y of the ball centre (m, [low, high], uniform): behind the net on the opponent's side.
    pub y0: [f64; 2],
    /// Start height of the ball centre above the playing surface.
    pub z0: [f64; 2],
    /// Target landing y on the robot's half (m, [low, high], uniform).
    pub y1: [f64; 2],
    /// Initial vertical speed (m/s, [low, high], uniform; positive is up).
    pub vz: [f64; 2],
    /// Accepted initial vy (the paper: [-8.5, -3.5]).
    pub vy: [f64; 2],
    /// How far above net top + radius the ball centre must pass.
    pub net_margin: f64,
}

impl Default for ThrowRanges {
    fn default() -> Self {
        ThrowRanges {
            x0: [-0.6, 0.6],
            y0: [1.2, 1.6],
            z0: [0.1, 0.4],
            y1: [-1.2, -0.3],
            vz: [-1.0, 2.0],
            vy: [-8.5, -3.5],
            net_margin: 0.01,
        }
    }
}

impl ThrowRanges {
    /// Checks every range is non-empty with a finite width and `net_margin` is finite and >= 0.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let ranges = [
            ("throw_ranges.x0", self.x0),
            ("throw_ranges.y0", self.y0),
            ("throw_ranges.z0", self.z0),
            ("throw_ranges.y1", self.y1),
            ("throw_ranges.vz", self.vz),
            ("throw_ranges.vy", self.vy),
        ];
        for (field, [low, high]) in ranges {
            // A finite width keeps the uniform draws well defined.
            if !(low < high && (high - low).is_finite()) {
                return Err(ConfigError::EmptyRange { field, low, high });
            }
        }
        if !(self.net_margin.is_finite() && self.net_margin >= 0.0) {
            return Err(ConfigError::Negative {
                field: "throw_ranges.net_margin",
                value: self.net_margin,
            });
        }
        Ok(())
    }
}

/// One throw: the ball's initial state and where its centre first touches
/// the table (z = ball radius).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Throw {
    /// Initial ball centre (m, table frame).
    pub position: DVec3,
    /// Initial ball velocity (m/s, table frame).
    pub velocity: DVec3,
    /// Where the ball centre first comes down to z = ball radius (m, table frame).
    pub target: DVec3,
}

/// Why no throw could be produced.
#[derive(Clone, Debug, PartialEq)]
pub enum ThrowError {
    /// The configuration was refused.
    InvalidConfig(ConfigError),
    /// A value that must be finite is not.
    NotFinite {
        /// Which value: `position`, `velocity` or `throw parameter`.
        what: &'static str,
    },
    /// The ball starts at or below the table surface.
    StartsTooLow {
        /// Start height of the ball centre (m).
        z: f64,
    },
    /// The ball's path never touches the table top.
    NeverReachesTable,
    /// No velocity lands the ball on the target (e.g. the target is behind
    /// the start in a way no vz can reach).
    Unsolvable,
    /// Every one of MAX_THROW_ATTEMPTS draws was rejected.
    NoAcceptedThrow {
        /// Draws made before giving up.
        attempts: usize,
    },
}

impl fmt::Display for ThrowError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ThrowError::InvalidConfig(error) => write!(f, "{error}"),
            ThrowError::NotFinite { what } => write!(f, "throw: {what} is not a finite number"),
            ThrowError::StartsTooLow { z } => write!(
                f,
                "throw: the ball starts at z = {z}, at or below the table surface plus its radius"
            ),
            ThrowError::NeverReachesTable => {
                write!(f, "throw: the ball's path never touches the table top")
            }
            ThrowError::Unsolvable => write!(f, "throw: no velocity lands the ball on the target"),
            ThrowError::NoAcceptedThrow { attempts } => write!(
                f,
                "throw: no acceptable throw in {attempts} draws (vy range or net clearance never met)"
            ),
        }
    }
}

impl std::error::Error for ThrowError {}

fn flight_of(config: &SimConfig) -> Flight {
    Flight::new(config.gravity, config.drag_constant(), SHOOTING_DT, 1)
}

/// Integrates a free flight (no robot) until the ball centre falls to the
/// table level or below the floor; returns the first point at z = radius if
/// it is over the table, and the ball height when crossing y = 0.
fn landing(config: &SimConfig, start: BallState) -> (Option<DVec3>, Option<f64>) {
    let flight = flight_of(config);
    let radius = config.ball_radius;
    let mut state = start;
    let mut elapsed = 0.0;
    let mut net_height = None;
    while elapsed < MAX_FLIGHT_TIME {
        let step = flight.segment(SHOOTING_DT);
        if net_height.is_none()
            && let Some(tau) = flight.y_crossing(state, step, 0.0)
        {
            net_height = Some(flight.advance(state, tau).position.z);
        }
        if let Some(tau) = flight.descending_crossing(state, step, radius) {
            let point = flight.advance(state, tau).position;
            return (over_table(point).then_some(point), net_height);
        }
        state = flight.advance(state, step);
        elapsed += step;
        if state.position.z < radius - 1.0 {
            break;
        }
    }
    (None, net_height)
}

impl Throw {
    /// A throw given by its initial state; the target is where it first
    /// touches the table.
    pub fn from_state(
        config: &SimConfig,
        position: DVec3,
        velocity: DVec3,
    ) -> Result<Throw, ThrowError> {
        config.validate().map_err(ThrowError::InvalidConfig)?;
        if !position.is_finite() {
            return Err(ThrowError::NotFinite { what: "position" });
        }
        if !velocity.is_finite() {
            return Err(ThrowError::NotFinite { what: "velocity" });
        }
        if position.z <= config.ball_radius && over_table(position) {
            return Err(ThrowError::StartsTooLow { z: position.z });
        }
        let target = match flight_of(config) {
            Flight::Vacuum { gravity } => {
                let state = BallState { position, velocity };
                Flight::Vacuum { gravity }
                    .descending_crossing(state, f64::INFINITY, config.ball_radius)
                    .map(|tau| Flight::Vacuum { gravity }.advance(state, tau).position)
                    .filter(|point| over_table(*point))
            }
            Flight::Drag { .. } => landing(config, BallState { position, velocity }).0,
        };
        let target = target.ok_or(ThrowError::NeverReachesTable)?;
        Ok(Throw {
            position,
            velocity,
            target,
        })
    }

    /// Solves for (vx, vy) so that a ball starting at `position` with
    /// vertical speed `vz` first touches the table with its centre at
    /// `target` (z = ball radius).
    pub fn solve(
        config: &SimConfig,
        position: DVec3,
        target: DVec2,
        vz: f64,
    ) -> Result<Throw, ThrowError> {
        if !position.is_finite() || !target.is_finite() || !vz.is_finite() {
            return Err(ThrowError::NotFinite {
                what: "throw parameter",
            });
        }
        let radius = config.ball_radius;
        let height = position.z - radius;
        if height <= 0.0 {
            return Err(ThrowError::StartsTooLow { z: position.z });
        }
        let g = config.gravity;
        // Time at which z = radius on the way down (vacuum).
        let flight_time = (vz + (vz * vz + 2.0 * g * height).sqrt()) / g;
        let mut horizontal = (target - position.truncate()) / flight_time;
        let target3 = target.extend(radius);
        if config.drag.enabled {
            // Shooting: Newton on the landing point with a finite-difference
            // Jacobian, started from the vacuum solution.
            let land = |h: DVec2| {
                landing(
                    config,
                    BallState {
                        position,
                        velocity: h.extend(vz),
                    },
                )
                .0
                .map(|p| p.truncate())
            };
            let mut converged = false;
            for _ in 0..SHOOTING_ITERATIONS {
                let Some(point) = land(horizontal) else {
                    return Err(ThrowError::Unsolvable);
                };
                let error = target - point;
                if error.length() < SHOOTING_TOLERANCE {
                    converged = true;
                    break;
                }
                let delta = 1e-4;
                let (Some(px), Some(py)) = (
                    land(horizontal + DVec2::new(delta, 0.0)),
                    land(horizontal + DVec2::new(0.0, delta)),
                ) else {
                    return Err(ThrowError::Unsolvable);
                };
                let jacobian = glam::DMat2::from_cols((px - point) / delta, (py - point) / delta);
                if jacobian.determinant().abs() < 1e-12 {
                    return Err(ThrowError::Unsolvable);
                }
                horizontal += jacobian.inverse() * error;
            }
            if !converged {
                return Err(ThrowError::Unsolvable);
            }
        }
        Ok(Throw {
            position,
            velocity: horizontal.extend(vz),
            target: target3,
        })
    }

    /// The paper's acceptance rule plus net clearance: vy in range and the
    /// centre passes y = 0 above net top + radius + margin.
    pub fn is_acceptable(&self, config: &SimConfig) -> bool {
        let [low, high] = config.throw_ranges.vy;
        if !(low..=high).contains(&self.velocity.y) {
            return false;
        }
        let clearance = NET_HEIGHT + config.ball_radius + config.throw_ranges.net_margin;
        let height_at_net = match flight_of(config) {
            Flight::Vacuum { gravity } => {
                let t = -self.position.y / self.velocity.y;
                (t >= 0.0).then_some(self.position.z + self.velocity.z * t - 0.5 * gravity * t * t)
            }
            Flight::Drag { .. } => {
                landing(
                    config,
                    BallState {
                        position: self.position,
                        velocity: self.velocity,
                    },
                )
                .1
            }
        };
        height_at_net.is_some_and(|z| z >= clearance)
            && self.target.y < 0.0
            && self.target.y >= -TABLE_HALF_LENGTH
    }
}

/// Draws accepted throws of one distribution, deterministically from the
/// generator it is given.
#[derive(Clone, Debug)]
pub struct ThrowSampler {
    config: SimConfig,
    distribution: BallDistribution,
}

impl ThrowSampler {
    /// A sampler of `distribution` throws under `config`, both validated first.
    pub fn new(
        config: &SimConfig,
        distribution: BallDistribution,
    ) -> Result<ThrowSampler, ConfigError> {
        config.validate()?;
        distribution
            .validate()
            .map_err(ConfigError::InvalidDistribution)?;
        Ok(ThrowSampler {
            config: config.clone(),
            distribution,
        })
    }

    /// The landing-x distribution it draws from.
    pub fn distribution(&self) -> BallDistribution {
        self.distribution
    }

    /// Next accepted throw; rejected draws are redrawn.
    pub fn sample(&self, rng: &mut ChaCha8Rng) -> Result<Throw, ThrowError> {
        let ranges = &self.config.throw_ranges;
        let draw = |rng: &mut ChaCha8Rng, [low, high]: [f64; 2]| rng.random_range(low..=high);
        for _ in 0..MAX_THROW_ATTEMPTS {
            let position = DVec3::new(
                draw(rng, ranges.x0),
                draw(rng, ranges.y0),
                draw(rng, ranges.z0),
            );
            let target = DVec2::new(self.distribution.sample_x(rng), draw(rng, ranges.y1));
            let vz = draw(rng, ranges.vz);
            match Throw::solve(&self.config, position, target, vz) {
                Ok(throw) if throw.is_acceptable(&self.config) => return Ok(throw),
                Ok(_) | Err(ThrowError::Unsolvable) | Err(ThrowError::StartsTooLow { .. }) => {}
                Err(error) => return Err(error),
            }
        }
        Err(ThrowError::NoAcceptedThrow {
            attempts: MAX_THROW_ATTEMPTS,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn distribution_strings_round_trip_and_bad_ones_are_named() {
        for text in ["forehand", "backhand", "full", "range:0.3,0.7"] {
            let parsed: BallDistribution = text.parse().unwrap();
            assert_eq!(parsed.to_string(), text);
        }
        assert!(matches!(
            "backhands".parse::<BallDistribution>(),
            Err(DistributionError::Unknown(_))
        ));
        assert!(matches!(
            "range:0.3".parse::<BallDistribution>(),
            Err(DistributionError::MalformedRange(_))
        ));
        assert!(matches!(
            "range:0.5,0.3".parse::<BallDistribution>(),
            Err(DistributionError::RangeOutOfBounds { .. })
        ));
        assert!(matches!(
            "range:0.5,1.5".parse::<BallDistribution>(),
            Err(DistributionError::RangeOutOfBounds { .. })
        ));
    }

    #[test]
    fn a_throw_away_from_the_table_never_reaches_it() {
        let config = SimConfig::default();
        let away = Throw::from_state(
            &config,
            DVec3::new(0.0, 1.4, 0.3),
            DVec3::new(0.0, 6.0, 1.0),
        );
        assert_eq!(away, Err(ThrowError::NeverReachesTable));
    }
}
