//! Rollout episodes as a page to watch (`trainer rollout --view-html`, the page of
//! `rally view`: the `rally_view` crate): the table and the net, and per control step the
//! ball, the arm's link capsules and the paddle from the simulator's kinematics; the
//! timeline has the episode boundaries and the ball's events (hits apart), and no latency,
//! which a rollout in one process does not have.

use rally_contract::robot::CONTROL_DT;
use rally_sim::EpisodeRecord;
use rally_sim::collision::link_capsules;
use rally_sim::kinematics::{ArmPose, PADDLE_RADIUS, PADDLE_THICKNESS};
use rally_sim::table::{
    NET_HALF_THICKNESS, NET_HALF_WIDTH, NET_HEIGHT, TABLE_HALF_LENGTH, TABLE_HALF_WIDTH,
    TABLE_THICKNESS,
};
use rally_sim::world::BallEvent;
use rally_view::{Cuboid, MarkKind, Shape, TickInfo, Track, View};

/// The colours of the recording's scene (sim-process's `/scene`), so both pages look alike.
const TABLE_COLOR: [f32; 4] = [0.05, 0.25, 0.55, 1.0];
const NET_COLOR: [f32; 4] = [0.9, 0.9, 0.9, 0.6];
const BALL_COLOR: [f32; 4] = [1.0, 0.55, 0.0, 1.0];
const LINK_COLOR: [f32; 4] = [0.8, 0.45, 0.1, 1.0];
const PADDLE_COLOR: [f32; 4] = [0.75, 0.05, 0.05, 1.0];

/// Builds the view one episode at a time.
pub struct EpisodeView {
    view: View,
    pose: ArmPose,
    links: usize,
}

impl EpisodeView {
    /// An empty view of a world whose ball has `ball_radius`.
    pub fn new(title: impl Into<String>, ball_radius: f64) -> EpisodeView {
        let pose = ArmPose::new(&[0.0; rally_contract::robot::JOINT_COUNT]);
        let capsules = link_capsules(&pose);
        let mut tracks = vec![Track {
            name: "ball".into(),
            shape: Shape::Sphere,
            radius: ball_radius,
            color: BALL_COLOR,
        }];
        tracks.extend(
            capsules
                .iter()
                .enumerate()
                .map(|(link, &(_, _, radius))| Track {
                    name: format!("link/{link}"),
                    shape: Shape::Cylinder,
                    radius,
                    color: LINK_COLOR,
                }),
        );
        tracks.push(Track {
            name: "paddle".into(),
            shape: Shape::Cylinder,
            radius: PADDLE_RADIUS,
            color: PADDLE_COLOR,
        });
        let mut view = View::new(title, tracks, CONTROL_DT);
        let level = [0.0, 0.0, 0.0, 1.0];
        view.statics = vec![
            Cuboid {
                centre: [0.0, 0.0, -0.5 * TABLE_THICKNESS],
                size: [
                    2.0 * TABLE_HALF_WIDTH,
                    2.0 * TABLE_HALF_LENGTH,
                    TABLE_THICKNESS,
                ],
                orientation: level,
                color: TABLE_COLOR,
            },
            Cuboid {
                centre: [0.0, 0.0, 0.5 * NET_HEIGHT],
                size: [2.0 * NET_HALF_WIDTH, 2.0 * NET_HALF_THICKNESS, NET_HEIGHT],
                orientation: level,
                color: NET_COLOR,
            },
        ];
        EpisodeView {
            view,
            pose,
            links: capsules.len(),
        }
    }

    /// Appends episode `episode`: one tick per control step of `record`, the state after
    /// the step, marked with the step's ball events.
    pub fn add_episode(&mut self, episode: u64, record: &EpisodeRecord) {
        for step in 0..record.steps() {
            let index = self.view.push_tick(TickInfo {
                tick: step as u64 + 1,
                episode,
                time_s: (step + 1) as f64 * CONTROL_DT,
                latency_us: None,
            });
            self.view
                .set_sphere(0, record.ball_positions[step].to_array());
            let joints = &record.joint_positions[step];
            if joints.iter().all(|q| q.is_finite()) {
                self.pose.set(joints);
                for (link, (a, b, _)) in link_capsules(&self.pose).into_iter().enumerate() {
                    self.view.set_cylinder(1 + link, a.to_array(), b.to_array());
                }
                // The paddle: a disc whose axis is its face normal.
                let normal = self.pose.paddle_normal() * (0.5 * PADDLE_THICKNESS);
                let centre = self.pose.paddle_centre;
                self.view.set_cylinder(
                    1 + self.links,
                    (centre - normal).to_array(),
                    (centre + normal).to_array(),
                );
            }
            for event in record.events[step].all() {
                let kind = if event == BallEvent::Paddle {
                    MarkKind::Hit
                } else {
                    MarkKind::Ball
                };
                self.view.mark(index, kind, event.name());
            }
        }
    }

    /// Says where the episodes come from, under the page's title.
    pub fn set_source(&mut self, source: impl Into<String>) {
        self.view.source = source.into();
    }

    /// The view so far.
    pub fn view(&self) -> &View {
        &self.view
    }

    /// The view, to write.
    pub fn into_view(self) -> View {
        self.view
    }
}
