//! The paper's reward terms, each a pure function over one episode's per-step data.
//!
//! An episode's return is sum over terms of weight * value. Penalty values are <= 0 and
//! bonuses >= 0, so every weight in an experiment file is a non-negative size. The per-step
//! penalties (BBR, PH, JA, V, A, J) are the fraction of the episode's steps in violation,
//! so their size does not depend on how long the ball took to arrive. docs/TRAINER.md lists
//! every threshold with its units.

use rally_contract::robot::{
    ACCELERATION_LIMITS, CONTROL_DT, JOINT_COUNT, POSITION_LOWER, POSITION_UPPER, VELOCITY_LIMITS,
};
use serde::{Deserialize, Serialize};

use crate::smoothness::{EpisodeSmoothness, JointRange, acceleration, jerk};
use crate::trace::{EpisodeTrace, Side};

/// Index of J1 (base rotation) and J4 (forearm roll) in the contract's joint order.
const J1: usize = 2;
const J4: usize = 5;
/// The arm joints J1..J6, which the pose rewards compare (the linear axes do not define a
/// stroke).
const ARM: std::ops::Range<usize> = 2..JOINT_COUNT;
/// Count of the arm joints J1..J6, the length of the reference poses.
pub const ARM_JOINTS: usize = JOINT_COUNT - 2;

/// Thresholds of the terms (the `[rewards]` table of an experiment).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RewardThresholds {
    /// BBR: |J1| beyond this (rad) counts as the base rotated too far back.
    pub base_rotation_limit: f64,
    /// PH: a paddle closer than this to the table surface (m) is too close.
    pub paddle_table_min_distance: f64,
    /// JA: within this fraction of a joint's range from either limit is too close.
    pub joint_limit_margin: f64,
    /// V: over this fraction of a joint's velocity limit (rally_contract VELOCITY_LIMITS).
    pub velocity_fraction: f64,
    /// A: over this fraction of a joint's acceleration limit (ACCELERATION_LIMITS).
    pub acceleration_fraction: f64,
    /// J: jerk limit per joint = this (1/s) times its acceleration limit.
    pub jerk_per_acceleration: f64,
    /// DCPS/CPT scale w = min(1, |x1| / this) for a throw landing at x1 (m).
    pub pose_centre_width: f64,
    /// Reference arm poses J1..J6 (rad) for CPS/DCPS; their J1 and J4 signs define the
    /// forehand and backhand halves for CPT.
    pub forehand_pose: [f64; ARM_JOINTS],
    /// The reference backhand pose J1..J6 (rad); default [`BACKHAND_POSE`].
    pub backhand_pose: [f64; ARM_JOINTS],
    /// JW (Rally's, not the paper's): the centre of the joint window, all 8 joints (m, rad);
    /// the simulator's forehand start pose by default.
    pub window_centre: [f64; JOINT_COUNT],
    /// JW: the window's half-width per joint (m, rad); a step with any joint outside
    /// centre +- half-width is in violation. Wide (never binding) by default.
    pub window_half_width: [f64; JOINT_COUNT],
    /// VM / AM / JRM (Rally's): the episode's V, A and per-episode joint range (the
    /// evaluation's readings) are divided by these before they are penalised.
    pub velocity_metric_scale: f64,
    /// AM: the divisor of the episode's A (rad/s^2); default 3.
    pub acceleration_metric_scale: f64,
    /// JRM: the divisor of the episode's joint range (m plus rad); default 10.
    pub joint_range_metric_scale: f64,
}

impl Default for RewardThresholds {
    fn default() -> Self {
        Self {
            base_rotation_limit: 2.0,
            paddle_table_min_distance: 0.05,
            joint_limit_margin: 0.05,
            velocity_fraction: 0.9,
            acceleration_fraction: 1.0,
            jerk_per_acceleration: 20.0,
            pose_centre_width: 0.3,
            window_centre: rally_sim::kinematics::FOREHAND_POSE,
            window_half_width: [100.0; JOINT_COUNT],
            velocity_metric_scale: 3.0,
            acceleration_metric_scale: 3.0,
            joint_range_metric_scale: 10.0,
            forehand_pose: FOREHAND_POSE,
            backhand_pose: BACKHAND_POSE,
        }
    }
}

/// The forearm roll (J4, rad) of the reference forehand pose: the simulator's initial pose
/// has J4 at 0, which belongs to neither side.
const FOREHAND_FOREARM_ROLL: f64 = -0.5;

