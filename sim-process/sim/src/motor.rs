//! The joint servos: how a commanded joint velocity becomes motion within one control step.
//!
//! The command (the policy's action) is a velocity reference, held for the whole 10 ms step.
//! Each joint's servo tracks it with its acceleration never above the joint's limit
//! (`rally_contract::robot::ACCELERATION_LIMITS`), its speed never above the velocity limit,
//! and it brakes ahead of a position limit so that it stops on it rather than hitting it.
//! Every step's motion is a short list of constant-acceleration segments per joint, known in
//! closed form, so the paddle and arm contact searches see the exact trajectory and every
//! limit holds at every instant, not only at step ends.
//!
//! The rule that keeps position limits without infinite deceleration: a state (p, v) is
//! *stoppable* when braking at the full limit A from it stays inside the range,
//! p + v|v| / 2A within [lower, upper]. Along any motion with |a| <= A, the stopping point
//! S = p + max(v, 0)^2 / 2A moves monotonically while v keeps its sign (dS/dt = v(1 + a/A)),
//! so a segment that starts and ends stoppable and whose velocity crosses zero at most once
//! at full braking is inside the limits throughout. Each step picks the velocity it heads
//! for as the command clamped to the velocity limit, to what the acceleration limit can
//! reach, and to the largest (smallest) value whose end state is stoppable.
//!
//! Models (`MotorConfig::model`):
//! - `servo` (default): the exact profile above, at most two segments per joint and step
//!   (accelerate at the limit, then hold the target).
//! - `servo` with a `time_constant` or a `jerk_per_acceleration`: the same limits on
//!   `substeps` substeps per step; the velocity reference follows the command through a
//!   first-order lag, and the substep's acceleration changes by at most the jerk limit from
//!   the previous substep's. Safety braking near a position limit overrides the jerk limit
//!   (never the acceleration limit).
//! - `kinematic`: the model of Rally's first releases, kept so that its runs can be
//!   reproduced: the clamped command is realised at once, constant over the step, so
//!   acceleration is unbounded. A result made with it says so (`MotorModel::name`).

use rally_contract::robot::{
    ACCELERATION_LIMITS, CONTROL_DT, JOINT_COUNT, POSITION_LOWER, POSITION_UPPER, VELOCITY_LIMITS,
};
use serde::{Deserialize, Serialize};

/// Slack of the stoppability test (m or rad): rounding leaves a joint resting on its limit
/// with a velocity of ~1e-14, which must not count as overshooting.
const STOPPABLE_TOLERANCE: f64 = 1e-12;

/// Most substeps per control step of the lag / jerk-limited servo.
pub const MAX_MOTOR_SUBSTEPS: usize = 20;
/// At most two constant-acceleration segments per substep (accelerate, then hold).
const MAX_SEGMENTS: usize = 2 * MAX_MOTOR_SUBSTEPS;

/// Which servo model turns commands into motion.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MotorModel {
    /// Acceleration-limited velocity servo (the default).
    #[default]
    Servo,
    /// The command realised instantly (unbounded acceleration): the first releases' model.
    Kinematic,
}

impl MotorModel {
    /// The model's snake_case name, as in an experiment file.
    pub fn name(self) -> &'static str {
        match self {
            MotorModel::Servo => "servo",
            MotorModel::Kinematic => "kinematic",
        }
    }
}

/// The servo model and its limits (`[simulator.motor]` in an experiment file).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MotorConfig {
    /// Which servo model turns commands into motion.
    pub model: MotorModel,
    /// Multiplies every joint's acceleration limit (1 = the robot contract's limits).
    pub acceleration_scale: f64,
    /// First-order lag of the velocity reference behind the command, seconds (0 = none).
    pub time_constant: f64,
    /// Jerk limit of each joint as this multiple (1/s) of its acceleration limit (0 = none).
    pub jerk_per_acceleration: f64,
    /// Substeps per control step when a lag or a jerk limit is set.
    pub substeps: usize,
}

impl Default for MotorConfig {
    fn default() -> Self {
        MotorConfig {
            model: MotorModel::Servo,
            acceleration_scale: 1.0,
            time_constant: 0.0,
            jerk_per_acceleration: 0.0,
            substeps: 10,
        }
    }
}

impl MotorConfig {
    /// The first releases' instantaneous model.
    pub fn kinematic() -> MotorConfig {
        MotorConfig {
            model: MotorModel::Kinematic,
            ..MotorConfig::default()
        }
    }

    /// The acceleration limit of every joint under this configuration.
    pub fn acceleration_limits(&self) -> [f64; JOINT_COUNT] {
        std::array::from_fn(|j| ACCELERATION_LIMITS[j] * self.acceleration_scale)
    }

