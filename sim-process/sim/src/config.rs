//! Simulator configuration. `Default` is the paper's model: no drag, no
//! spin, no observation or action disturbances.

use serde::{Deserialize, Serialize};

use crate::motor::MotorConfig;
use crate::throws::{BallDistribution, ThrowRanges};

/// Longest observation or action delay, in control steps, that the
/// preallocated delay lines hold.
pub const MAX_DELAY_STEPS: usize = 31;

/// Most RK4 substeps per control step (1 kHz already integrates a ball
/// to well under a micrometre).
pub const MAX_DRAG_SUBSTEPS: usize = 1000;

/// Longest episode in control steps (1000 s): the record buffers are sized
/// by the time limit up front.
pub const MAX_TIME_LIMIT_STEPS: usize = 100_000;

/// Everything that defines a simulated world. All lengths in metres, times
/// in seconds, velocities in m/s.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimConfig {
    /// Gravitational acceleration (pointing down -z).
    pub gravity: f64,
    /// Ball radius (ITTF: 20 mm).
    pub ball_radius: f64,
    /// Ball mass (ITTF: 2.7 g); only drag depends on it.
    pub ball_mass: f64,
    /// Ratio of outgoing to incoming normal speed at a table bounce.
    pub table_restitution: f64,
    /// Factor applied to the horizontal velocity at a table bounce.
    pub table_tangential: f64,
    /// Ratio of outgoing to incoming normal speed relative to the paddle.
    pub paddle_restitution: f64,
    /// Factor applied to the tangential velocity relative to the paddle.
    pub paddle_tangential: f64,
    /// Ratio of outgoing to incoming speed across the net plane.
    pub net_restitution: f64,
    /// Whether the ball collides with the arm's links (off only to reproduce runs of the
    /// first releases, where it passed through them).
    pub ball_arm_contact: bool,
    /// Ratio of outgoing to incoming normal speed relative to an arm link (Rally's
    /// choice, docs/SIMULATOR.md); links are frictionless.
    pub arm_restitution: f64,
    /// How commanded joint velocities become motion (docs/SIMULATOR.md, "The motor model").
    pub motor: MotorConfig,
    /// Optional quadratic air drag (off by default, as in the paper).
    pub drag: DragConfig,
    /// Which throws `World::reset` samples.
    pub distribution: BallDistribution,
    /// Ranges of the throw parameters the paper leaves open.
    pub throw_ranges: ThrowRanges,
    /// Which pose each episode starts from.
    pub initial_pose: InitialPose,
    /// Half-widths of the uniform perturbation of the initial pose.
    pub pose_perturbation: PosePerturbation,
    /// Observation noise and delays (all off by default).
    pub disturbances: Disturbances,
    /// Episode time limit in control steps (also the capacity of the
    /// per-step record buffers).
    pub time_limit_steps: usize,
    /// Paddle-table distances are exact up to this and saturate at it. A consumer that only
    /// compares them with a smaller threshold (the trainer's PH penalty) may lower it: the
    /// closer the cap, the more configurations a bound settles without the edge search.
    pub paddle_table_distance_cap: f64,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            gravity: 9.81,
            ball_radius: 0.02,
            ball_mass: 0.0027,
            table_restitution: 0.88,
            table_tangential: 0.72,
            paddle_restitution: 0.78,
            paddle_tangential: 1.0,
            net_restitution: 0.2,
            ball_arm_contact: true,
            arm_restitution: 0.7,
            motor: MotorConfig::default(),
            drag: DragConfig::default(),
            distribution: BallDistribution::Full,
            throw_ranges: ThrowRanges::default(),
            initial_pose: InitialPose::ByDistribution,
            pose_perturbation: PosePerturbation::default(),
            disturbances: Disturbances::default(),
            time_limit_steps: 300,
            paddle_table_distance_cap: crate::collision::PADDLE_TABLE_DISTANCE_CAP,
        }
    }
}