/// Reference forehand pose J1..J6 (rad), derived from the simulator's initial forehand pose
/// (`rally_sim::kinematics::FOREHAND_POSE`: base turned towards +x, the forehand half) with
/// the forearm rolled to [`FOREHAND_FOREARM_ROLL`] so that J4 has a side. See
/// docs/TRAINER.md.
pub const FOREHAND_POSE: [f64; ARM_JOINTS] = {
    let initial = rally_sim::kinematics::FOREHAND_POSE;
    let mut arm = [0.0; ARM_JOINTS];
    let mut joint = 0;
    while joint < ARM_JOINTS {
        arm[joint] = initial[JOINT_COUNT - ARM_JOINTS + joint];
        joint += 1;
    }
    arm[3] = FOREHAND_FOREARM_ROLL;
    arm
};
/// Reference backhand pose J1..J6 (rad): the forehand pose mirrored in the arm's vertical
/// plane (J1, J4 and J6 change sign), so the paddle meets -x balls with its other face.
pub const BACKHAND_POSE: [f64; ARM_JOINTS] = {
    // 0.0 - x rather than -x: a mirrored 0 stays +0, as it prints in reports.
    let mut arm = FOREHAND_POSE;
    arm[0] = 0.0 - arm[0];
    arm[3] = 0.0 - arm[3];
    arm[5] = 0.0 - arm[5];
    arm
};

/// One number per reward term: an episode's unweighted values, or (as [`RewardWeights`])
/// the weights of a curriculum stage's reward set. One type, so that a term added here is
/// both computed and weighted.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RewardTerms {
    /// ST: +1 for a hit, +1 for a successful return.
    pub st: f64,
    /// IC: self-collision or collision with the table.
    pub ic: f64,
    /// BBR: base joint rotated too far back.
    pub bbr: f64,
    /// PH: paddle too close to the table.
    pub ph: f64,
    /// JA: a joint near its position limit.
    pub ja: f64,
    /// V / A / J: over the velocity, acceleration or jerk limit.
    pub v: f64,
    /// A: minus the fraction of steps over the acceleration limit.
    pub a: f64,
    /// J: minus the fraction of steps over the jerk limit.
    pub j: f64,
    /// Pose rewards.
    pub cps: f64,
    /// DCPS: w (R_side - R_other side), R = 1 - the closest pose distance before contact and w
    /// the side scale.
    pub dcps: f64,
    /// CPT: w (t_side - t_other), t the fraction of steps before contact in a side's half of J1
    /// and J4.
    pub cpt: f64,
    /// DTR = max(1 - d, -2), d the returned ball's closest approach to the opponent's table.
    pub dtr: f64,
    /// Extra reward for a success (the paper's landing bonus).
    pub landing_bonus: f64,
    /// JW (Rally's): the fraction of steps with a joint outside its window around the
    /// window centre; compacts the strokes (the JR column).
    pub jw: f64,
    /// VM, AM, JRM (Rally's, not the paper's): minus the episode's own V (mean over steps
    /// of the largest |v|), A (the same of |dv| / dt) and joint range (sum over joints of
    /// max - min position in the episode), each over its scale: the evaluation's style
    /// columns as continuous penalties.
    pub vm: f64,
    /// AM: minus the episode's A over `acceleration_metric_scale`.
    pub am: f64,
    /// JRM: minus the episode's joint range over `joint_range_metric_scale`.
    pub jrm: f64,
}

/// The weight of every term (a curriculum stage's `rewards`); absent terms are off.
pub type RewardWeights = RewardTerms;

/// How many reward terms there are ([`RewardTerms::to_array`]).
pub const REWARD_TERM_COUNT: usize = 17;

/// The methods that go over every term, from the one list of the terms in declaration
/// order (ST first, JRM last); a new term is a compile error in `to_array` until it is
/// added here.
macro_rules! reward_term_methods {
    ($first:ident $(, $term:ident)* $(,)?) => {
        impl RewardTerms {
            /// The terms in declaration order, as the MPI wire carries them.
            pub fn to_array(&self) -> [f64; REWARD_TERM_COUNT] {
                let Self { $first $(, $term)* } = *self;
                [$first $(, $term)*]
            }

            /// The inverse of [`RewardTerms::to_array`].
            pub fn from_array(terms: [f64; REWARD_TERM_COUNT]) -> Self {
                let [$first $(, $term)*] = terms;
                Self { $first $(, $term)* }
            }

            /// The episode return: `self` as weights applied to the values `t`, summed
            /// in declaration order.
            pub fn total(&self, t: &RewardTerms) -> f64 {
                self.$first * t.$first $(+ self.$term * t.$term)*
            }
        }
    };
}

reward_term_methods!(
    st,
    ic,
    bbr,
    ph,
    ja,
    v,
    a,
    j,
    cps,
    dcps,
    cpt,
    dtr,
    landing_bonus,
    jw,
    vm,
    am,
    jrm,
);

