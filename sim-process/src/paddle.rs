//! Ball-paddle contact: when and where the ball first touches the moving
//! paddle within a control step, and the velocity it leaves with.
//!
//! Within a step the joints move linearly, q(t) = q0 + rates * t, and the
//! ball follows its flight law, so both motions are known exactly. The first
//! contact is found by conservative advancement on the gap g(t) between the
//! ball and the paddle: |g'| never exceeds the ball's speed bound plus the
//! paddle's point-speed bound L, so advancing by g / L can never step over a
//! contact, whatever the speeds (no tunnelling). The gap itself is a parry
//! point projection onto the paddle's cylinder.

use glam::DVec3;
use rapier3d_f64::parry::query::PointQuery;
use rapier3d_f64::parry::shape::Cylinder;
use shm_schemas::robot::JOINT_COUNT;

use crate::ball::{BallState, Flight};
use crate::kinematics::{
    ArmPose, PADDLE_RADIUS, PADDLE_THICKNESS, lever_arms, paddle_bounding_radius,
};

/// Gap at which the ball counts as touching the paddle.
const CONTACT_TOLERANCE: f64 = 1e-5;
/// Bound on advancement iterations for one search. Each iteration either
/// closes a positive gap geometrically or steps past a separating contact,
/// so real searches stay far below it.
const MAX_ADVANCEMENT_ITERATIONS: usize = 100_000;

/// One ball-paddle contact.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PaddleContact {
    /// Time since the start of the control step.
    pub time: f64,
    /// Ball state at the contact, before the response.
    pub ball: BallState,
    /// Closest paddle surface point and the unit normal from it to the ball.
    pub point: DVec3,
    pub normal: DVec3,
    /// Velocity of the paddle surface at the contact point.
    pub paddle_velocity: DVec3,
}

/// The paddle's shape and the constants of its contact search.
#[derive(Clone, Debug)]
pub struct Paddle {
    shape: Cylinder,
    bounding_radius: f64,
    lever_arms: [f64; JOINT_COUNT],
}

impl Default for Paddle {
    fn default() -> Self {
        Paddle {
            shape: Cylinder::new(0.5 * PADDLE_THICKNESS, PADDLE_RADIUS),
            bounding_radius: paddle_bounding_radius(),
            lever_arms: lever_arms(),
        }
    }
}

/// Joint positions `time` seconds into a step.
pub(crate) fn joints_at(
    start: &[f64; JOINT_COUNT],
    rates: &[f64; JOINT_COUNT],
    time: f64,
) -> [f64; JOINT_COUNT] {
    std::array::from_fn(|joint| start[joint] + rates[joint] * time)
}

impl Paddle {
    pub fn shape(&self) -> &Cylinder {
        &self.shape
    }

    /// Upper bound of the speed of any paddle point for these joint rates.
    pub fn speed_bound(&self, rates: &[f64; JOINT_COUNT]) -> f64 {
        rates
            .iter()
            .zip(&self.lever_arms)
            .map(|(rate, lever)| rate.abs() * lever)
            .sum()
    }

    /// Signed distance from `point` to the paddle surface (negative inside),
    /// the closest surface point, and the outward unit normal there.
    pub fn closest(&self, pose: &ArmPose, point: DVec3) -> (f64, DVec3, DVec3) {
        let rotation = pose.flange_rotation;
        let local = rotation.transpose() * (point - pose.paddle_centre);
        let projection = self.shape.project_local_point(local, false);
        let surface = pose.paddle_centre + rotation * projection.point;
        let offset = point - surface;
        let distance = offset.length();
        if projection.is_inside {
            let outward = if distance > 0.0 {
                -offset / distance
            } else {
                pose.paddle_normal()
            };
            (-distance, surface, outward)
        } else {
            (distance, surface, offset / distance)
        }
    }

