//! The simulated world: one throw per episode, stepped at 100 Hz.
//!
//! Per control step the command is checked, clamped and integrated; the
//! ball is carried through the step in closed form (or RK4 substeps with
//! drag) from event to event: table, net, floor and paddle contacts are
//! solved within the step, never by fixed-step collision detection. The
//! world owns every buffer it records into, sized at construction, so
//! `reset` and `step` never allocate.

use glam::DVec3;
use rally_contract::robot::{CONTROL_DT, JOINT_COUNT, POSITION_LOWER, POSITION_UPPER};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::ball::{BallState, Flight};
use crate::collision::{ClearanceCache, CollisionFlags, CollisionModel};
use crate::config::{ConfigError, InitialPose, SimConfig};
use crate::contact::{RobotContact, RobotPart, RobotShape, outgoing_velocity};
use crate::disturbance::{DelayLine, EpisodeDelays, ball_noise};
use crate::kinematics::{ArmPose, BACKHAND_POSE, CENTRAL_POSE, FOREHAND_POSE};
use crate::motor::{Servo, StepMotion};
use crate::table::{
    FLOOR_Z, NET_HALF_THICKNESS, NET_HALF_WIDTH, NET_HEIGHT, distance_to_opponent_surface,
    over_table,
};
use crate::throws::{Throw, ThrowError, ThrowSampler};

/// A table bounce slower than this (vertical, m/s) leaves the ball rolling:
/// the episode ends instead of bouncing ever more often.
const MIN_BOUNCE_SPEED: f64 = 0.05;
/// More events than this in one step means the ball is trapped.
const MAX_EVENTS_PER_STEP: usize = 32;
/// Samples per flight segment of the returned ball's distance to the
/// opponent's table.
const RETURN_DISTANCE_SAMPLES: usize = 8;

/// Random streams of one episode seed, so that enabling one disturbance
/// does not change the throw or the pose.
const THROW_STREAM: u64 = 0;
const POSE_STREAM: u64 = 1;
const DELAY_STREAM: u64 = 2;
const NOISE_STREAM: u64 = 3;

/// Something that happened to the ball.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BallEvent {
    /// The ball bounced on the robot's half of the table (y < 0).
    TableRobot,
    /// The ball bounced on the opponent's half of the table (y > 0).
    TableOpponent,
    /// The ball touched the net.
    Net,
    /// The ball touched the paddle: a hit.
    Paddle,
    /// The ball reached the floor.
    Floor,
    /// The ball touched an arm link (not a hit).
    Arm,
}

impl BallEvent {
    /// The event's snake_case name, as serialized and logged.
    pub fn name(self) -> &'static str {
        match self {
            BallEvent::TableRobot => "table_robot",
            BallEvent::TableOpponent => "table_opponent",
            BallEvent::Net => "net",
            BallEvent::Paddle => "paddle",
            BallEvent::Floor => "floor",
            BallEvent::Arm => "arm",
        }
    }

    fn bit(self) -> u8 {
        1 << self as u8
    }
}

/// The events of one control step: all of them as bits, and the first.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct StepEvents {
    bits: u8,
    first: Option<BallEvent>,
}

impl StepEvents {
    fn insert(&mut self, event: BallEvent) {
        self.bits |= event.bit();
        self.first.get_or_insert(event);
    }

    /// Whether `event` happened during the step.
    pub fn contains(&self, event: BallEvent) -> bool {
        self.bits & event.bit() != 0
    }

    /// Whether nothing happened to the ball during the step.
    pub fn is_empty(&self) -> bool {
        self.bits == 0
    }

    /// The event that happened first in the step.
    pub fn first(&self) -> Option<BallEvent> {
        self.first
    }

    /// Every event of the step, in `BallEvent` order.
    pub fn all(&self) -> impl Iterator<Item = BallEvent> + '_ {
        [
            BallEvent::TableRobot,
            BallEvent::TableOpponent,
            BallEvent::Net,
            BallEvent::Paddle,
            BallEvent::Floor,
            BallEvent::Arm,
        ]
        .into_iter()
        .filter(|event| self.contains(*event))
    }

    /// Name of the first event, or "none".
    pub fn name(&self) -> &'static str {
        self.first.map_or("none", BallEvent::name)
    }
}