/// Every term's unweighted value for one episode (the reference definitions; [`score_episode`]
/// computes the same in one pass).
pub fn reward_terms(trace: &EpisodeTrace, th: &RewardThresholds) -> RewardTerms {
    RewardTerms {
        st: sparse_task(trace.hit, trace.success),
        ic: collision_penalty(trace.collision),
        bbr: base_rotation_penalty(trace.joint_positions, th.base_rotation_limit),
        ph: paddle_height_penalty(trace.paddle_table_distance, th.paddle_table_min_distance),
        ja: joint_limit_penalty(trace.joint_positions, th.joint_limit_margin),
        v: velocity_penalty(trace.joint_velocities, th.velocity_fraction),
        a: acceleration_penalty(trace.joint_velocities, th.acceleration_fraction),
        j: jerk_penalty(trace.joint_velocities, th.jerk_per_acceleration),
        cps: conditional_pose_state(trace, th),
        dcps: dense_conditional_pose_state(trace, th),
        cpt: conditional_pose_timesteps(trace, th),
        dtr: distance_to_table(trace.return_table_distance),
        landing_bonus: landing_bonus(trace.success),
        jw: joint_window_penalty(trace.joint_positions, th),
        vm: -crate::smoothness::episode_smoothness(trace.joint_velocities).velocity
            / th.velocity_metric_scale,
        am: -crate::smoothness::episode_smoothness(trace.joint_velocities).acceleration
            / th.acceleration_metric_scale,
        jrm: {
            let mut range = JointRange::default();
            range.extend(trace.joint_positions);
            -range.sum_of_ranges() / th.joint_range_metric_scale
        },
    }
}

/// JW: minus the fraction of steps with any joint outside `window_centre` +- `window_half_width`.
pub fn joint_window_penalty(positions: &[[f64; JOINT_COUNT]], th: &RewardThresholds) -> f64 {
    violation_fraction(positions.len(), |t| {
        (0..JOINT_COUNT)
            .any(|j| (positions[t][j] - th.window_centre[j]).abs() > th.window_half_width[j])
    })
}

/// Everything a rollout derives from a finished episode's trace.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EpisodeScores {
    /// The unweighted reward terms.
    pub terms: RewardTerms,
    /// The paper's V, A and J figures of the episode.
    pub smoothness: EpisodeSmoothness,
    /// The joint position extremes of the episode, for JR.
    pub joint_range: JointRange,
}

/// [`reward_terms`], [`episode_smoothness`](crate::smoothness::episode_smoothness) and
/// [`JointRange::extend`] over the trace in one pass: the separate definitions take the
/// finite differences of the velocities four times and walk the positions five times,
/// which cost a rollout more than 5% of its time. Every value is computed with the same
/// operations in the same order as those definitions, so the results are bit-identical
/// (tests/episode_scores.rs compares them on simulated episodes).
pub fn score_episode(trace: &EpisodeTrace, th: &RewardThresholds) -> EpisodeScores {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the running CPU supports AVX2, checked just above.
        return unsafe { score_episode_avx2(trace, th) };
    }
    score_episode_body(trace, th)
}

/// The same code compiled for 4-wide f64 registers: IEEE operations round the same
/// whatever the width (no FMA is enabled, and Rust never contracts by itself).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn score_episode_avx2(trace: &EpisodeTrace, th: &RewardThresholds) -> EpisodeScores {
    score_episode_body(trace, th)
}