    /// First time in [start, start + horizon] at which the ball, in state
    /// `ball` at `start`, touches the paddle while approaching it. `joints`
    /// are the joint positions at the beginning of the control step.
    /// `start_pose` is the pose of `joints + rates * start` (the world already has it for
    /// a search that begins with the step).
    #[allow(clippy::too_many_arguments)]
    pub fn find_contact(
        &self,
        flight: &Flight,
        ball: BallState,
        ball_radius: f64,
        start: f64,
        horizon: f64,
        joints: &[f64; JOINT_COUNT],
        rates: &[f64; JOINT_COUNT],
        start_pose: &ArmPose,
    ) -> Option<PaddleContact> {
        let bound = flight.speed_bound(ball, horizon) + self.speed_bound(rates);
        let sphere_gap = (ball.position - start_pose.paddle_centre).length()
            - self.bounding_radius
            - ball_radius;
        if sphere_gap > bound * horizon {
            return None;
        }
        let mut tau = 0.0;
        for _ in 0..MAX_ADVANCEMENT_ITERATIONS {
            let state = flight.advance(ball, tau);
            let moved;
            let pose = if tau == 0.0 {
                start_pose
            } else {
                moved = ArmPose::new(&joints_at(joints, rates, start + tau));
                &moved
            };
            let (distance, point, normal) = self.closest(pose, state.position);
            let gap = distance - ball_radius;
            if gap <= CONTACT_TOLERANCE {
                let paddle_velocity = pose.point_velocity(point, rates);
                if (state.velocity - paddle_velocity).dot(normal) < 0.0 {
                    return Some(PaddleContact {
                        time: start + tau,
                        ball: state,
                        point,
                        normal,
                        paddle_velocity,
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

/// The contact law: in the paddle frame the normal part of the relative
/// velocity is reversed and scaled by the restitution, the tangential part
/// is scaled by the tangential factor.
pub fn outgoing_velocity(contact: &PaddleContact, restitution: f64, tangential: f64) -> DVec3 {
    let relative = contact.ball.velocity - contact.paddle_velocity;
    let normal_part = relative.dot(contact.normal) * contact.normal;
    let tangential_part = relative - normal_part;
    contact.paddle_velocity + tangential * tangential_part - restitution * normal_part
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kinematics::CENTRAL_POSE;

    #[test]
    fn contact_with_a_spinning_paddle_is_on_its_surface_with_the_rigid_point_velocity() {
        let paddle = Paddle::default();
        let flight = Flight::Vacuum { gravity: 9.81 };
        // J6 at full speed turns the face about the handle; J1 swings the
        // whole arm. The ball comes in off-centre from across the face.
        let mut rates = [0.0; JOINT_COUNT];
        rates[2] = 2.0;
        rates[7] = 7.0;
        let start_pose = ArmPose::new(&CENTRAL_POSE);
        let offset = start_pose.flange_rotation.z_axis * 0.04;
        let ball = BallState {
            position: start_pose.paddle_centre + offset - 0.08 * start_pose.paddle_normal(),
            velocity: 8.0 * start_pose.paddle_normal(),
        };
        let contact = paddle
            .find_contact(
                &flight,
                ball,
                0.02,
                0.0,
                0.01,
                &CENTRAL_POSE,
                &rates,
                &start_pose,
            )
            .expect("the ball meets the spinning paddle");
        let at = |time: f64| ArmPose::new(&joints_at(&CENTRAL_POSE, &rates, time));
        // The ball state is the flight at the contact time.
        let flown = flight.advance(ball, contact.time);
        assert!((flown.position - contact.ball.position).length() < 1e-12);
        // The ball touches the paddle surface there (within the tolerance).
        let (distance, point, _) = paddle.closest(&at(contact.time), contact.ball.position);
        assert!(
            (distance - 0.02).abs() <= CONTACT_TOLERANCE + 1e-9,
            "{distance}"
        );
        assert!((point - contact.point).length() < 1e-9);
        // Paddle velocity = derivative of the rigidly attached point.
        let pose = at(contact.time);
        let local = pose.flange_rotation.transpose() * (contact.point - pose.paddle_centre);
        let attached = |time: f64| {
            let pose = at(time);
            pose.paddle_centre + pose.flange_rotation * local
        };
        let h = 1e-6;
        let numeric = (attached(contact.time + h) - attached(contact.time - h)) / (2.0 * h);
        assert!((numeric - contact.paddle_velocity).length() < 1e-6);
        // No earlier moment of the step had the ball touching.
        for sample in 0..1000 {
            let time = contact.time * sample as f64 / 1000.0;
            let (distance, _, _) = paddle.closest(&at(time), flight.advance(ball, time).position);
            assert!(distance - 0.02 > -1e-9, "overlap at {time}");
        }
        // The law: relative normal velocity reversed and scaled.
        let out = outgoing_velocity(&contact, 0.78, 1.0);
        let incoming = (contact.ball.velocity - contact.paddle_velocity).dot(contact.normal);
        let outgoing = (out - contact.paddle_velocity).dot(contact.normal);
        assert!(incoming < 0.0 && (outgoing + 0.78 * incoming).abs() < 1e-9);
    }

    #[test]
    fn closest_point_on_the_face_and_on_the_rim() {
        let paddle = Paddle::default();
        let pose = ArmPose::new(&[0.0, -1.9, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        let normal = pose.paddle_normal();
        let (distance, point, out) = paddle.closest(&pose, pose.paddle_centre + 0.1 * normal);
        assert!((distance - (0.1 - 0.5 * PADDLE_THICKNESS)).abs() < 1e-12);
        assert!((out - normal).length() < 1e-12);
        assert!((point - (pose.paddle_centre + 0.5 * PADDLE_THICKNESS * normal)).length() < 1e-12);
        let beyond_rim = pose.paddle_centre + pose.flange_rotation.z_axis * (PADDLE_RADIUS + 0.05);
        let (distance, _, out) = paddle.closest(&pose, beyond_rim);
        assert!((distance - 0.05).abs() < 1e-12);
        assert!((out - pose.flange_rotation.z_axis).length() < 1e-12);
    }
}