/// Why an episode ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Termination {
    /// The episode goes on.
    Running,
    /// The ball reached the floor.
    Floor,
    /// The ball touched the table after a paddle hit.
    LandedAfterHit,
    /// The ball stopped bouncing on the table without being returned.
    BallSettled,
    /// The episode reached `SimConfig::time_limit_steps` control steps.
    TimeLimit,
    /// The ball state became non-finite or trapped; reported, not propagated.
    InvalidBallState,
}

/// What the policy sees: the contract's observation (8 joint positions and the ball centre),
/// after the configured disturbances.
pub use rally_contract::Observation;

/// Result of one control step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepResult {
    /// What the policy sees after the step.
    pub observation: Observation,
    /// The true (undisturbed) ball state at the end of the step.
    pub ball: BallState,
    /// What happened to the ball during the step.
    pub events: StepEvents,
    /// Whether the arm or paddle touched the table, or two links touched, at the step's end pose.
    pub collisions: CollisionFlags,
    /// The command held a NaN or infinity and was replaced by zero velocity.
    pub invalid_command: bool,
    /// Whether the episode has ended (see [`EpisodeRecord::termination`]).
    pub done: bool,
}

/// What training and evaluation need from one episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    /// The episode's throw.
    pub throw: Throw,
    /// The observation and action delays drawn for the episode (control steps).
    pub delays: EpisodeDelays,
    /// Joint positions at the start of the episode, after any pose perturbation (m, rad).
    pub initial_joints: [f64; JOINT_COUNT],
    /// The paddle touched the ball.
    pub hit: bool,
    /// Hit, and the first bounce after the hit was on the opponent's half (the paper's
    /// success).
    pub success: bool,
    /// A return by the rules: the ball bounced exactly once on the robot's half and
    /// touched nothing else before the hit, and after the hit its first contact was the
    /// opponent's half (no volley, no double bounce, no net or arm first, no second hit).
    pub legal_success: bool,
    /// Ball-link contacts over the episode (none of them a hit).
    pub arm_contacts: u32,
    /// Paddle contacts on the blade's rim rather than a face.
    pub rim_hits: u32,
    /// The rules of a return, followed event by event.
    pub rules: ReturnRules,
    /// The largest realised |acceleration| / limit over all joints and steps.
    pub max_acceleration_ratio: f64,
    /// Control step (1-based: the step during which it happened) of the
    /// first paddle contact.
    pub contact_step: Option<usize>,
    /// Minimum distance between the returned ball's surface and the
    /// opponent's half of the playing surface (None without a hit).
    pub min_return_distance: Option<f64>,
    /// Minimum paddle-table distance over the episode (saturates at
    /// `SimConfig::paddle_table_distance_cap`).
    pub min_paddle_table_distance: f64,
    /// That cap.
    pub distance_cap: f64,
    /// Whether the arm or paddle touched the table at any step.
    pub table_collision: bool,
    /// Whether two links of the arm (or a link and the paddle) touched at any step.
    pub self_collision: bool,
    /// Whether any step's command held a NaN or infinity (replaced by zero velocity).
    pub invalid_command: bool,
    /// Where the thrown ball first touched the table before any hit.
    pub incoming_bounce: Option<DVec3>,
    /// Where the returned ball first came down (table or floor).
    pub landing_point: Option<DVec3>,
    /// Why the episode ended, or `Running`.
    pub termination: Termination,
    /// Per control step, after the step.
    pub joint_positions: Vec<[f64; JOINT_COUNT]>,
    /// The realised velocities at each step's end (the servo's, not the command).
    pub joint_velocities: Vec<[f64; JOINT_COUNT]>,
    /// The commanded velocities of each step, clamped to the velocity limits (a
    /// non-finite command recorded as the zero command that replaced it).
    pub commands: Vec<[f64; JOINT_COUNT]>,
    /// True ball centre after each control step (m, table frame).
    pub ball_positions: Vec<DVec3>,
    /// Paddle-table distance after each control step (m, saturated at `distance_cap`).
    pub paddle_table_distances: Vec<f64>,
    /// Collision flags after each control step.
    pub collisions: Vec<CollisionFlags>,
    /// Ball events of each control step.
    pub events: Vec<StepEvents>,
}