#[inline(always)]
fn score_episode_body(trace: &EpisodeTrace, th: &RewardThresholds) -> EpisodeScores {
    let positions = trace.joint_positions;
    let velocities = trace.joint_velocities;
    let (n, n_velocities) = (positions.len(), velocities.len());
    let velocity_limit: [f64; JOINT_COUNT] =
        std::array::from_fn(|j| th.velocity_fraction * VELOCITY_LIMITS[j]);
    let acceleration_limit: [f64; JOINT_COUNT] =
        std::array::from_fn(|j| th.acceleration_fraction * ACCELERATION_LIMITS[j]);
    let jerk_limit: [f64; JOINT_COUNT] =
        std::array::from_fn(|j| th.jerk_per_acceleration * ACCELERATION_LIMITS[j]);
    let (near_lower, near_upper): ([f64; JOINT_COUNT], [f64; JOINT_COUNT]) = {
        let band = |j: usize| th.joint_limit_margin * (POSITION_UPPER[j] - POSITION_LOWER[j]);
        (
            std::array::from_fn(|j| POSITION_LOWER[j] + band(j)),
            std::array::from_fn(|j| POSITION_UPPER[j] - band(j)),
        )
    };

    let (mut bbr, mut ja, mut jw) = (0usize, 0usize, 0usize);
    let mut range = JointRange::default();
    for p in positions {
        bbr += usize::from(p[J1].abs() > th.base_rotation_limit);
        let mut near = false;
        for j in 0..JOINT_COUNT {
            near |= p[j] < near_lower[j] || p[j] > near_upper[j];
        }
        ja += usize::from(near);
        let mut outside = false;
        for ((x, centre), half_width) in p.iter().zip(&th.window_centre).zip(&th.window_half_width)
        {
            outside |= (x - centre).abs() > *half_width;
        }
        jw += usize::from(outside);
        range.include(p);
    }

    // Velocity terms over every step, acceleration from the 2nd, jerk from the 3rd; the
    // sums start where `Iterator::sum` starts and add in step order. Acceleration and
    // jerk are the expressions of `smoothness::acceleration` and `smoothness::jerk`.
    let (mut v_count, mut a_count, mut j_count) = (0usize, 0usize, 0usize);
    let (mut v_sum, mut a_sum, mut j_sum) = (-0.0f64, -0.0f64, -0.0f64);
    for (t, v) in velocities.iter().enumerate() {
        let (largest, over) = largest_and_over(v, &velocity_limit);
        v_count += usize::from(over);
        v_sum += largest;
        if t >= 1 {
            let previous = &velocities[t - 1];
            let a: [f64; JOINT_COUNT] = std::array::from_fn(|j| (v[j] - previous[j]) / CONTROL_DT);
            let (largest, over) = largest_and_over(&a, &acceleration_limit);
            a_count += usize::from(over);
            a_sum += largest;
            if t >= 2 {
                let before = &velocities[t - 2];
                let jk: [f64; JOINT_COUNT] = std::array::from_fn(|j| {
                    (v[j] - 2.0 * previous[j] + before[j]) / (CONTROL_DT * CONTROL_DT)
                });
                let (largest, over) = largest_and_over(&jk, &jerk_limit);
                j_count += usize::from(over);
                j_sum += largest;
            }
        }
    }

    let (forehand, backhand, cpt) = pose_terms(trace, th);
    let side = Side::of_landing_x(trace.landing_x);
    let mean = |sum: f64, count: usize| if count == 0 { 0.0 } else { sum / count as f64 };
    let smoothness = EpisodeSmoothness {
        velocity: mean(v_sum, n_velocities),
        acceleration: mean(a_sum, n_velocities.saturating_sub(1)),
        jerk: mean(j_sum, n_velocities.saturating_sub(2)),
    };
    EpisodeScores {
        terms: RewardTerms {
            st: sparse_task(trace.hit, trace.success),
            ic: collision_penalty(trace.collision),
            bbr: fraction_of(bbr, n),
            ph: paddle_height_penalty(trace.paddle_table_distance, th.paddle_table_min_distance),
            ja: fraction_of(ja, n),
            v: fraction_of(v_count, n_velocities),
            a: fraction_of(a_count, n_velocities.saturating_sub(1)),
            j: fraction_of(j_count, n_velocities.saturating_sub(2)),
            cps: match side {
                Side::Forehand => forehand,
                Side::Backhand => backhand,
            },
            dcps: scaled_side_advantage(trace, th, forehand, backhand),
            cpt,
            dtr: distance_to_table(trace.return_table_distance),
            landing_bonus: landing_bonus(trace.success),
            jw: fraction_of(jw, n),
            vm: -smoothness.velocity / th.velocity_metric_scale,
            am: -smoothness.acceleration / th.acceleration_metric_scale,
            jrm: -range.sum_of_ranges() / th.joint_range_metric_scale,
        },
        smoothness,
        joint_range: range,
    }
}

/// `pose_state_rewards` and CPT in one pass over the steps up to contact. The minimum
/// distance is the square root of the minimum squared distance: a correctly rounded
/// square root is monotonic, so that is bit for bit the minimum of the square roots, with
/// one root per pose instead of one per step.
fn pose_terms(trace: &EpisodeTrace, th: &RewardThresholds) -> (f64, f64, f64) {
    let steps = trace.steps_until_contact();
    if steps == 0 {
        return (0.0, 0.0, 0.0);
    }
    let squared_distance = |p: &[f64; JOINT_COUNT], pose: &[f64; ARM_JOINTS]| {
        p[ARM]
            .iter()
            .zip(pose)
            .map(|(a, b)| (a - b).powi(2))
            .sum::<f64>()
    };
    let (mut nearest_forehand, mut nearest_backhand) = (f64::INFINITY, f64::INFINITY);
    let (mut in_forehand, mut in_backhand) = (0usize, 0usize);
    for p in &trace.joint_positions[..steps] {
        nearest_forehand = nearest_forehand.min(squared_distance(p, &th.forehand_pose));
        nearest_backhand = nearest_backhand.min(squared_distance(p, &th.backhand_pose));
        in_forehand += usize::from(in_half(p, &th.forehand_pose));
        in_backhand += usize::from(in_half(p, &th.backhand_pose));
    }
    let forehand = 1.0 - nearest_forehand.sqrt();
    let backhand = 1.0 - nearest_backhand.sqrt();
    let fraction = |count: usize| count as f64 / steps as f64;
    let cpt = scaled_side_advantage(trace, th, fraction(in_forehand), fraction(in_backhand));
    (forehand, backhand, cpt)
}

const _: () = assert!(JOINT_COUNT == 8, "largest_and_over reduces 8 lanes");