    fn uses_substeps(&self) -> bool {
        self.model == MotorModel::Servo
            && (self.time_constant > 0.0 || self.jerk_per_acceleration > 0.0)
    }

    /// One line naming the model and its settings, for reports and checkpoints.
    pub fn describe(&self) -> String {
        match self.model {
            MotorModel::Kinematic => "kinematic (commands realised instantly)".into(),
            MotorModel::Servo => {
                let mut text = format!("servo (acceleration limits x{})", self.acceleration_scale);
                if self.time_constant > 0.0 {
                    text += &format!(", lag {} s", self.time_constant);
                }
                if self.jerk_per_acceleration > 0.0 {
                    text += &format!(", jerk {}/s x acceleration", self.jerk_per_acceleration);
                }
                if self.uses_substeps() {
                    text += &format!(", {} substeps", self.substeps);
                }
                text
            }
        }
    }

    /// Why the configuration cannot be used, naming the field.
    pub fn validate(&self) -> Result<(), MotorConfigError> {
        let finite_at_least = |field: &'static str, value: f64, low: f64| {
            if value.is_finite() && value >= low {
                Ok(())
            } else {
                Err(MotorConfigError::NotAtLeast { field, low, value })
            }
        };
        if !(self.acceleration_scale.is_finite() && self.acceleration_scale > 0.0) {
            return Err(MotorConfigError::AccelerationScaleNotPositive(
                self.acceleration_scale,
            ));
        }
        if self.acceleration_scale > 1e3 {
            return Err(MotorConfigError::AccelerationScaleTooLarge(
                self.acceleration_scale,
            ));
        }
        finite_at_least("time_constant", self.time_constant, 0.0)?;
        finite_at_least("jerk_per_acceleration", self.jerk_per_acceleration, 0.0)?;
        if self.time_constant > 10.0 {
            return Err(MotorConfigError::TimeConstantTooLong(self.time_constant));
        }
        if self.substeps == 0 || self.substeps > MAX_MOTOR_SUBSTEPS {
            return Err(MotorConfigError::Substeps(self.substeps));
        }
        if self.model == MotorModel::Kinematic
            && (self.time_constant > 0.0 || self.jerk_per_acceleration > 0.0)
        {
            return Err(MotorConfigError::LagNeedsServo);
        }
        Ok(())
    }
}

/// Why a [`MotorConfig`] cannot be used; each names the `motor.` field at fault.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum MotorConfigError {
    /// `motor.acceleration_scale` is not a finite number > 0.
    AccelerationScaleNotPositive(f64),
    /// `motor.acceleration_scale` is above 1000.
    AccelerationScaleTooLarge(f64),
    /// A field that must be a finite number of at least `low` is not.
    NotAtLeast {
        /// The field, without the `motor.` prefix.
        field: &'static str,
        /// The least value allowed.
        low: f64,
        /// The value given.
        value: f64,
    },
    /// `motor.time_constant` is above 10 s.
    TimeConstantTooLong(f64),
    /// `motor.substeps` is not in 1..=[`MAX_MOTOR_SUBSTEPS`].
    Substeps(usize),
    /// `motor.time_constant` or `motor.jerk_per_acceleration` is set for the kinematic model.
    LagNeedsServo,
}

impl std::fmt::Display for MotorConfigError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            MotorConfigError::AccelerationScaleNotPositive(value) => write!(
                f,
                "motor.acceleration_scale must be a finite number > 0, got {value}"
            ),
            MotorConfigError::AccelerationScaleTooLarge(value) => write!(
                f,
                "motor.acceleration_scale must be at most 1000, got {value}"
            ),
            MotorConfigError::NotAtLeast { field, low, value } => write!(
                f,
                "motor.{field} must be a finite number >= {low}, got {value}"
            ),
            MotorConfigError::TimeConstantTooLong(value) => {
                write!(f, "motor.time_constant must be at most 10 s, got {value}")
            }
            MotorConfigError::Substeps(value) => write!(
                f,
                "motor.substeps must be in 1..={MAX_MOTOR_SUBSTEPS}, got {value}"
            ),
            MotorConfigError::LagNeedsServo => f.write_str(
                "motor.time_constant and motor.jerk_per_acceleration need model = \"servo\"",
            ),
        }
    }
}

impl std::error::Error for MotorConfigError {}

/// A stretch of one joint's motion at constant acceleration.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct Segment {
    /// Seconds since the start of the control step.
    start: f64,
    position: f64,
    velocity: f64,
    acceleration: f64,
}

