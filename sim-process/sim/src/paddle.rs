//! The paddle: a cylinder (blade plus rubbers) on the flange, and the closest point of its
//! surface to a ball. The contact search over the paddle and the links is in
//! [`crate::contact`].

use glam::DVec3;
use rapier3d_f64::parry::query::PointQuery;
use rapier3d_f64::parry::shape::Cylinder;

use crate::kinematics::{ArmPose, PADDLE_RADIUS, PADDLE_THICKNESS, paddle_bounding_radius};

/// The paddle's shape.
#[derive(Clone, Debug)]
pub struct Paddle {
    shape: Cylinder,
    bounding_radius: f64,
}

impl Default for Paddle {
    fn default() -> Self {
        Paddle {
            shape: Cylinder::new(0.5 * PADDLE_THICKNESS, PADDLE_RADIUS),
            bounding_radius: paddle_bounding_radius(),
        }
    }
}

impl Paddle {
    /// The blade as a parry cylinder: radius `PADDLE_RADIUS`, half-height half `PADDLE_THICKNESS`,
    /// axis along the local y (the face normal).
    pub fn shape(&self) -> &Cylinder {
        &self.shape
    }

    /// Radius of the sphere around the paddle centre that contains the whole paddle (m).
    pub fn bounding_radius(&self) -> f64 {
        self.bounding_radius
    }

    /// Signed distance from `point` to the paddle surface (negative inside),
    /// the closest surface point, and the outward unit normal there.
    pub fn closest(&self, pose: &ArmPose, point: DVec3) -> (f64, DVec3, DVec3) {
        let (distance, surface, normal, _) = self.closest_with_rim(pose, point);
        (distance, surface, normal)
    }

    /// [`Paddle::closest`], and whether the closest point is on the rim (the blade's edge)
    /// rather than on a face.
    pub fn closest_with_rim(&self, pose: &ArmPose, point: DVec3) -> (f64, DVec3, DVec3, bool) {
        let rotation = pose.flange_rotation;
        let local = rotation.transpose() * (point - pose.paddle_centre);
        let projection = self.shape.project_local_point(local, false);
        let surface = pose.paddle_centre + rotation * projection.point;
        let offset = point - surface;
        let distance = offset.length();
        // The cylinder's axis is its local y (the face normal): a face point is at the
        // half thickness and inside the radius.
        let radial = (projection.point.x.powi(2) + projection.point.z.powi(2)).sqrt();
        let rim = radial >= PADDLE_RADIUS * (1.0 - 1e-9);
        if projection.is_inside {
            let outward = if distance > 0.0 {
                -offset / distance
            } else {
                pose.paddle_normal()
            };
            (-distance, surface, outward, rim)
        } else {
            (distance, surface, offset / distance, rim)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ball::{BallState, Flight};
    use crate::contact::{CONTACT_TOLERANCE, RobotPart, RobotShape, outgoing_velocity};
    use crate::kinematics::CENTRAL_POSE;
    use crate::motor::StepMotion;
    use rally_contract::robot::JOINT_COUNT;

    fn joints_at(
        start: &[f64; JOINT_COUNT],
        rates: &[f64; JOINT_COUNT],
        t: f64,
    ) -> [f64; JOINT_COUNT] {
        std::array::from_fn(|j| start[j] + rates[j] * t)
    }

    #[test]
    fn contact_with_a_spinning_paddle_is_on_its_surface_with_the_rigid_point_velocity() {
        let shape = RobotShape::new(false);
        let paddle = shape.paddle();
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
        let motion = StepMotion::constant_velocity(&CENTRAL_POSE, &rates);
        let contact = shape
            .find_contact(&flight, ball, 0.02, 0.0, 0.01, &motion, &start_pose)
            .expect("the ball meets the spinning paddle");
        assert!(matches!(contact.part, RobotPart::Paddle { .. }));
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
        assert!((numeric - contact.surface_velocity).length() < 1e-6);
        // No earlier moment of the step had the ball touching.
        for sample in 0..1000 {
            let time = contact.time * sample as f64 / 1000.0;
            let (distance, _, _) = paddle.closest(&at(time), flight.advance(ball, time).position);
            assert!(distance - 0.02 > -1e-9, "overlap at {time}");
        }
        // The law: relative normal velocity reversed and scaled.
        let out = outgoing_velocity(&contact, 0.78, 1.0);
        let incoming = (contact.ball.velocity - contact.surface_velocity).dot(contact.normal);
        let outgoing = (out - contact.surface_velocity).dot(contact.normal);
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
