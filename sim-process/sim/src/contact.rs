//! Ball-robot contact: when and where the ball first touches the moving paddle or one of
//! the arm's links within a control step, and the velocity it leaves with.
//!
//! Within a step every joint follows the servo's planned motion ([`StepMotion`]: constant
//! acceleration segments, known in closed form) and the ball its flight law, so both
//! motions are exact. The first contact is found by conservative advancement on the gap
//! g(t) between the ball and the nearest robot part: |g'| never exceeds the ball's speed
//! bound plus the robot's point-speed bound L = sum_j peak|v_j| lever_j (every link point
//! lies within the paddle's lever arms of each joint's axis), so advancing by g / L can
//! never step over a contact, whatever the speeds (no tunnelling). The paddle's gap is a
//! parry point projection onto its cylinder (faces and rim), a link's the distance to its
//! capsule's segment.

use glam::DVec3;
use rally_contract::robot::JOINT_COUNT;

use crate::ball::{BallState, Flight};
use crate::collision::{LINK_MOVED_BY, LINK_RADII, link_segments};
use crate::kinematics::{ArmPose, lever_arms, paddle_bounding_radius};
use crate::motor::StepMotion;
use crate::paddle::Paddle;

/// Gap at which the ball counts as touching.
pub const CONTACT_TOLERANCE: f64 = 1e-5;
/// Bound on advancement iterations for one search. Each iteration either closes a positive
/// gap geometrically or steps past a separating contact, so real searches stay far below.
const MAX_ADVANCEMENT_ITERATIONS: usize = 100_000;
/// Every link's bit.
const ALL_LINKS: u8 = 0b1_1111;
/// Covers the rounding of the link segments' lengths in the bounding spheres.
const SPHERE_MARGIN: f64 = 1e-9;

/// Which part of the robot the ball touched.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RobotPart {
    /// The paddle's blade; `rim` when the contact point is on its edge, not a face.
    Paddle {
        /// Whether the contact point is on the blade's edge.
        rim: bool,
    },
    /// An arm link, by its index in `collision::LINK_NAMES`.
    Link(usize),
}

/// One ball-robot contact.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RobotContact {
    /// Time since the start of the control step.
    pub time: f64,
    /// Ball state at the contact, before the response.
    pub ball: BallState,
    /// Closest surface point and the unit normal from it to the ball.
    pub point: DVec3,
    /// Unit normal from that point toward the ball centre.
    pub normal: DVec3,
    /// Velocity of the touched surface at the contact point.
    pub surface_velocity: DVec3,
    /// Which part was touched.
    pub part: RobotPart,
}

/// The robot's shape for ball contacts: the paddle and, unless switched off, the links.
#[derive(Clone, Debug)]
pub struct RobotShape {
    paddle: Paddle,
    lever_arms: [f64; JOINT_COUNT],
    links: bool,
}

impl RobotShape {
    /// `links`: whether the ball collides with the arm's links as well as the paddle.
    pub fn new(links: bool) -> RobotShape {
        RobotShape {
            paddle: Paddle::default(),
            lever_arms: lever_arms(),
            links,
        }
    }

    /// The paddle's shape.
    pub fn paddle(&self) -> &Paddle {
        &self.paddle
    }

    /// Upper bound of the speed of any robot point for these peak joint speeds.
    pub fn speed_bound(&self, peak_speeds: &[f64; JOINT_COUNT]) -> f64 {
        peak_speeds
            .iter()
            .zip(&self.lever_arms)
            .map(|(speed, lever)| speed * lever)
            .sum()
    }