impl Segment {
    #[inline]
    fn position_after(&self, dt: f64) -> f64 {
        self.position + self.velocity * dt + 0.5 * self.acceleration * dt * dt
    }

    #[inline]
    fn velocity_after(&self, dt: f64) -> f64 {
        self.velocity + self.acceleration * dt
    }
}

/// The motion of all joints over one control step: per joint, constant-acceleration
/// segments from the step's start.
#[derive(Clone, Debug)]
pub struct StepMotion {
    segments: [[Segment; MAX_SEGMENTS]; JOINT_COUNT],
    counts: [usize; JOINT_COUNT],
    end_positions: [f64; JOINT_COUNT],
    end_velocities: [f64; JOINT_COUNT],
    peak_speeds: [f64; JOINT_COUNT],
    peak_accelerations: [f64; JOINT_COUNT],
    /// The whole step's joints move at constant velocity (the kinematic model): positions
    /// are `start + rate * t`, the first releases' formula, bit for bit.
    linear: bool,
}

impl Default for StepMotion {
    fn default() -> Self {
        StepMotion {
            segments: [[Segment::default(); MAX_SEGMENTS]; JOINT_COUNT],
            counts: [1; JOINT_COUNT],
            end_positions: [0.0; JOINT_COUNT],
            end_velocities: [0.0; JOINT_COUNT],
            peak_speeds: [0.0; JOINT_COUNT],
            peak_accelerations: [0.0; JOINT_COUNT],
            linear: true,
        }
    }
}

impl StepMotion {
    /// A motion at rest at `joints`.
    pub fn at_rest(joints: &[f64; JOINT_COUNT]) -> StepMotion {
        let mut motion = StepMotion::default();
        motion.rest_at(joints);
        motion
    }

    /// Rewrites this motion in place as at rest at `joints` (an episode's start).
    pub fn rest_at(&mut self, joints: &[f64; JOINT_COUNT]) {
        for (joint, &position) in joints.iter().enumerate() {
            self.segments[joint][0] = Segment {
                position,
                ..Segment::default()
            };
            self.counts[joint] = 1;
            self.end_positions[joint] = position;
        }
        self.end_velocities = [0.0; JOINT_COUNT];
        self.peak_speeds = [0.0; JOINT_COUNT];
        self.peak_accelerations = [0.0; JOINT_COUNT];
        self.linear = true;
    }

    /// Every joint at constant velocity `rates` from `joints` over the step (no limits
    /// applied): for tests and scripted motions.
    pub fn constant_velocity(
        joints: &[f64; JOINT_COUNT],
        rates: &[f64; JOINT_COUNT],
    ) -> StepMotion {
        let mut motion = StepMotion::at_rest(joints);
        for j in 0..JOINT_COUNT {
            motion.segments[j][0].velocity = rates[j];
            motion.end_positions[j] = joints[j] + rates[j] * CONTROL_DT;
            motion.end_velocities[j] = rates[j];
            motion.peak_speeds[j] = rates[j].abs();
        }
        motion
    }

    /// Joint positions `time` seconds into the step (0 <= time <= the control period).
    #[inline]
    pub fn positions_at(&self, time: f64) -> [f64; JOINT_COUNT] {
        if self.linear {
            return std::array::from_fn(|j| {
                let first = &self.segments[j][0];
                first.position + first.velocity * time
            });
        }
        std::array::from_fn(|j| {
            let segment = self.segment_at(j, time);
            segment.position_after(time - segment.start)
        })
    }

    /// Joint velocities `time` seconds into the step.
    #[inline]
    pub fn velocities_at(&self, time: f64) -> [f64; JOINT_COUNT] {
        if self.linear {
            return std::array::from_fn(|j| self.segments[j][0].velocity);
        }
        std::array::from_fn(|j| {
            let segment = self.segment_at(j, time);
            segment.velocity_after(time - segment.start)
        })
    }

    /// Joint accelerations `time` seconds into the step (0 for the kinematic model, whose
    /// velocity changes happen between steps).
    pub fn accelerations_at(&self, time: f64) -> [f64; JOINT_COUNT] {
        std::array::from_fn(|j| self.segment_at(j, time).acceleration)
    }

    #[inline]
    fn segment_at(&self, joint: usize, time: f64) -> &Segment {
        let segments = &self.segments[joint][..self.counts[joint]];
        let mut index = segments.len() - 1;
        while index > 0 && segments[index].start > time {
            index -= 1;
        }
        &segments[index]
    }

    /// Positions at the end of the step.
    pub fn end_positions(&self) -> &[f64; JOINT_COUNT] {
        &self.end_positions
    }

    /// Velocities at the end of the step: the realised velocities the record keeps.
    pub fn end_velocities(&self) -> &[f64; JOINT_COUNT] {
        &self.end_velocities
    }