/// Quadratic drag: a = g - k |v| v with k = rho * Cd * A / (2 m).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DragConfig {
    /// Whether the ball feels drag; off, it flies in closed form under gravity alone.
    pub enabled: bool,
    /// Drag coefficient of a sphere (physics.md: 0.47-0.50).
    pub drag_coefficient: f64,
    /// Air density in kg/m^3.
    pub air_density: f64,
    /// Integration substeps per control step (RK4).
    pub substeps: usize,
}

impl Default for DragConfig {
    fn default() -> Self {
        DragConfig {
            enabled: false,
            drag_coefficient: 0.47,
            air_density: 1.2,
            substeps: 10,
        }
    }
}

/// The pose each episode starts from (before perturbation).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum InitialPose {
    /// The forehand pose, the arm turned toward +x (`kinematics::FOREHAND_POSE`).
    Forehand,
    /// The forehand pose mirrored (`kinematics::BACKHAND_POSE`).
    Backhand,
    /// The central pose, the arm toward the table from behind its end line
    /// (`kinematics::CENTRAL_POSE`).
    Central,
    /// Explicit joint positions (clamped to the limits).
    Joints([f64; rally_contract::robot::JOINT_COUNT]),
    /// Forehand pose for the forehand distribution, central otherwise (the paper); the
    /// backhand pose for Rally's backhand distribution.
    ByDistribution,
}

/// Half-widths of the uniform initial-pose perturbation.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PosePerturbation {
    /// For the two linear axes, metres.
    pub linear: f64,
    /// For J1..J6, radians.
    pub angular: f64,
}

impl Default for PosePerturbation {
    fn default() -> Self {
        PosePerturbation {
            linear: 0.02,
            angular: 0.05,
        }
    }
}

/// The paper's optional disturbances. Delays are drawn uniformly from
/// 0..=max per episode; noise is uniform in [-ball_noise, ball_noise] on
/// each ball coordinate, fresh every step.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Disturbances {
    /// Half-width of the uniform noise added to each observed ball coordinate every step (m); 0 for
    /// none.
    pub ball_noise: f64,
    /// Longest ball-observation delay drawn per episode (control steps, at most `MAX_DELAY_STEPS`).
    pub max_ball_delay_steps: usize,
    /// Longest joint-observation delay drawn per episode (control steps, at most
    /// `MAX_DELAY_STEPS`).
    pub max_robot_delay_steps: usize,
    /// Longest action delay drawn per episode (control steps, at most `MAX_DELAY_STEPS`).
    pub max_action_delay_steps: usize,
}

impl Disturbances {
    /// The paper's randomness injection at the magnitudes Rally evaluates with (the paper
    /// gives none; docs/SIMULATOR.md, "Disturbances"): ball position noise uniform in
    /// +-1 cm per coordinate each step, and per episode a ball-observation delay of 0-2
    /// steps (0-20 ms), a robot-observation delay of 0-1 step and an action delay of 0-1
    /// step.
    pub fn paper() -> Disturbances {
        Disturbances {
            ball_noise: 0.01,
            max_ball_delay_steps: 2,
            max_robot_delay_steps: 1,
            max_action_delay_steps: 1,
        }
    }

    /// Whether any disturbance is on.
    pub fn any(&self) -> bool {
        self.ball_noise > 0.0
            || self.max_ball_delay_steps > 0
            || self.max_robot_delay_steps > 0
            || self.max_action_delay_steps > 0
    }
}