impl EpisodeRecord {
    fn with_capacity(steps: usize, distance_cap: f64) -> EpisodeRecord {
        EpisodeRecord {
            throw: Throw {
                position: DVec3::ZERO,
                velocity: DVec3::ZERO,
                target: DVec3::ZERO,
            },
            delays: EpisodeDelays::default(),
            initial_joints: [0.0; JOINT_COUNT],
            hit: false,
            success: false,
            legal_success: false,
            arm_contacts: 0,
            rim_hits: 0,
            rules: ReturnRules::default(),
            max_acceleration_ratio: 0.0,
            contact_step: None,
            min_return_distance: None,
            min_paddle_table_distance: distance_cap,
            distance_cap,
            table_collision: false,
            self_collision: false,
            invalid_command: false,
            incoming_bounce: None,
            landing_point: None,
            termination: Termination::Running,
            joint_positions: Vec::with_capacity(steps),
            joint_velocities: Vec::with_capacity(steps),
            commands: Vec::with_capacity(steps),
            ball_positions: Vec::with_capacity(steps),
            paddle_table_distances: Vec::with_capacity(steps),
            collisions: Vec::with_capacity(steps),
            events: Vec::with_capacity(steps),
        }
    }

    /// Starts a new episode, keeping the buffers' capacity.
    fn restart(&mut self, throw: Throw, delays: EpisodeDelays, joints: [f64; JOINT_COUNT]) {
        self.throw = throw;
        self.delays = delays;
        self.initial_joints = joints;
        self.hit = false;
        self.success = false;
        self.legal_success = false;
        self.arm_contacts = 0;
        self.rim_hits = 0;
        self.rules = ReturnRules::default();
        self.max_acceleration_ratio = 0.0;
        self.contact_step = None;
        self.min_return_distance = None;
        self.min_paddle_table_distance = self.distance_cap;
        self.table_collision = false;
        self.self_collision = false;
        self.invalid_command = false;
        self.incoming_bounce = None;
        self.landing_point = None;
        self.termination = Termination::Running;
        self.joint_positions.clear();
        self.joint_velocities.clear();
        self.commands.clear();
        self.ball_positions.clear();
        self.paddle_table_distances.clear();
        self.collisions.clear();
        self.events.clear();
    }

    /// Number of control steps taken.
    pub fn steps(&self) -> usize {
        self.joint_positions.len()
    }

    fn note_event(&mut self, event: BallEvent) {
        self.rules.note(event);
        self.legal_success = self.rules.legal();
    }

    fn note_return_distance(&mut self, ball_centre: DVec3, ball_radius: f64) {
        let distance = (distance_to_opponent_surface(ball_centre) - ball_radius).max(0.0);
        let best = self.min_return_distance.get_or_insert(distance);
        *best = best.min(distance);
    }
}

/// The rules of a legal return, followed one ball event at a time: before the first paddle
/// contact the ball bounces exactly once on the robot's half and touches nothing else (no
/// volley, no double bounce, no arm or net); the first contact after that hit is the
/// opponent's half (no net first, no arm, no second hit, no floor).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ReturnRules {
    /// Table bounces on the robot's half before the first hit.
    pub robot_bounces_before_hit: u32,
    /// Whether anything but the robot's half of the table touched the ball before the hit.
    pub touched_before_hit: bool,
    /// Whether the paddle has touched the ball.
    pub hit: bool,
    /// The first contact after the first hit.
    pub first_event_after_hit: Option<BallEvent>,
}

impl ReturnRules {
    /// Takes the next ball event into account.
    pub fn note(&mut self, event: BallEvent) {
        if !self.hit {
            match event {
                BallEvent::TableRobot => self.robot_bounces_before_hit += 1,
                BallEvent::Paddle => self.hit = true,
                _ => self.touched_before_hit = true,
            }
        } else if self.first_event_after_hit.is_none() {
            self.first_event_after_hit = Some(event);
        }
    }

    /// Whether the events so far make a legal return.
    pub fn legal(&self) -> bool {
        self.hit
            && self.robot_bounces_before_hit == 1
            && !self.touched_before_hit
            && self.first_event_after_hit == Some(BallEvent::TableOpponent)
    }

    /// The rules applied to a whole sequence of events.
    pub fn of(events: impl IntoIterator<Item = BallEvent>) -> ReturnRules {
        let mut rules = ReturnRules::default();
        for event in events {
            rules.note(event);
        }
        rules
    }
}