    /// The largest |velocity| of each joint during the step (velocity is piecewise linear,
    /// so it is the largest at a segment boundary).
    pub fn peak_speeds(&self) -> &[f64; JOINT_COUNT] {
        &self.peak_speeds
    }

    /// The largest |acceleration| of each joint during the step.
    pub fn peak_accelerations(&self) -> &[f64; JOINT_COUNT] {
        &self.peak_accelerations
    }

    /// Number of constant-acceleration segments of `joint` in this step.
    pub fn segment_count(&self, joint: usize) -> usize {
        self.counts[joint]
    }
}

/// The servo state that persists between steps: the realised velocities and, for the lag
/// and jerk-limited servo, the lagged reference and the last substep's acceleration.
#[derive(Clone, Debug)]
pub struct Servo {
    config: MotorConfig,
    acceleration_limits: [f64; JOINT_COUNT],
    /// 1 / the acceleration limits (a step's planning multiplies instead of dividing).
    inverse_limits: [f64; JOINT_COUNT],
    velocities: [f64; JOINT_COUNT],
    references: [f64; JOINT_COUNT],
    accelerations: [f64; JOINT_COUNT],
}

impl Servo {
    /// A servo at rest (every velocity 0) with `config`'s limits.
    pub fn new(config: MotorConfig) -> Servo {
        let acceleration_limits = config.acceleration_limits();
        Servo {
            inverse_limits: acceleration_limits.map(|limit| 1.0 / limit),
            acceleration_limits,
            config,
            velocities: [0.0; JOINT_COUNT],
            references: [0.0; JOINT_COUNT],
            accelerations: [0.0; JOINT_COUNT],
        }
    }

    /// The settings the servo was built with.
    pub fn config(&self) -> &MotorConfig {
        &self.config
    }

    /// The robot at rest (the start of an episode).
    pub fn reset(&mut self) {
        self.velocities = [0.0; JOINT_COUNT];
        self.references = [0.0; JOINT_COUNT];
        self.accelerations = [0.0; JOINT_COUNT];
    }

    /// The realised joint velocities now.
    pub fn velocities(&self) -> &[f64; JOINT_COUNT] {
        &self.velocities
    }

    /// Plans the motion of one control step from `positions` under `command` (already
    /// finite; clamped here) into `motion`.
    pub fn step(
        &mut self,
        positions: &[f64; JOINT_COUNT],
        command: &[f64; JOINT_COUNT],
        motion: &mut StepMotion,
    ) {
        match self.config.model {
            MotorModel::Kinematic => self.step_kinematic(positions, command, motion),
            MotorModel::Servo if self.config.uses_substeps() => {
                self.step_substeps(positions, command, motion)
            }
            MotorModel::Servo => self.step_exact(positions, command, motion),
        }
    }

    fn step_kinematic(
        &mut self,
        positions: &[f64; JOINT_COUNT],
        command: &[f64; JOINT_COUNT],
        motion: &mut StepMotion,
    ) {
        motion.linear = true;
        for j in 0..JOINT_COUNT {
            let applied = command[j].clamp(-VELOCITY_LIMITS[j], VELOCITY_LIMITS[j]);
            let start = positions[j];
            let end = (start + applied * CONTROL_DT).clamp(POSITION_LOWER[j], POSITION_UPPER[j]);
            // The velocity actually realised over the step once limits bite.
            let rate = (end - start) / CONTROL_DT;
            motion.segments[j][0] = Segment {
                start: 0.0,
                position: start,
                velocity: rate,
                acceleration: 0.0,
            };
            motion.counts[j] = 1;
            motion.end_positions[j] = end;
            motion.end_velocities[j] = rate;
            motion.peak_speeds[j] = rate.abs();
            motion.peak_accelerations[j] = ((rate - self.velocities[j]) / CONTROL_DT).abs();
            self.velocities[j] = rate;
        }
    }

    fn step_exact(
        &mut self,
        positions: &[f64; JOINT_COUNT],
        command: &[f64; JOINT_COUNT],
        motion: &mut StepMotion,
    ) {
        motion.linear = false;
        for j in 0..JOINT_COUNT {
            let limit = self.acceleration_limits[j];
            let reference = command[j].clamp(-VELOCITY_LIMITS[j], VELOCITY_LIMITS[j]);
            let mut segments = SegmentWriter::new(&mut motion.segments[j]);
            let (position, velocity) = plan_interval(
                &mut segments,
                0.0,
                CONTROL_DT,
                positions[j],
                self.velocities[j],
                reference,
                (limit, self.inverse_limits[j]),
                j,
            );
            let peaks = segments.peaks();
            finish_joint(motion, j, peaks, position, velocity);
            self.velocities[j] = velocity;
        }
    }