/// max over the joints of |x_j| (0 for none above 0) and whether any |x_j| exceeds its
/// limit, as the definitions' `fold(0.0, f64::max)` and `any` compute them. The select
/// `if x > m` ignores a NaN exactly as `f64::max` does (the running value starts at 0 and
/// is never NaN) but, unlike `f64::max`, compiles to vector max instructions; a maximum is
/// exact, so reducing the lanes as a tree gives the same value as the fold.
#[inline(always)]
fn largest_and_over(values: &[f64; JOINT_COUNT], limit: &[f64; JOINT_COUNT]) -> (f64, bool) {
    let select = |m: f64, x: f64| if x > m { x } else { m };
    let abs: [f64; JOINT_COUNT] = std::array::from_fn(|j| values[j].abs());
    let mut over = false;
    for j in 0..JOINT_COUNT {
        over |= abs[j] > limit[j];
    }
    let lanes: [f64; 4] = std::array::from_fn(|j| select(select(0.0, abs[j]), abs[j + 4]));
    let pairs = [select(lanes[0], lanes[2]), select(lanes[1], lanes[3])];
    (select(pairs[0], pairs[1]), over)
}

/// ST: 1 for a hit plus 1 for a success.
pub fn sparse_task(hit: bool, success: bool) -> f64 {
    f64::from(u8::from(hit)) + f64::from(u8::from(success))
}

/// IC: -1 if the robot collided with itself or the table at any step, else 0.
pub fn collision_penalty(collision: &[bool]) -> f64 {
    if collision.iter().any(|&c| c) {
        -1.0
    } else {
        0.0
    }
}

/// Minus the fraction of `steps` for which `violated` holds (0 for no steps).
fn violation_fraction(steps: usize, violated: impl Fn(usize) -> bool) -> f64 {
    fraction_of((0..steps).filter(|&t| violated(t)).count(), steps)
}

/// Minus `violations` over `steps` (0 for no steps).
fn fraction_of(violations: usize, steps: usize) -> f64 {
    if steps == 0 {
        return 0.0;
    }
    -(violations as f64) / steps as f64
}

/// BBR: minus the fraction of steps with |J1| > `limit` (rad).
pub fn base_rotation_penalty(positions: &[[f64; JOINT_COUNT]], limit: f64) -> f64 {
    violation_fraction(positions.len(), |t| positions[t][J1].abs() > limit)
}

/// PH: minus the fraction of steps with the paddle closer than `min_distance` (m) to the table.
pub fn paddle_height_penalty(paddle_table_distance: &[f64], min_distance: f64) -> f64 {
    violation_fraction(paddle_table_distance.len(), |t| {
        paddle_table_distance[t] < min_distance
    })
}

/// JA: minus the fraction of steps with any joint within `margin` x its range of a limit.
pub fn joint_limit_penalty(positions: &[[f64; JOINT_COUNT]], margin: f64) -> f64 {
    violation_fraction(positions.len(), |t| {
        (0..JOINT_COUNT).any(|j| {
            let band = margin * (POSITION_UPPER[j] - POSITION_LOWER[j]);
            positions[t][j] < POSITION_LOWER[j] + band || positions[t][j] > POSITION_UPPER[j] - band
        })
    })
}

/// V: minus the fraction of steps with any |v_j| > `fraction` x VELOCITY_LIMITS[j].
pub fn velocity_penalty(velocities: &[[f64; JOINT_COUNT]], fraction: f64) -> f64 {
    violation_fraction(velocities.len(), |t| {
        (0..JOINT_COUNT).any(|j| velocities[t][j].abs() > fraction * VELOCITY_LIMITS[j])
    })
}

/// A: minus the fraction of steps (from the second) with any |a_j| > `fraction` x
/// ACCELERATION_LIMITS[j].
pub fn acceleration_penalty(velocities: &[[f64; JOINT_COUNT]], fraction: f64) -> f64 {
    violation_fraction(velocities.len().saturating_sub(1), |t| {
        let a = acceleration(velocities, t + 1);
        (0..JOINT_COUNT).any(|j| a[j].abs() > fraction * ACCELERATION_LIMITS[j])
    })
}

/// J: minus the fraction of steps (from the third) with any |jerk_j| > `per_acceleration`
/// x ACCELERATION_LIMITS[j].
pub fn jerk_penalty(velocities: &[[f64; JOINT_COUNT]], per_acceleration: f64) -> f64 {
    violation_fraction(velocities.len().saturating_sub(2), |t| {
        let jk = jerk(velocities, t + 2);
        (0..JOINT_COUNT).any(|j| jk[j].abs() > per_acceleration * ACCELERATION_LIMITS[j])
    })
}