/// Why a world could not be built.
#[derive(Clone, Debug, PartialEq)]
pub enum WorldError {
    /// The configuration was refused.
    InvalidConfig(ConfigError),
}

impl std::fmt::Display for WorldError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            WorldError::InvalidConfig(error) => write!(f, "{error}"),
        }
    }
}

impl std::error::Error for WorldError {}

/// The simulated world. Build once, then `reset` / `step` as often as
/// needed; neither allocates.
#[derive(Clone, Debug)]
pub struct World {
    config: SimConfig,
    flight: Flight,
    sampler: ThrowSampler,
    robot: RobotShape,
    servo: Servo,
    /// The current step's joint motion (rewritten in place by each step).
    motion: StepMotion,
    acceleration_limits: [f64; JOINT_COUNT],
    collision: CollisionModel,
    clearances: ClearanceCache,
    joints: [f64; JOINT_COUNT],
    /// Forward kinematics of `joints`: the step's collision check and the
    /// next step's first contact search share it.
    pose: ArmPose,
    ball: BallState,
    steps_taken: usize,
    delays: EpisodeDelays,
    ball_observations: DelayLine<[f64; 3]>,
    joint_observations: DelayLine<[f64; JOINT_COUNT]>,
    actions: DelayLine<[f64; JOINT_COUNT]>,
    noise: ChaCha8Rng,
    last_observation: Observation,
    record: EpisodeRecord,
}

fn stream(seed: u64, stream: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(stream);
    rng
}

impl World {
    /// A world for `config` (validated first), every buffer sized; its first episode starts at
    /// `reset`.
    pub fn new(config: SimConfig) -> Result<World, WorldError> {
        config.validate().map_err(WorldError::InvalidConfig)?;
        let sampler =
            ThrowSampler::new(&config, config.distribution).map_err(WorldError::InvalidConfig)?;
        let flight = Flight::new(
            config.gravity,
            config.drag_constant(),
            CONTROL_DT,
            config.drag.substeps,
        );
        let record =
            EpisodeRecord::with_capacity(config.time_limit_steps, config.paddle_table_distance_cap);
        let still = BallState {
            position: DVec3::ZERO,
            velocity: DVec3::ZERO,
        };
        Ok(World {
            flight,
            sampler,
            robot: RobotShape::new(config.ball_arm_contact),
            servo: Servo::new(config.motor),
            motion: StepMotion::at_rest(&CENTRAL_POSE),
            acceleration_limits: config.motor.acceleration_limits(),
            collision: CollisionModel::default()
                .with_distance_cap(config.paddle_table_distance_cap),
            clearances: ClearanceCache::default(),
            joints: CENTRAL_POSE,
            pose: ArmPose::new(&CENTRAL_POSE),
            ball: still,
            steps_taken: 0,
            delays: EpisodeDelays::default(),
            ball_observations: DelayLine::new([0.0; 3]),
            joint_observations: DelayLine::new(CENTRAL_POSE),
            actions: DelayLine::new([0.0; JOINT_COUNT]),
            noise: stream(0, NOISE_STREAM),
            last_observation: Observation {
                joints: CENTRAL_POSE,
                ball: [0.0; 3],
            },
            record,
            config,
        })
    }

    /// The configuration the world was built with.
    pub fn config(&self) -> &SimConfig {
        &self.config
    }

    /// Switches off (or back on) the computations skipped because a bound
    /// already decides their outcome. On by default; off is the reference
    /// path the exactness tests compare trajectories against bit for bit.
    pub fn set_culling(&mut self, on: bool) {
        self.collision = if on {
            CollisionModel::default()
        } else {
            CollisionModel::without_culling()
        }
        .with_distance_cap(self.config.paddle_table_distance_cap);
    }

    /// Starts an episode with a throw sampled from the configured
    /// distribution; throw, pose perturbation and disturbances all follow
    /// from `episode_seed`.
    pub fn reset(&mut self, episode_seed: u64) -> Result<Observation, ThrowError> {
        let throw = self.throw_of(episode_seed)?;
        Ok(self.reset_with_throw(episode_seed, throw))
    }

    /// The throw [`World::reset`] starts the episode seeded `episode_seed` with.
    pub fn throw_of(&self, episode_seed: u64) -> Result<Throw, ThrowError> {
        self.sampler.sample(&mut stream(episode_seed, THROW_STREAM))
    }