    fn step_substeps(
        &mut self,
        positions: &[f64; JOINT_COUNT],
        command: &[f64; JOINT_COUNT],
        motion: &mut StepMotion,
    ) {
        motion.linear = false;
        let substeps = self.config.substeps;
        let h = CONTROL_DT / substeps as f64;
        let lag = if self.config.time_constant > 0.0 {
            1.0 - (-h / self.config.time_constant).exp()
        } else {
            1.0
        };
        for j in 0..JOINT_COUNT {
            let limit = self.acceleration_limits[j];
            let jerk = self.config.jerk_per_acceleration * limit;
            let target = command[j].clamp(-VELOCITY_LIMITS[j], VELOCITY_LIMITS[j]);
            let mut segments = SegmentWriter::new(&mut motion.segments[j]);
            let (mut position, mut velocity) = (positions[j], self.velocities[j]);
            let mut acceleration = self.accelerations[j];
            for k in 0..substeps {
                let start = k as f64 * h;
                self.references[j] += (target - self.references[j]) * lag;
                let mut wanted = ((self.references[j] - velocity) / h).clamp(-limit, limit);
                if jerk > 0.0 {
                    wanted = wanted.clamp(acceleration - jerk * h, acceleration + jerk * h);
                }
                let end_velocity =
                    (velocity + wanted * h).clamp(-VELOCITY_LIMITS[j], VELOCITY_LIMITS[j]);
                let constant = (end_velocity - velocity) / h;
                if constant_segment_is_safe(position, velocity, constant, h, limit, j) {
                    let segment = Segment {
                        start,
                        position,
                        velocity,
                        acceleration: constant,
                    };
                    segments.push(segment);
                    position = segment.position_after(h);
                    velocity = end_velocity;
                    acceleration = constant;
                } else {
                    // Safety braking: the exact profile at the full limit.
                    let before = velocity;
                    (position, velocity) = plan_interval(
                        &mut segments,
                        start,
                        h,
                        position,
                        velocity,
                        end_velocity,
                        (limit, self.inverse_limits[j]),
                        j,
                    );
                    acceleration = (velocity - before) / h;
                }
            }
            let peaks = segments.peaks();
            finish_joint(motion, j, peaks, position, velocity);
            self.velocities[j] = velocity;
            self.accelerations[j] = acceleration;
        }
    }
}

/// Appends segments to one joint's list, keeping the peaks as it goes (read back from the
/// list, the just-written values would cost store-forwarding stalls).
struct SegmentWriter<'a> {
    segments: &'a mut [Segment; MAX_SEGMENTS],
    count: usize,
    peak_speed: f64,
    peak_acceleration: f64,
}

impl<'a> SegmentWriter<'a> {
    fn new(segments: &'a mut [Segment; MAX_SEGMENTS]) -> Self {
        SegmentWriter {
            segments,
            count: 0,
            peak_speed: 0.0,
            peak_acceleration: 0.0,
        }
    }

    /// Segment count, peak speed and peak |acceleration| so far.
    fn peaks(&self) -> (usize, f64, f64) {
        (self.count, self.peak_speed, self.peak_acceleration)
    }

    #[inline(always)]
    fn push(&mut self, segment: Segment) {
        self.peak_speed = self.peak_speed.max(segment.velocity.abs());
        self.peak_acceleration = self.peak_acceleration.max(segment.acceleration.abs());
        self.segments[self.count] = segment;
        self.count += 1;
    }
}

#[inline]
fn finish_joint(
    motion: &mut StepMotion,
    j: usize,
    (count, peak_speed, peak_acceleration): (usize, f64, f64),
    position: f64,
    velocity: f64,
) {
    motion.counts[j] = count;
    motion.end_positions[j] = position.clamp(POSITION_LOWER[j], POSITION_UPPER[j]);
    motion.end_velocities[j] = velocity;
    motion.peak_speeds[j] = peak_speed.max(velocity.abs());
    motion.peak_accelerations[j] = peak_acceleration;
}