/// The closest (L2 in joint space, rad) the arm came to `pose` in the first `steps` steps.
pub fn min_pose_distance(
    positions: &[[f64; JOINT_COUNT]],
    steps: usize,
    pose: &[f64; ARM_JOINTS],
) -> f64 {
    positions[..steps.min(positions.len())]
        .iter()
        .map(|p| {
            p[ARM]
                .iter()
                .zip(pose)
                .map(|(a, b)| (a - b).powi(2))
                .sum::<f64>()
                .sqrt()
        })
        .fold(f64::INFINITY, f64::min)
}

/// R_CPS of each side, 1 - d (d the minimum pose distance before contact); with no steps the
/// distance is infinite and the value -inf is replaced by 0 (no evidence either way).
fn pose_state_rewards(trace: &EpisodeTrace, th: &RewardThresholds) -> (f64, f64) {
    let steps = trace.steps_until_contact();
    if steps == 0 {
        return (0.0, 0.0);
    }
    let forehand = 1.0 - min_pose_distance(trace.joint_positions, steps, &th.forehand_pose);
    let backhand = 1.0 - min_pose_distance(trace.joint_positions, steps, &th.backhand_pose);
    (forehand, backhand)
}

/// The DCPS/CPT scale: w = min(1, |x1| / width), small for throws near the centre line.
pub fn pose_scale(landing_x: f64, centre_width: f64) -> f64 {
    (landing_x.abs() / centre_width).min(1.0)
}

/// w (value of the throw's side - value of the other side), the shape DCPS and CPT share.
fn scaled_side_advantage(
    trace: &EpisodeTrace,
    th: &RewardThresholds,
    forehand: f64,
    backhand: f64,
) -> f64 {
    let w = pose_scale(trace.landing_x, th.pose_centre_width);
    match Side::of_landing_x(trace.landing_x) {
        Side::Forehand => w * (forehand - backhand),
        Side::Backhand => w * (backhand - forehand),
    }
}

/// CPS: 1 - d to the reference pose of the side the throw lands on.
pub fn conditional_pose_state(trace: &EpisodeTrace, th: &RewardThresholds) -> f64 {
    let (forehand, backhand) = pose_state_rewards(trace, th);
    match Side::of_landing_x(trace.landing_x) {
        Side::Forehand => forehand,
        Side::Backhand => backhand,
    }
}

/// DCPS: w (R_side - R_other side).
pub fn dense_conditional_pose_state(trace: &EpisodeTrace, th: &RewardThresholds) -> f64 {
    let (forehand, backhand) = pose_state_rewards(trace, th);
    scaled_side_advantage(trace, th, forehand, backhand)
}

/// Whether a pose lies in the reference pose's half of the J1 and J4 ranges (both joints'
/// ranges are symmetric about 0, so a half is a sign).
fn in_half(position: &[f64; JOINT_COUNT], reference: &[f64; ARM_JOINTS]) -> bool {
    let same_sign = |value: f64, reference: f64| value * reference > 0.0;
    same_sign(position[J1], reference[J1 - 2]) && same_sign(position[J4], reference[J4 - 2])
}

/// CPT: w (t_side - t_other), t the fraction of steps before contact spent in that side's
/// half of J1 and J4.
pub fn conditional_pose_timesteps(trace: &EpisodeTrace, th: &RewardThresholds) -> f64 {
    let steps = trace.steps_until_contact();
    if steps == 0 {
        return 0.0;
    }
    let fraction = |reference: &[f64; ARM_JOINTS]| {
        trace.joint_positions[..steps]
            .iter()
            .filter(|p| in_half(p, reference))
            .count() as f64
            / steps as f64
    };
    let (forehand, backhand) = (fraction(&th.forehand_pose), fraction(&th.backhand_pose));
    scaled_side_advantage(trace, th, forehand, backhand)
}

/// DTR: max(1 - d, -2); an unreturned ball gets the floor, -2.
pub fn distance_to_table(return_table_distance: Option<f64>) -> f64 {
    match return_table_distance {
        Some(d) => (1.0 - d).max(-2.0),
        None => -2.0,
    }
}