    /// Starts an episode with a given throw; the pose perturbation and the
    /// disturbances follow from `episode_seed`.
    pub fn reset_with_throw(&mut self, episode_seed: u64, throw: Throw) -> Observation {
        let base = match self.config.initial_pose {
            InitialPose::Forehand => FOREHAND_POSE,
            InitialPose::Backhand => BACKHAND_POSE,
            InitialPose::Central => CENTRAL_POSE,
            InitialPose::Joints(joints) => joints,
            InitialPose::ByDistribution if self.config.distribution.is_forehand() => FOREHAND_POSE,
            InitialPose::ByDistribution if self.config.distribution.is_backhand() => BACKHAND_POSE,
            InitialPose::ByDistribution => CENTRAL_POSE,
        };
        let mut pose_rng = stream(episode_seed, POSE_STREAM);
        let perturbation = self.config.pose_perturbation;
        for (joint, position) in self.joints.iter_mut().enumerate() {
            let half_width = if joint < 2 {
                perturbation.linear
            } else {
                perturbation.angular
            };
            let offset = if half_width > 0.0 {
                pose_rng.random_range(-half_width..=half_width)
            } else {
                0.0
            };
            *position = (base[joint] + offset).clamp(POSITION_LOWER[joint], POSITION_UPPER[joint]);
        }
        self.pose = ArmPose::new(&self.joints);
        self.servo.reset();
        self.motion.rest_at(&self.joints);
        self.clearances.clear();
        self.ball = BallState {
            position: throw.position,
            velocity: throw.velocity,
        };
        self.steps_taken = 0;
        self.delays = EpisodeDelays::draw(
            &self.config.disturbances,
            &mut stream(episode_seed, DELAY_STREAM),
        );
        self.noise = stream(episode_seed, NOISE_STREAM);
        self.ball_observations.reset(self.ball.position.to_array());
        self.joint_observations.reset(self.joints);
        self.actions.reset([0.0; JOINT_COUNT]);
        self.record.restart(throw, self.delays, self.joints);
        self.last_observation = self.observe();
        self.last_observation
    }

    /// The record of the current (or last) episode.
    pub fn record(&self) -> &EpisodeRecord {
        &self.record
    }

    /// The joint motion of the last step (at rest before the first): the servo's exact
    /// trajectory, for checks that sample within a step.
    pub fn motion(&self) -> &StepMotion {
        &self.motion
    }

    /// The robot's shape for ball contacts.
    pub fn robot(&self) -> &RobotShape {
        &self.robot
    }

    /// True joint positions now (m for the linear axes, rad for J1..J6).
    pub fn joints(&self) -> &[f64; JOINT_COUNT] {
        &self.joints
    }

    /// True (undisturbed) ball state now.
    pub fn ball(&self) -> BallState {
        self.ball
    }

    /// Whether the current episode has ended.
    pub fn is_done(&self) -> bool {
        self.record.termination != Termination::Running
    }

    /// Advances one control step with the commanded joint velocities.
    /// After the episode has ended, returns the final state unchanged.
    pub fn step(&mut self, command: &[f64; JOINT_COUNT]) -> StepResult {
        if self.is_done() {
            return StepResult {
                observation: self.last_observation,
                ball: self.ball,
                events: StepEvents::default(),
                collisions: CollisionFlags::default(),
                invalid_command: false,
                done: true,
            };
        }
        let invalid_command = command.iter().any(|value| !value.is_finite());
        let commanded: [f64; JOINT_COUNT] = if invalid_command {
            [0.0; JOINT_COUNT]
        } else {
            std::array::from_fn(|j| {
                command[j].clamp(
                    -rally_contract::robot::VELOCITY_LIMITS[j],
                    rally_contract::robot::VELOCITY_LIMITS[j],
                )
            })
        };
        self.actions.push(commanded);
        let applied = self.actions.delayed(self.delays.action);

        // world -> motion: the servo plans the step's exact joint motion.
        self.servo.step(&self.joints, &applied, &mut self.motion);
        let events = self.advance_ball();
        self.joints = *self.motion.end_positions();
        self.steps_taken += 1;
        let mut ratio: f64 = 0.0;
        for (peak, limit) in self
            .motion
            .peak_accelerations()
            .iter()
            .zip(&self.acceleration_limits)
        {
            ratio = ratio.max(peak / limit);
        }

        self.pose.set(&self.joints);
        let report = self.collision.check_cached(
            &self.pose,
            self.robot.paddle(),
            &self.joints,
            &mut self.clearances,
        );
        let record = &mut self.record;
        record.max_acceleration_ratio = record.max_acceleration_ratio.max(ratio);
        record.invalid_command |= invalid_command;
        record.table_collision |= report.flags.table;
        record.self_collision |= report.flags.self_collision;
        record.min_paddle_table_distance = record
            .min_paddle_table_distance
            .min(report.paddle_table_distance);
        if !self.ball.is_finite() {
            record.termination = Termination::InvalidBallState;
        }
        if record.termination == Termination::Running
            && self.steps_taken >= self.config.time_limit_steps
        {
            record.termination = Termination::TimeLimit;
        }
        record.joint_positions.push(self.joints);
        record.joint_velocities.push(*self.motion.end_velocities());
        record.commands.push(commanded);
        record.ball_positions.push(self.ball.position);
        record
            .paddle_table_distances
            .push(report.paddle_table_distance);
        record.collisions.push(report.flags);
        record.events.push(events);

        self.ball_observations.push(self.ball.position.to_array());
        self.joint_observations.push(self.joints);
        self.last_observation = self.observe();
        StepResult {
            observation: self.last_observation,
            ball: self.ball,
            events,
            collisions: report.flags,
            invalid_command,
            done: self.is_done(),
        }
    }