    /// The smallest ball-surface gap over the robot's parts at `pose`, with its part, the
    /// closest surface point and the outward normal there.
    /// Only the links whose bit is set in `links` are looked at (the paddle always is).
    fn nearest(
        &self,
        pose: &ArmPose,
        centre: DVec3,
        radius: f64,
        links: u8,
    ) -> (f64, RobotPart, DVec3, DVec3) {
        let mut best = (
            f64::INFINITY,
            RobotPart::Paddle { rim: false },
            DVec3::ZERO,
            DVec3::Z,
        );
        if links != 0 {
            for (link, (a, b)) in link_segments(pose).into_iter().enumerate() {
                if links & (1 << link) == 0 {
                    continue;
                }
                let (gap, point, normal) = capsule_gap(a, b, LINK_RADII[link], centre, radius);
                if gap < best.0 {
                    best = (gap, RobotPart::Link(link), point, normal);
                }
            }
        }
        // The paddle's exact projection (parry) only when its bounding sphere could be
        // nearer than the nearest link.
        let paddle_bound = (centre - pose.paddle_centre).length() - self.paddle.bounding_radius();
        if paddle_bound - radius <= best.0 {
            let (distance, point, normal, rim) = self.paddle.closest_with_rim(pose, centre);
            if distance - radius <= best.0 {
                best = (distance - radius, RobotPart::Paddle { rim }, point, normal);
            }
        }
        best
    }

    /// The smallest gap between a ball (centre, radius) and the robot's surface at `pose`
    /// (negative when they overlap), and the part it is to.
    pub fn gap(&self, pose: &ArmPose, centre: DVec3, radius: f64) -> (f64, RobotPart) {
        let links = if self.links { ALL_LINKS } else { 0 };
        let (gap, part, _, _) = self.nearest(pose, centre, radius, links);
        (gap, part)
    }

    /// Which parts the ball could reach within `reach` (m) of relative motion, by their
    /// bounding spheres: whether the paddle can, and a bit per link that can.
    fn reachable_parts(
        &self,
        pose: &ArmPose,
        centre: DVec3,
        radius: f64,
        reach: f64,
    ) -> (bool, u8) {
        let paddle =
            (centre - pose.paddle_centre).length() - paddle_bounding_radius() - radius <= reach;
        let mut links = 0u8;
        if self.links {
            for (link, (a, b)) in link_segments(pose).into_iter().enumerate() {
                let extent = 0.5 * (b - a).length() + LINK_RADII[link] + SPHERE_MARGIN;
                if (centre - 0.5 * (a + b)).length() - extent - radius <= reach {
                    links |= 1 << link;
                }
            }
        }
        (paddle, links)
    }

    /// Velocity of `point`, attached to `part`, for joint velocities `rates`.
    fn surface_velocity(
        &self,
        pose: &ArmPose,
        part: RobotPart,
        point: DVec3,
        rates: &[f64; JOINT_COUNT],
    ) -> DVec3 {
        let revolute = match part {
            RobotPart::Paddle { .. } => 6,
            RobotPart::Link(link) => LINK_MOVED_BY[link],
        };
        pose.point_velocity_moved_by(point, rates, revolute)
    }

    /// First time in [start, start + horizon] at which the ball, in state `ball` at
    /// `start`, touches the robot while approaching it. `motion` is the step's joint
    /// motion; `start_pose` the pose at `start` (the world already has it for a search
    /// that begins with the step).
    #[allow(clippy::too_many_arguments)]
    pub fn find_contact(
        &self,
        flight: &Flight,
        ball: BallState,
        ball_radius: f64,
        start: f64,
        horizon: f64,
        motion: &StepMotion,
        start_pose: &ArmPose,
    ) -> Option<RobotContact> {
        let bound = flight.speed_bound(ball, horizon) + self.speed_bound(motion.peak_speeds());
        // A part beyond `bound * horizon` at the start cannot be reached within the search;
        // the others are searched (the paddle always, cheaply culled in `nearest`).
        let (paddle, links) =
            self.reachable_parts(start_pose, ball.position, ball_radius, bound * horizon);
        if !paddle && links == 0 {
            return None;
        }
        let mut tau = 0.0;
        for _ in 0..MAX_ADVANCEMENT_ITERATIONS {
            let state = flight.advance(ball, tau);
            let moved;
            let pose = if tau == 0.0 {
                start_pose
            } else {
                moved = ArmPose::new(&motion.positions_at(start + tau));
                &moved
            };
            let (gap, part, point, normal) = self.nearest(pose, state.position, ball_radius, links);
            if gap <= CONTACT_TOLERANCE {
                let rates = motion.velocities_at(start + tau);
                let surface_velocity = self.surface_velocity(pose, part, point, &rates);
                if (state.velocity - surface_velocity).dot(normal) < 0.0 {
                    return Some(RobotContact {
                        time: start + tau,
                        ball: state,
                        point,
                        normal,
                        surface_velocity,
                        part,
                    });
                }
            }
            // A separating touch (just after a hit) is stepped past.
            tau += gap.max(CONTACT_TOLERANCE) / bound;
            if tau > horizon {
                return None;
            }
        }
        None
    }
}

