//! Which stroke returned a ball: forehand or backhand, told from the arm's pose at the hit.
//!
//! The rule is the paddle face that meets the ball. The forehand start pose shows the
//! opponent (+y) one face of the paddle and the backhand start pose, its mirror, the other
//! (sim-process/sim/tests/world.rs checks this), so the sign of the face normal's y
//! component at the contact step names the stroke. It reads only the pose, so it needs no
//! reference to the policy that made the stroke, and a policy that meets -x balls with its
//! forehand face (reaching across) is counted as playing a forehand there.

use rally_contract::robot::JOINT_COUNT;
use rally_sim::kinematics::ArmPose;
use serde::Serialize;

use crate::trace::EpisodeTrace;

/// The stroke of a hit, told by which paddle face points toward the opponent.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Stroke {
    /// The face the forehand start pose shows the opponent.
    Forehand,
    /// The other face, the one the backhand start pose shows the opponent.
    Backhand,
}

impl Stroke {
    /// The stroke a paddle in `joints` (contract order, m and rad) would play: the face whose
    /// normal points toward the opponent's half (+y).
    pub fn of_pose(joints: &[f64; JOINT_COUNT]) -> Stroke {
        if ArmPose::new(joints).paddle_normal().y >= 0.0 {
            Stroke::Forehand
        } else {
            Stroke::Backhand
        }
    }

    /// The stroke of the hit, from the pose at the contact step; `None` without a hit.
    pub fn of_episode(trace: &EpisodeTrace<'_>) -> Option<Stroke> {
        let step = trace.contact_step?;
        trace.joint_positions.get(step).map(Stroke::of_pose)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rally_sim::kinematics::{BACKHAND_POSE, CENTRAL_POSE, FOREHAND_POSE};

    #[test]
    fn the_start_poses_play_their_strokes_and_a_turned_wrist_plays_the_other() {
        assert_eq!(Stroke::of_pose(&FOREHAND_POSE), Stroke::Forehand);
        assert_eq!(Stroke::of_pose(&BACKHAND_POSE), Stroke::Backhand);
        // J6 turned half a turn shows the opponent the other face.
        for (pose, other) in [
            (FOREHAND_POSE, Stroke::Backhand),
            (BACKHAND_POSE, Stroke::Forehand),
        ] {
            let mut turned = pose;
            turned[7] += std::f64::consts::PI;
            assert_eq!(Stroke::of_pose(&turned), other);
        }
        // The linear axes move the paddle without turning it.
        let mut moved = BACKHAND_POSE;
        moved[0] = 0.6;
        moved[1] -= 0.3;
        assert_eq!(Stroke::of_pose(&moved), Stroke::Backhand);
        // Between the two: the central pose is one of them, whichever, consistently.
        assert_eq!(
            Stroke::of_pose(&CENTRAL_POSE),
            Stroke::of_pose(&CENTRAL_POSE)
        );
    }

    #[test]
    fn an_episode_is_classified_at_its_contact_step_and_a_miss_has_no_stroke() {
        let positions = [FOREHAND_POSE, BACKHAND_POSE, FOREHAND_POSE];
        let velocities = [[0.0; JOINT_COUNT]; 3];
        let distances = [0.5; 3];
        let collisions = [false; 3];
        let trace = |contact_step: Option<usize>| EpisodeTrace {
            joint_positions: &positions,
            joint_velocities: &velocities,
            paddle_table_distance: &distances,
            collision: &collisions,
            hit: contact_step.is_some(),
            success: false,
            legal_success: false,
            arm_contacts: 0,
            max_acceleration_ratio: 0.0,
            contact_step,
            return_table_distance: None,
            landing_x: -0.4,
            landing_y: -0.5,
            throw_vy: -5.0,
            invalid_state: false,
        };
        assert_eq!(Stroke::of_episode(&trace(Some(1))), Some(Stroke::Backhand));
        assert_eq!(Stroke::of_episode(&trace(Some(2))), Some(Stroke::Forehand));
        assert_eq!(Stroke::of_episode(&trace(None)), None);
    }
}