    fn observe(&mut self) -> Observation {
        let mut ball = self.ball_observations.delayed(self.delays.ball);
        let noise = ball_noise(self.config.disturbances.ball_noise, &mut self.noise);
        for (coordinate, offset) in ball.iter_mut().zip(noise) {
            *coordinate += offset;
        }
        Observation {
            joints: self.joint_observations.delayed(self.delays.robot),
            ball,
        }
    }

    /// Carries the ball through one control step from event to event, the robot moving
    /// along `self.motion`.
    fn advance_ball(&mut self) -> StepEvents {
        let radius = self.config.ball_radius;
        let mut events = StepEvents::default();
        if !self.ball.is_finite() {
            // A non-finite throw handed to reset_with_throw: report, do not fly it.
            self.record.termination = Termination::InvalidBallState;
            return events;
        }
        let mut elapsed = 0.0;
        // Each pass flies one segment or up to one event; one spare pass
        // absorbs the rounding of the summed substeps.
        let passes = self.config.drag.substeps + MAX_EVENTS_PER_STEP + 1;
        for _ in 0..passes {
            if elapsed >= CONTROL_DT || self.is_done() {
                return events;
            }
            let horizon = self.flight.segment(CONTROL_DT - elapsed);
            let state = self.ball;
            let mut earliest: Option<(f64, BallEvent)> = None;
            let mut consider = |tau: f64, event: BallEvent| {
                if earliest.is_none_or(|(best, _)| tau < best) {
                    earliest = Some((tau, event));
                }
            };
            if let Some(tau) = self.flight.descending_crossing(state, horizon, radius) {
                let point = self.flight.advance(state, tau).position;
                if over_table(point) {
                    let side = if point.y < 0.0 {
                        BallEvent::TableRobot
                    } else {
                        BallEvent::TableOpponent
                    };
                    consider(tau, side);
                }
            }
            if let Some(tau) = self
                .flight
                .descending_crossing(state, horizon, FLOOR_Z + radius)
            {
                consider(tau, BallEvent::Floor);
            }
            let net_reach = NET_HALF_THICKNESS + radius;
            if state.position.y.abs() > net_reach {
                let plane = net_reach.copysign(state.position.y);
                if let Some(tau) = self.flight.y_crossing(state, horizon, plane) {
                    let point = self.flight.advance(state, tau).position;
                    if point.x.abs() <= NET_HALF_WIDTH
                        && point.z <= NET_HEIGHT + radius
                        && point.z >= -radius
                    {
                        consider(tau, BallEvent::Net);
                    }
                }
            }
            let robot_horizon = earliest.map_or(horizon, |(tau, _)| tau);
            // `self.pose` is still the pose at the step's start, which is where a
            // search from the step's beginning starts.
            let later_pose;
            let search_pose = if elapsed == 0.0 {
                &self.pose
            } else {
                later_pose = ArmPose::new(&self.motion.positions_at(elapsed));
                &later_pose
            };
            let contact: Option<RobotContact> = self.robot.find_contact(
                &self.flight,
                state,
                radius,
                elapsed,
                robot_horizon,
                &self.motion,
                search_pose,
            );
            if let Some(contact) = &contact {
                let event = match contact.part {
                    RobotPart::Paddle { .. } => BallEvent::Paddle,
                    RobotPart::Link(_) => BallEvent::Arm,
                };
                earliest = Some((contact.time - elapsed, event));
            }
            let flown = earliest.map_or(horizon, |(tau, _)| tau);
            if self.record.hit {
                for sample in 1..=RETURN_DISTANCE_SAMPLES {
                    let tau = flown * sample as f64 / RETURN_DISTANCE_SAMPLES as f64;
                    let centre = self.flight.advance(state, tau).position;
                    self.record.note_return_distance(centre, radius);
                }
            }
            let Some((tau, event)) = earliest else {
                self.ball = self.flight.advance(state, horizon);
                elapsed += horizon;
                continue;
            };
            let mut after = match &contact {
                Some(contact) if matches!(event, BallEvent::Paddle | BallEvent::Arm) => {
                    contact.ball
                }
                _ => self.flight.advance(state, tau),
            };
            elapsed += tau;
            events.insert(event);
            self.record.note_event(event);
            match event {
                BallEvent::TableRobot | BallEvent::TableOpponent => {
                    after.velocity.x *= self.config.table_tangential;
                    after.velocity.y *= self.config.table_tangential;
                    after.velocity.z *= -self.config.table_restitution;
                    if self.record.hit {
                        self.record.success = event == BallEvent::TableOpponent;
                        self.record.landing_point = Some(after.position);
                        self.record.termination = Termination::LandedAfterHit;
                    } else {
                        self.record.incoming_bounce.get_or_insert(after.position);
                        if after.velocity.z < MIN_BOUNCE_SPEED {
                            self.record.termination = Termination::BallSettled;
                        }
                    }
                }
                BallEvent::Net => after.velocity.y *= -self.config.net_restitution,
                BallEvent::Floor => {
                    if self.record.hit {
                        self.record.landing_point = Some(after.position);
                    }
                    self.record.termination = Termination::Floor;
                }
                BallEvent::Arm => {
                    if let Some(contact) = &contact {
                        after.velocity =
                            outgoing_velocity(contact, self.config.arm_restitution, 1.0);
                    }
                    self.record.arm_contacts += 1;
                }
                BallEvent::Paddle => {
                    if let Some(contact) = &contact {
                        after.velocity = outgoing_velocity(
                            contact,
                            self.config.paddle_restitution,
                            self.config.paddle_tangential,
                        );
                        if matches!(contact.part, RobotPart::Paddle { rim: true }) {
                            self.record.rim_hits += 1;
                        }
                    }
                    self.record.hit = true;
                    self.record.contact_step.get_or_insert(self.steps_taken + 1);
                    self.record.note_return_distance(after.position, radius);
                }
            }
            self.ball = after;
        }
        if elapsed < CONTROL_DT && !self.is_done() {
            self.record.termination = Termination::InvalidBallState;
        }
        events
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use BallEvent::*;

    #[test]
    fn a_legal_return_is_one_bounce_a_hit_and_the_opponents_half_first() {
        assert!(ReturnRules::of([TableRobot, Paddle, TableOpponent]).legal());
        let illegal: [&[BallEvent]; 9] = [
            &[Paddle, TableOpponent],                         // volley
            &[TableRobot, TableRobot, Paddle, TableOpponent], // double bounce
            &[TableRobot, Paddle, Net, TableOpponent],        // net first
            &[TableRobot, Paddle, Arm, TableOpponent],        // off the arm
            &[TableRobot, Arm, Paddle, TableOpponent],        // arm before the hit
            &[TableRobot, Paddle, Paddle, TableOpponent],     // double hit
            &[TableRobot, Paddle, TableRobot],                // lands on its own half
            &[TableRobot, Paddle, Floor],                     // long
            &[TableRobot, Net, Paddle, TableOpponent],        // net before the hit
        ];
        for events in illegal {
            assert!(
                !ReturnRules::of(events.iter().copied()).legal(),
                "{events:?}"
            );
        }
        assert!(!ReturnRules::of([TableRobot, Paddle]).legal());
    }
}