/// Plans `duration` seconds of joint `j` from (position, velocity), heading for `reference`
/// at the full acceleration limit (given with its inverse) and holding it once reached, with the target lowered
/// (raised) so that the end state is stoppable before the upper (lower) position limit.
/// Appends one or two segments starting at `start`; returns the end state.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn plan_interval(
    segments: &mut SegmentWriter,
    start: f64,
    duration: f64,
    position: f64,
    velocity: f64,
    reference: f64,
    (limit, inverse): (f64, f64),
    j: usize,
) -> (f64, f64) {
    let reach = limit * duration;
    let mut target = reference.clamp(velocity - reach, velocity + reach);
    let upper = POSITION_UPPER[j] - position;
    let lower = position - POSITION_LOWER[j];
    // Far from both limits (the common case) neither can bind: the fastest reachable
    // speed covers at most `fastest * duration` and stops within fastest^2 / 2A.
    let fastest = velocity.abs() + reach;
    let worst_travel = fastest * (duration + 0.5 * fastest * inverse);
    if upper.min(lower) <= worst_travel {
        target = target.min(largest_stoppable_target(upper, velocity, limit, duration));
        target = target.max(-largest_stoppable_target(lower, -velocity, limit, duration));
        target = target.clamp(velocity - reach, velocity + reach);
    }
    let change = target - velocity;
    let ramp = (change.abs() * inverse).min(duration);
    if ramp >= duration {
        let segment = Segment {
            start,
            position,
            velocity,
            acceleration: limit.copysign(change),
        };
        segments.push(segment);
        return (
            segment.position_after(duration),
            segment.velocity_after(duration),
        );
    }
    if ramp > 0.0 {
        let accelerating = Segment {
            start,
            position,
            velocity,
            acceleration: limit.copysign(change),
        };
        segments.push(accelerating);
        let held_from = accelerating.position_after(ramp);
        segments.push(Segment {
            start: start + ramp,
            position: held_from,
            velocity: target,
            acceleration: 0.0,
        });
        return (held_from + target * (duration - ramp), target);
    }
    segments.push(Segment {
        start,
        position,
        velocity: target,
        acceleration: 0.0,
    });
    (position + target * duration, target)
}

/// The largest velocity w that a joint at distance `room` (>= 0) below its upper limit,
/// moving at `velocity`, can head for over `duration` (accelerating at `limit` towards w,
/// then holding it) and still be stoppable at the end: p_end + max(w, 0)^2 / 2A <= limit.
/// +infinity when even the fastest reachable w is stoppable.
///
/// With T = duration and f(w) the travel plus stopping distance, f is non-decreasing on
/// the reachable interval [v - AT, v + AT] and piecewise polynomial with breakpoints at
/// w = 0 and w = v; starting stoppable, the crossing f(w) = room lies where w >= 0:
/// - w >= v: f = w (T + v/A) - v^2 / 2A (linear);
/// - 0 <= w < v: f = w^2 / A + w (T - v/A) + v^2 / 2A (the larger root).
fn largest_stoppable_target(room: f64, velocity: f64, limit: f64, duration: f64) -> f64 {
    let (a, t, v) = (limit, duration, velocity);
    let room = room.max(0.0);
    let travel = |w: f64| {
        let change = w - v;
        w * t - change * change.abs() / (2.0 * a) + w.max(0.0).powi(2) / (2.0 * a)
    };
    let fastest = v + a * t;
    if travel(fastest) <= room {
        return f64::INFINITY;
    }
    let slowest = v - a * t;
    if v > 0.0 && v * v / (2.0 * a) > room + STOPPABLE_TOLERANCE {
        // Not stoppable to begin with: brake as hard as possible.
        return slowest;
    }
    let w = if v > 0.0 && travel(v) > room {
        // 0 <= w < v: w^2 + w (AT - v) + (v^2 / 2 - A room) = 0.
        let b = a * t - v;
        let c = 0.5 * v * v - a * room;
        let discriminant = (b * b - 4.0 * c).max(0.0);
        0.5 * (-b + discriminant.sqrt())
    } else {
        let slope = t + v / a;
        if slope <= 0.0 {
            return slowest;
        }
        (room + v * v / (2.0 * a)) / slope
    };
    // Rounding can put w a hair past the crossing; never further than braking allows.
    let mut w = w.clamp(slowest, fastest);
    if travel(w) > room {
        w -= (travel(w) - room) / t.max(f64::MIN_POSITIVE) + f64::EPSILON * w.abs();
        w = w.max(slowest);
    }
    w
}