/// Why a configuration was refused.
#[derive(Clone, Debug, PartialEq)]
pub enum ConfigError {
    /// A value that must be finite and strictly positive is not.
    NotPositive {
        /// The offending field's path in the config, e.g. `drag.substeps`.
        field: &'static str,
        /// The value given.
        value: f64,
    },
    /// A coefficient outside [0, 1].
    NotAFraction {
        /// The offending field's path in the config, e.g. `drag.substeps`.
        field: &'static str,
        /// The value given.
        value: f64,
    },
    /// A delay longer than the delay lines hold.
    DelayTooLong {
        /// The offending field's path in the config, e.g. `drag.substeps`.
        field: &'static str,
        /// The delay given (control steps).
        value: usize,
    },
    /// A range whose lower bound is not below its upper bound.
    EmptyRange {
        /// The offending range's path in the config, e.g. `throw_ranges.vz`.
        field: &'static str,
        /// Lower bound given.
        low: f64,
        /// Upper bound given.
        high: f64,
    },
    /// A ball range outside the table or empty.
    InvalidDistribution(crate::throws::DistributionError),
    /// A value above its maximum.
    AboveMaximum {
        /// The offending field's path in the config.
        field: &'static str,
        /// The value given.
        value: f64,
        /// Its largest accepted value.
        max: f64,
    },
    /// A count above its maximum.
    TooMany {
        /// The offending field's path in the config, e.g. `drag.substeps`.
        field: &'static str,
        /// The count given.
        value: usize,
        /// Its largest accepted value.
        max: usize,
    },
    /// A count that must be at least one is zero.
    Zero {
        /// The offending field's path in the config, e.g. `drag.substeps`.
        field: &'static str,
    },
    /// A value that must be finite is not.
    NotFinite {
        /// The offending field's path in the config, e.g. `drag.substeps`.
        field: &'static str,
        /// The value given.
        value: f64,
    },
    /// A value that must be finite and non-negative is not.
    Negative {
        /// The offending field's path in the config, e.g. `drag.substeps`.
        field: &'static str,
        /// The value given.
        value: f64,
    },
    /// The motor model's settings (the error names the field).
    Motor(crate::motor::MotorConfigError),
}

impl std::fmt::Display for ConfigError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ConfigError::NotPositive { field, value } => {
                write!(f, "config: {field} must be finite and > 0, got {value}")
            }
            ConfigError::NotAFraction { field, value } => {
                write!(f, "config: {field} must be in [0, 1], got {value}")
            }
            ConfigError::DelayTooLong { field, value } => write!(
                f,
                "config: {field} = {value} exceeds the maximum delay of {MAX_DELAY_STEPS} steps"
            ),
            ConfigError::EmptyRange { field, low, high } => {
                write!(
                    f,
                    "config: range {field} = [{low}, {high}] is empty or not finite"
                )
            }
            ConfigError::NotFinite { field, value } => {
                write!(f, "config: {field} must be finite, got {value}")
            }
            ConfigError::InvalidDistribution(error) => write!(f, "config: distribution: {error}"),
            ConfigError::AboveMaximum { field, value, max } => {
                write!(f, "config: {field} = {value} exceeds the maximum of {max}")
            }
            ConfigError::TooMany { field, value, max } => {
                write!(f, "config: {field} = {value} exceeds the maximum of {max}")
            }
            ConfigError::Zero { field } => write!(f, "config: {field} must be at least 1"),
            ConfigError::Negative { field, value } => {
                write!(f, "config: {field} must be finite and >= 0, got {value}")
            }
            ConfigError::Motor(error) => write!(f, "config: {error}"),
        }
    }
}

impl std::error::Error for ConfigError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            ConfigError::Motor(error) => Some(error),
            ConfigError::InvalidDistribution(error) => Some(error),
            _ => None,
        }
    }
}

fn positive(field: &'static str, value: f64) -> Result<(), ConfigError> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(ConfigError::NotPositive { field, value })
    }
}

fn fraction(field: &'static str, value: f64) -> Result<(), ConfigError> {
    if (0.0..=1.0).contains(&value) {
        Ok(())
    } else {
        Err(ConfigError::NotAFraction { field, value })
    }
}

fn non_negative(field: &'static str, value: f64) -> Result<(), ConfigError> {
    if value.is_finite() && value >= 0.0 {
        Ok(())
    } else {
        Err(ConfigError::Negative { field, value })
    }
}

/// Non-negative and at most `max` (beyond which the value is meaningless
/// for a table-tennis world).
fn at_most(field: &'static str, value: f64, max: f64) -> Result<(), ConfigError> {
    non_negative(field, value)?;
    if value <= max {
        Ok(())
    } else {
        Err(ConfigError::AboveMaximum { field, value, max })
    }
}