/// Gap between a ball (centre, radius) and the capsule around segment a-b of radius
/// `capsule`: the signed surface distance, the closest capsule surface point and the unit
/// normal from it towards the ball.
fn capsule_gap(
    a: DVec3,
    b: DVec3,
    capsule: f64,
    centre: DVec3,
    radius: f64,
) -> (f64, DVec3, DVec3) {
    let axis = b - a;
    let length_squared = axis.length_squared();
    let s = if length_squared > 0.0 {
        ((centre - a).dot(axis) / length_squared).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let on_axis = a + axis * s;
    let offset = centre - on_axis;
    let distance = offset.length();
    let normal = if distance > 0.0 {
        offset / distance
    } else {
        // The ball's centre on the axis: any direction across it.
        axis.normalize_or(DVec3::Z).any_orthonormal_vector()
    };
    (
        distance - capsule - radius,
        on_axis + normal * capsule,
        normal,
    )
}

/// The contact law: in the touched surface's frame the normal part of the relative
/// velocity is reversed and scaled by the restitution, the tangential part is scaled by the
/// tangential factor.
pub fn outgoing_velocity(contact: &RobotContact, restitution: f64, tangential: f64) -> DVec3 {
    let relative = contact.ball.velocity - contact.surface_velocity;
    let normal_part = relative.dot(contact.normal) * contact.normal;
    let tangential_part = relative - normal_part;
    contact.surface_velocity + tangential * tangential_part - restitution * normal_part
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kinematics::CENTRAL_POSE;

    #[test]
    fn the_capsule_gap_is_the_distance_to_the_segment_less_both_radii() {
        let a = DVec3::new(0.0, 0.0, 0.0);
        let b = DVec3::new(0.0, 0.0, 1.0);
        let (gap, point, normal) = capsule_gap(a, b, 0.05, DVec3::new(0.3, 0.0, 0.5), 0.02);
        assert!((gap - 0.23).abs() < 1e-12);
        assert!((point - DVec3::new(0.05, 0.0, 0.5)).length() < 1e-12);
        assert!((normal - DVec3::X).length() < 1e-12);
        // Beyond the end: distance to the end point.
        let (gap, _, normal) = capsule_gap(a, b, 0.05, DVec3::new(0.0, 0.0, 1.5), 0.02);
        assert!((gap - 0.43).abs() < 1e-12);
        assert!((normal - DVec3::Z).length() < 1e-12);
    }

    #[test]
    fn a_ball_thrown_at_the_upper_arm_touches_it_not_the_paddle() {
        let shape = RobotShape::new(true);
        let flight = Flight::Vacuum { gravity: 0.0 };
        let pose = ArmPose::new(&CENTRAL_POSE);
        let (a, b) = link_segments(&pose)[1];
        let middle = 0.5 * (a + b);
        let across = (b - a).normalize().any_orthonormal_vector();
        let ball = BallState {
            position: middle + across * 0.3,
            velocity: -across * 10.0,
        };
        let motion = StepMotion::at_rest(&CENTRAL_POSE);
        let contact = shape
            .find_contact(&flight, ball, 0.02, 0.0, 0.05, &motion, &pose)
            .expect("the ball reaches the upper arm");
        let expected = (0.3 - LINK_RADII[1] - 0.02) / 10.0;
        assert_eq!(
            contact.part,
            RobotPart::Link(1),
            "{contact:?} expected at {expected}"
        );
        assert!(
            (contact.time - expected).abs() < 2.0 * CONTACT_TOLERANCE / 10.0,
            "{} vs {expected}",
            contact.time
        );
        // Without links the ball flies through.
        let paddle_only = RobotShape::new(false);
        let through = paddle_only.find_contact(&flight, ball, 0.02, 0.0, 0.05, &motion, &pose);
        assert!(through.is_none_or(|c| matches!(c.part, RobotPart::Paddle { .. })));
    }
}