/// Whether constant acceleration `acceleration` for `duration` from (position, velocity)
/// keeps joint `j` inside its range throughout and ends stoppable at `limit`.
fn constant_segment_is_safe(
    position: f64,
    velocity: f64,
    acceleration: f64,
    duration: f64,
    limit: f64,
    j: usize,
) -> bool {
    let end_velocity = velocity + acceleration * duration;
    let end = position + velocity * duration + 0.5 * acceleration * duration * duration;
    let stop = |p: f64, v: f64| p + v * v.abs() / (2.0 * limit);
    let end_stop = stop(end, end_velocity);
    if end_stop > POSITION_UPPER[j] || end_stop < POSITION_LOWER[j] {
        return false;
    }
    // Where the velocity crosses zero inside the segment, the position peaks.
    if velocity * end_velocity < 0.0 && acceleration != 0.0 {
        let turn = position - velocity * velocity / (2.0 * acceleration);
        if turn > POSITION_UPPER[j] || turn < POSITION_LOWER[j] {
            return false;
        }
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Samples the motion densely and checks every limit at every sample.
    fn assert_within_limits(motion: &StepMotion, limits: &[f64; JOINT_COUNT]) {
        for sample in 0..=200 {
            let t = CONTROL_DT * sample as f64 / 200.0;
            let p = motion.positions_at(t);
            let v = motion.velocities_at(t);
            let a = motion.accelerations_at(t);
            for j in 0..JOINT_COUNT {
                assert!(
                    p[j] >= POSITION_LOWER[j] - 1e-9 && p[j] <= POSITION_UPPER[j] + 1e-9,
                    "joint {j} position {} outside at t {t}",
                    p[j]
                );
                assert!(
                    v[j].abs() <= VELOCITY_LIMITS[j] + 1e-9,
                    "joint {j} speed {}",
                    v[j]
                );
                assert!(
                    a[j].abs() <= limits[j] * (1.0 + 1e-12),
                    "joint {j} accel {}",
                    a[j]
                );
            }
        }
    }

    fn random_walk(config: MotorConfig, seed: u64, steps: usize) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut servo = Servo::new(config);
        let mut motion = StepMotion::default();
        let mut joints: [f64; JOINT_COUNT] =
            std::array::from_fn(|j| rng.random_range(POSITION_LOWER[j]..POSITION_UPPER[j]));
        let limits = config.acceleration_limits();
        for step in 0..steps {
            // Commands that slam into the limits: full speed one way for a while.
            let command: [f64; JOINT_COUNT] = std::array::from_fn(|j| {
                let sign = if (step / 37 + j) % 2 == 0 { 1.0 } else { -1.0 };
                if rng.random_range(0.0..1.0) < 0.8 {
                    sign * 2.0 * VELOCITY_LIMITS[j]
                } else {
                    rng.random_range(-1.0..1.0) * VELOCITY_LIMITS[j]
                }
            });
            servo.step(&joints, &command, &mut motion);
            assert_within_limits(&motion, &limits);
            // The realised velocity changed by no more than the limit allows.
            joints = *motion.end_positions();
            for (p, end) in motion.positions_at(CONTROL_DT).iter().zip(&joints) {
                assert!((p - end).abs() < 1e-9, "end position {p} vs {end}");
            }
        }
    }

    #[test]
    fn limits_hold_at_every_instant_against_commands_that_slam_into_them() {
        for seed in 0..20 {
            random_walk(MotorConfig::default(), seed, 400);
        }
    }

    #[test]
    fn limits_hold_with_lag_and_jerk_limit_too() {
        let config = MotorConfig {
            time_constant: 0.02,
            jerk_per_acceleration: 40.0,
            substeps: 10,
            ..MotorConfig::default()
        };
        for seed in 0..10 {
            random_walk(config, seed, 400);
        }
        let jerk_only = MotorConfig {
            jerk_per_acceleration: 100.0,
            ..MotorConfig::default()
        };
        random_walk(jerk_only, 99, 400);
    }

    #[test]
    fn a_step_command_follows_the_closed_form_ramp_then_holds_exactly() {
        let mut servo = Servo::new(MotorConfig::default());
        let mut motion = StepMotion::default();
        // J1 (index 2) from rest at 0 to 4 rad/s with A = 30 rad/s^2: v(t) = 30 t until
        // t = 0.1333 s, position 15 t^2, then 4 rad/s for good.
        let mut joints = [0.0, -1.8, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        let mut command = [0.0; JOINT_COUNT];
        command[2] = 4.0;
        let a = ACCELERATION_LIMITS[2];
        let ramp = 4.0 / a;
        for step in 0..40 {
            servo.step(&joints, &command, &mut motion);
            for sample in 0..=10 {
                let local = CONTROL_DT * sample as f64 / 10.0;
                let t = step as f64 * CONTROL_DT + local;
                let (p, v) = if t <= ramp {
                    (0.5 * a * t * t, a * t)
                } else {
                    (0.5 * a * ramp * ramp + 4.0 * (t - ramp), 4.0)
                };
                assert!((motion.positions_at(local)[2] - p).abs() < 1e-12, "t {t}");
                assert!((motion.velocities_at(local)[2] - v).abs() < 1e-12, "t {t}");
            }
            joints = *motion.end_positions();
        }
        // Steady state: exactly the command, no acceleration.
        assert_eq!(motion.end_velocities()[2], 4.0);
        assert_eq!(motion.peak_accelerations()[2], 0.0);
        assert_eq!(motion.segment_count(2), 1);
    }

    #[test]
    fn a_joint_driven_into_its_limit_brakes_and_stops_on_it() {
        let mut servo = Servo::new(MotorConfig::default());
        let mut motion = StepMotion::default();
        let mut joints = [0.0, -1.8, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        let mut command = [0.0; JOINT_COUNT];
        command[0] = 2.0; // the x axis towards +0.8 m at full speed
        let mut peak = 0.0f64;
        for _ in 0..200 {
            servo.step(&joints, &command, &mut motion);
            peak = peak.max(motion.peak_accelerations()[0]);
            joints = *motion.end_positions();
        }
        assert!(
            (joints[0] - POSITION_UPPER[0]).abs() < 1e-9,
            "{}",
            joints[0]
        );
        assert!(servo.velocities()[0].abs() < 1e-9);
        assert!(peak <= ACCELERATION_LIMITS[0] * (1.0 + 1e-12));
    }

    #[test]
    fn the_kinematic_model_realises_the_clamped_command_at_once() {
        let mut servo = Servo::new(MotorConfig::kinematic());
        let mut motion = StepMotion::default();
        let joints = [0.0, -1.8, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        let mut command = [0.0; JOINT_COUNT];
        command[2] = 100.0;
        servo.step(&joints, &command, &mut motion);
        assert_eq!(motion.end_velocities()[2], VELOCITY_LIMITS[2]);
        assert_eq!(
            motion.positions_at(0.004)[2],
            joints[2] + VELOCITY_LIMITS[2] * 0.004
        );
    }

    #[test]
    fn the_stoppable_target_is_the_crossing_of_the_travel_function() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for _ in 0..100_000 {
            let a = rng.random_range(5.0..60.0);
            let t = rng.random_range(0.001..0.02);
            let v: f64 = rng.random_range(-5.0..5.0);
            // A stoppable start: room at least v^2 / 2A when moving towards the limit.
            let need = v.max(0.0).powi(2) / (2.0 * a);
            let room = need + rng.random_range(0.0..0.2f64).powi(3);
            let w = largest_stoppable_target(room, v, a, t);
            let travel = |w: f64| {
                let change = w - v;
                w * t - change * change.abs() / (2.0 * a) + w.max(0.0).powi(2) / (2.0 * a)
            };
            if w.is_infinite() {
                assert!(travel(v + a * t) <= room);
                continue;
            }
            assert!(w >= v - a * t - 1e-12 && w <= v + a * t + 1e-12);
            assert!(travel(w) <= room + 1e-12, "w {w} overshoots");
            // And it is the largest such: a little faster would not be stoppable.
            let faster = w + 1e-7;
            if faster <= v + a * t {
                assert!(travel(faster) > room - 1e-9, "w {w} too cautious");
            }
        }
    }

    #[test]
    fn bad_motor_settings_are_refused_naming_the_field() {
        let cases = [
            (
                MotorConfig {
                    acceleration_scale: 0.0,
                    ..MotorConfig::default()
                },
                "acceleration_scale",
            ),
            (
                MotorConfig {
                    time_constant: f64::NAN,
                    ..MotorConfig::default()
                },
                "time_constant",
            ),
            (
                MotorConfig {
                    jerk_per_acceleration: -1.0,
                    ..MotorConfig::default()
                },
                "jerk_per_acceleration",
            ),
            (
                MotorConfig {
                    substeps: 0,
                    ..MotorConfig::default()
                },
                "substeps",
            ),
        ];
        for (config, field) in cases {
            let error = config.validate().unwrap_err().to_string();
            assert!(error.contains(field), "{error}");
        }
        let kinematic = MotorConfig {
            time_constant: 0.01,
            ..MotorConfig::kinematic()
        };
        assert_eq!(kinematic.validate(), Err(MotorConfigError::LagNeedsServo));
        let lagging = MotorConfig {
            jerk_per_acceleration: f64::INFINITY,
            ..MotorConfig::default()
        };
        assert_eq!(
            lagging.validate(),
            Err(MotorConfigError::NotAtLeast {
                field: "jerk_per_acceleration",
                low: 0.0,
                value: f64::INFINITY
            })
        );
        assert_eq!(
            lagging.validate().unwrap_err().to_string(),
            "motor.jerk_per_acceleration must be a finite number >= 0, got inf"
        );
        assert!(MotorConfig::default().validate().is_ok());
    }
}