fn delay(field: &'static str, value: usize) -> Result<(), ConfigError> {
    if value <= MAX_DELAY_STEPS {
        Ok(())
    } else {
        Err(ConfigError::DelayTooLong { field, value })
    }
}

impl SimConfig {
    /// The robot of Rally's first releases: commands realised instantly and the ball
    /// passing through the arm's links. Only for reproducing their runs.
    pub fn first_release_robot(mut self) -> SimConfig {
        self.motor = MotorConfig::kinematic();
        self.ball_arm_contact = false;
        self
    }

    /// One line naming the robot model, for reports and checkpoints.
    pub fn robot_model(&self) -> String {
        format!(
            "motor {}; ball-arm contact {}",
            self.motor.describe(),
            if self.ball_arm_contact {
                format!("on (restitution {})", self.arm_restitution)
            } else {
                "off".into()
            }
        )
    }

    /// Checks every value; `World::new` and `ThrowSampler::new` call this.
    pub fn validate(&self) -> Result<(), ConfigError> {
        positive("gravity", self.gravity)?;
        positive("paddle_table_distance_cap", self.paddle_table_distance_cap)?;
        positive("ball_radius", self.ball_radius)?;
        positive("ball_mass", self.ball_mass)?;
        fraction("table_restitution", self.table_restitution)?;
        fraction("table_tangential", self.table_tangential)?;
        fraction("paddle_restitution", self.paddle_restitution)?;
        fraction("paddle_tangential", self.paddle_tangential)?;
        fraction("net_restitution", self.net_restitution)?;
        fraction("arm_restitution", self.arm_restitution)?;
        self.motor.validate().map_err(ConfigError::Motor)?;
        positive("drag.drag_coefficient", self.drag.drag_coefficient)?;
        positive("drag.air_density", self.drag.air_density)?;
        if self.drag.substeps == 0 {
            return Err(ConfigError::Zero {
                field: "drag.substeps",
            });
        }
        if self.drag.substeps > MAX_DRAG_SUBSTEPS {
            return Err(ConfigError::TooMany {
                field: "drag.substeps",
                value: self.drag.substeps,
                max: MAX_DRAG_SUBSTEPS,
            });
        }
        self.distribution
            .validate()
            .map_err(ConfigError::InvalidDistribution)?;
        self.throw_ranges.validate()?;
        if let InitialPose::Joints(joints) = self.initial_pose
            && let Some(value) = joints.iter().find(|value| !value.is_finite())
        {
            return Err(ConfigError::NotFinite {
                field: "initial_pose",
                value: *value,
            });
        }
        at_most(
            "pose_perturbation.linear",
            self.pose_perturbation.linear,
            0.5,
        )?;
        at_most(
            "pose_perturbation.angular",
            self.pose_perturbation.angular,
            1.0,
        )?;
        at_most("disturbances.ball_noise", self.disturbances.ball_noise, 1.0)?;
        delay(
            "disturbances.max_ball_delay_steps",
            self.disturbances.max_ball_delay_steps,
        )?;
        delay(
            "disturbances.max_robot_delay_steps",
            self.disturbances.max_robot_delay_steps,
        )?;
        delay(
            "disturbances.max_action_delay_steps",
            self.disturbances.max_action_delay_steps,
        )?;
        if self.time_limit_steps == 0 {
            return Err(ConfigError::Zero {
                field: "time_limit_steps",
            });
        }
        if self.time_limit_steps > MAX_TIME_LIMIT_STEPS {
            return Err(ConfigError::TooMany {
                field: "time_limit_steps",
                value: self.time_limit_steps,
                max: MAX_TIME_LIMIT_STEPS,
            });
        }
        Ok(())
    }

    /// Drag constant k of a = g - k |v| v (zero when drag is off).
    pub fn drag_constant(&self) -> f64 {
        if !self.drag.enabled {
            return 0.0;
        }
        let area = std::f64::consts::PI * self.ball_radius * self.ball_radius;
        self.drag.air_density * self.drag.drag_coefficient * area / (2.0 * self.ball_mass)
    }
}