/// Landing bonus: 1 for a success.
pub fn landing_bonus(success: bool) -> f64 {
    if success { 1.0 } else { 0.0 }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rest() -> [f64; JOINT_COUNT] {
        let mut p = [0.0; JOINT_COUNT];
        p[0] = 0.0;
        p[1] = -1.8;
        p
    }

    fn with_arm(arm: [f64; ARM_JOINTS]) -> [f64; JOINT_COUNT] {
        let mut p = rest();
        p[ARM].copy_from_slice(&arm);
        p
    }

    struct Owned {
        positions: Vec<[f64; JOINT_COUNT]>,
        velocities: Vec<[f64; JOINT_COUNT]>,
        distance: Vec<f64>,
        collision: Vec<bool>,
    }

    impl Owned {
        fn at_rest(steps: usize) -> Self {
            Self {
                positions: vec![rest(); steps],
                velocities: vec![[0.0; JOINT_COUNT]; steps],
                distance: vec![0.5; steps],
                collision: vec![false; steps],
            }
        }

        fn trace(&self, landing_x: f64, contact_step: Option<usize>) -> EpisodeTrace<'_> {
            EpisodeTrace {
                joint_positions: &self.positions,
                joint_velocities: &self.velocities,
                paddle_table_distance: &self.distance,
                collision: &self.collision,
                hit: contact_step.is_some(),
                success: false,
                legal_success: false,
                arm_contacts: 0,
                max_acceleration_ratio: 0.0,
                contact_step,
                return_table_distance: None,
                landing_x,
                landing_y: -0.6,
                throw_vy: -6.0,
                invalid_state: false,
            }
        }
    }

    #[test]
    fn sparse_task_counts_hit_and_success() {
        assert_eq!(sparse_task(false, false), 0.0);
        assert_eq!(sparse_task(true, false), 1.0);
        assert_eq!(sparse_task(true, true), 2.0);
    }

    #[test]
    fn collision_penalty_is_one_per_episode() {
        assert_eq!(collision_penalty(&[false, false]), 0.0);
        assert_eq!(collision_penalty(&[false, true, true]), -1.0);
        assert_eq!(collision_penalty(&[]), 0.0);
    }

    #[test]
    fn base_rotation_penalty_counts_steps_past_the_limit() {
        let mut p = vec![rest(); 4];
        p[1][J1] = 2.5;
        p[2][J1] = -2.1;
        p[3][J1] = 1.9;
        assert_eq!(base_rotation_penalty(&p, 2.0), -0.5);
        assert_eq!(base_rotation_penalty(&p, 3.0), 0.0);
    }

    #[test]
    fn paddle_height_penalty_counts_low_steps() {
        assert_eq!(paddle_height_penalty(&[0.2, 0.01, 0.04, 0.3], 0.05), -0.5);
        assert_eq!(paddle_height_penalty(&[], 0.05), 0.0);
    }

    #[test]
    fn joint_limit_penalty_flags_any_joint_near_either_limit() {
        let mut p = vec![rest(); 4];
        // J2 range 3.84 rad, 5% band 0.192 rad.
        p[1][3] = POSITION_UPPER[3] - 0.1;
        p[2][0] = POSITION_LOWER[0] + 0.01;
        assert_eq!(joint_limit_penalty(&p, 0.05), -0.5);
        assert_eq!(joint_limit_penalty(&p, 0.0), 0.0);
    }

    #[test]
    fn velocity_penalty_is_relative_to_the_contract_limits() {
        let mut v = vec![[0.0; JOINT_COUNT]; 2];
        v[0][7] = 0.95 * VELOCITY_LIMITS[7];
        assert_eq!(velocity_penalty(&v, 0.9), -0.5);
        assert_eq!(velocity_penalty(&v, 1.0), 0.0);
    }

    #[test]
    fn acceleration_and_jerk_penalties_use_finite_differences() {
        let mut v = vec![[0.0; JOINT_COUNT]; 5];
        // J1 jumps by 0.5 rad/s at step 2: a = 50 rad/s^2 > 30; jerk 5000 > 20*30.
        for row in v.iter_mut().skip(2) {
            row[J1] = 0.5;
        }
        assert_eq!(acceleration_penalty(&v, 1.0), -0.25);
        assert_eq!(acceleration_penalty(&v, 2.0), 0.0);
        // Jerk at t=2 (+5000) and t=3 (-5000): 2 of 3 steps.
        assert!((jerk_penalty(&v, 20.0) + 2.0 / 3.0).abs() < 1e-12);
        assert_eq!(jerk_penalty(&v, 200.0), 0.0);
    }

    #[test]
    fn the_reference_poses_are_the_simulators_forehand_pose_with_a_rolled_forearm_and_its_mirror() {
        assert_eq!(FOREHAND_POSE, [-1.2, 0.4, 0.3, -0.5, -0.7, 0.0]);
        assert_eq!(BACKHAND_POSE, [1.2, 0.4, 0.3, 0.5, -0.7, 0.0]);
        assert!(BACKHAND_POSE[5].is_sign_positive());
    }

    #[test]
    fn pose_distance_is_the_minimum_l2_over_arm_joints_before_contact() {
        let mut o = Owned::at_rest(3);
        o.positions[1] = with_arm(FOREHAND_POSE);
        o.positions[1][0] = 0.7; // linear axes do not count
        let mut twisted = FOREHAND_POSE;
        twisted[5] += 3.0;
        o.positions[2] = with_arm(twisted);
        assert_eq!(min_pose_distance(&o.positions, 3, &FOREHAND_POSE), 0.0);
        assert_eq!(min_pose_distance(&o.positions[2..], 1, &FOREHAND_POSE), 3.0);
        let th = RewardThresholds::default();
        // Forehand throw: CPS = 1 - 0.
        assert_eq!(conditional_pose_state(&o.trace(0.5, None), &th), 1.0);
        // Contact at step 0: only the rest pose counts.
        let d_rest = min_pose_distance(&o.positions, 1, &FOREHAND_POSE);
        assert_eq!(
            conditional_pose_state(&o.trace(0.5, Some(0)), &th),
            1.0 - d_rest
        );
    }

    #[test]
    fn dcps_rewards_the_right_pose_and_penalizes_the_wrong_one_scaled_by_w() {
        let mut o = Owned::at_rest(2);
        o.positions[1] = with_arm(FOREHAND_POSE);
        let th = RewardThresholds::default();
        let gap = min_pose_distance(&o.positions, 2, &BACKHAND_POSE);
        let far = dense_conditional_pose_state(&o.trace(0.6, None), &th);
        assert!((far - gap).abs() < 1e-12, "{far} vs {gap}");
        let wrong = dense_conditional_pose_state(&o.trace(-0.6, None), &th);
        assert!((wrong + gap).abs() < 1e-12);
        // Near the centre the scale shrinks linearly.
        let near = dense_conditional_pose_state(&o.trace(0.15, None), &th);
        assert!((near - 0.5 * gap).abs() < 1e-12);
        assert_eq!(pose_scale(0.0, 0.3), 0.0);
        assert_eq!(pose_scale(-0.9, 0.3), 1.0);
    }

    #[test]
    fn cpt_compares_time_in_the_j1_j4_halves() {
        let mut o = Owned::at_rest(4);
        o.positions[0] = with_arm([-0.3, 0.0, 0.0, -0.4, 0.0, 0.0]); // forehand half
        o.positions[1] = with_arm([-0.3, 0.0, 0.0, -0.4, 0.0, 0.0]); // forehand half
        o.positions[2] = with_arm([0.3, 0.0, 0.0, 0.4, 0.0, 0.0]); // backhand half
        o.positions[3] = with_arm([-0.3, 0.0, 0.0, 0.4, 0.0, 0.0]); // neither
        let th = RewardThresholds::default();
        assert!((conditional_pose_timesteps(&o.trace(0.7, None), &th) - 0.25).abs() < 1e-12);
        assert!((conditional_pose_timesteps(&o.trace(-0.7, None), &th) + 0.25).abs() < 1e-12);
        // Only steps up to contact count: contact at step 0 -> all forehand.
        assert_eq!(conditional_pose_timesteps(&o.trace(0.7, Some(0)), &th), 1.0);
    }

    #[test]
    fn dtr_is_clamped_and_floors_unreturned_balls() {
        assert_eq!(distance_to_table(Some(0.0)), 1.0);
        assert_eq!(distance_to_table(Some(0.25)), 0.75);
        assert_eq!(distance_to_table(Some(10.0)), -2.0);
        assert_eq!(distance_to_table(None), -2.0);
    }

    #[test]
    fn landing_bonus_and_weighted_total() {
        assert_eq!(landing_bonus(true), 1.0);
        assert_eq!(landing_bonus(false), 0.0);
        let terms = RewardTerms {
            st: 2.0,
            ic: -1.0,
            v: -0.5,
            landing_bonus: 1.0,
            ..RewardTerms::default()
        };
        let weights = RewardWeights {
            st: 1.0,
            ic: 0.5,
            v: 2.0,
            landing_bonus: 0.25,
            ..RewardWeights::default()
        };
        assert_eq!(weights.total(&terms), 2.0 - 0.5 - 1.0 + 0.25);
    }

    #[test]
    fn terms_survive_the_array_round_trip_in_declaration_order() {
        let terms = RewardTerms::from_array(std::array::from_fn(|i| i as f64 + 0.5));
        assert_eq!(terms.st, 0.5);
        assert_eq!(terms.ic, 1.5);
        assert_eq!(terms.jrm, REWARD_TERM_COUNT as f64 - 0.5);
        assert_eq!(RewardTerms::from_array(terms.to_array()), terms);
        // Every term is its own slot: weighting one slot at a time picks each value once.
        for i in 0..REWARD_TERM_COUNT {
            let mut weights = [0.0; REWARD_TERM_COUNT];
            weights[i] = 1.0;
            assert_eq!(
                RewardTerms::from_array(weights).total(&terms),
                i as f64 + 0.5
            );
        }
    }

    #[test]
    fn all_terms_of_an_idle_miss() {
        let o = Owned::at_rest(10);
        let terms = reward_terms(&o.trace(0.4, None), &RewardThresholds::default());
        assert_eq!(terms.st, 0.0);
        assert_eq!(terms.ic, 0.0);
        assert_eq!(terms.v, 0.0);
        assert_eq!(terms.a, 0.0);
        assert_eq!(terms.j, 0.0);
        assert_eq!(terms.dtr, -2.0);
        assert_eq!(terms.landing_bonus, 0.0);
    }
}
