//! The recording's 3-D scene (`/scene`, `foxglove.SceneUpdate`): the table, the net, the
//! ball, the arm's links and the paddle as primitives, one update per recorded observation,
//! so Foxglove's 3-D panel replays a rally from the file alone. It lives here, in the
//! simulator's binary, because it needs the arm's kinematics (`rally_sim`), which the
//! runtime does not link.

use glam::{DQuat, DVec3};
use rally_runtime::record::recorder::{SceneChannel, SceneSource};
use rally_sim::collision::link_capsules;
use rally_sim::kinematics::{ArmPose, PADDLE_RADIUS, PADDLE_THICKNESS};
use rally_sim::table::{
    NET_HALF_THICKNESS, NET_HALF_WIDTH, NET_HEIGHT, TABLE_HALF_LENGTH, TABLE_HALF_WIDTH,
    TABLE_THICKNESS,
};
use serde_json::{Value, json};
use shm_schemas::frames::ObservationFrame;

/// The scene's topic.
pub const SCENE_TOPIC: &str = "/scene";

/// The JSON schema of the messages: the part of Foxglove's `foxglove.SceneUpdate` that the
/// scene uses (entities of cubes, spheres and cylinders), field names and types as
/// Foxglove's schema defines them, so its 3-D panel reads the channel by the schema's name.
pub const SCENE_UPDATE_SCHEMA: &str = r##"{
  "$schema": "https://json-schema.org/draft/2020-12/schema",
  "title": "foxglove.SceneUpdate",
  "description": "An update to the entities displayed in a 3D scene",
  "type": "object",
  "$defs": {
    "time": {"type": "object", "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}, "required": ["sec", "nsec"]},
    "vector3": {"type": "object", "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}}, "required": ["x", "y", "z"]},
    "quaternion": {"type": "object", "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}, "w": {"type": "number"}}, "required": ["x", "y", "z", "w"]},
    "pose": {"type": "object", "properties": {"position": {"$ref": "#/$defs/vector3"}, "orientation": {"$ref": "#/$defs/quaternion"}}, "required": ["position", "orientation"]},
    "color": {"type": "object", "properties": {"r": {"type": "number"}, "g": {"type": "number"}, "b": {"type": "number"}, "a": {"type": "number"}}, "required": ["r", "g", "b", "a"]},
    "cube": {"type": "object", "properties": {"pose": {"$ref": "#/$defs/pose"}, "size": {"$ref": "#/$defs/vector3"}, "color": {"$ref": "#/$defs/color"}}, "required": ["pose", "size", "color"]},
    "sphere": {"type": "object", "properties": {"pose": {"$ref": "#/$defs/pose"}, "size": {"$ref": "#/$defs/vector3"}, "color": {"$ref": "#/$defs/color"}}, "required": ["pose", "size", "color"]},
    "cylinder": {"type": "object", "properties": {"pose": {"$ref": "#/$defs/pose"}, "size": {"$ref": "#/$defs/vector3"}, "bottom_scale": {"type": "number"}, "top_scale": {"type": "number"}, "color": {"$ref": "#/$defs/color"}}, "required": ["pose", "size", "bottom_scale", "top_scale", "color"]},
    "entity": {
      "type": "object",
      "properties": {
        "timestamp": {"$ref": "#/$defs/time"},
        "frame_id": {"type": "string"},
        "id": {"type": "string"},
        "lifetime": {"$ref": "#/$defs/time"},
        "frame_locked": {"type": "boolean"},
        "metadata": {"type": "array", "items": {"type": "object", "properties": {"key": {"type": "string"}, "value": {"type": "string"}}, "required": ["key", "value"]}},
        "arrows": {"type": "array"},
        "cubes": {"type": "array", "items": {"$ref": "#/$defs/cube"}},
        "spheres": {"type": "array", "items": {"$ref": "#/$defs/sphere"}},
        "cylinders": {"type": "array", "items": {"$ref": "#/$defs/cylinder"}},
        "lines": {"type": "array"},
        "triangles": {"type": "array"},
        "texts": {"type": "array"},
        "models": {"type": "array"}
      },
      "required": ["timestamp", "frame_id", "id", "lifetime", "frame_locked", "metadata", "arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models"]
    }
  },
  "properties": {
    "deletions": {"type": "array"},
    "entities": {"type": "array", "items": {"$ref": "#/$defs/entity"}}
  },
  "required": ["deletions", "entities"]
}"##;

/// The scene of the world whose ball has `ball_radius`.
pub struct Scene {
    ball_radius: f64,
    pose: ArmPose,
}

impl Scene {
    pub fn new(ball_radius: f64) -> Self {
        Self {
            ball_radius,
            pose: ArmPose::new(&[0.0; shm_schemas::robot::JOINT_COUNT]),
        }
    }
}

fn vector(v: DVec3) -> Value {
    json!({"x": v.x, "y": v.y, "z": v.z})
}

fn pose(position: DVec3, orientation: DQuat) -> Value {
    json!({
        "position": vector(position),
        "orientation": {"x": orientation.x, "y": orientation.y, "z": orientation.z, "w": orientation.w},
    })
}

fn color(r: f64, g: f64, b: f64, a: f64) -> Value {
    json!({"r": r, "g": g, "b": b, "a": a})
}

/// A cylinder from `a` to `b` (Foxglove's cylinders stand on their local z axis).
fn cylinder_between(a: DVec3, b: DVec3, diameter: f64, rgba: Value) -> Value {
    let axis = b - a;
    let length = axis.length();
    let orientation = if length > 0.0 {
        DQuat::from_rotation_arc(DVec3::Z, axis / length)
    } else {
        DQuat::IDENTITY
    };
    json!({
        "pose": pose((a + b) * 0.5, orientation),
        "size": {"x": diameter, "y": diameter, "z": length},
        "bottom_scale": 1.0,
        "top_scale": 1.0,
        "color": rgba,
    })
}

fn entity(
    id: &str,
    at: &Value,
    cubes: Vec<Value>,
    spheres: Vec<Value>,
    cylinders: Vec<Value>,
) -> Value {
    json!({
        "timestamp": at,
        "frame_id": "world",
        "id": id,
        "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": false,
        "metadata": [],
        "arrows": [],
        "cubes": cubes,
        "spheres": spheres,
        "cylinders": cylinders,
        "lines": [],
        "triangles": [],
        "texts": [],
        "models": [],
    })
}

impl SceneSource for Scene {
    fn channels(&self) -> Vec<SceneChannel> {
        vec![SceneChannel {
            topic: SCENE_TOPIC.into(),
            schema_name: "foxglove.SceneUpdate".into(),
            schema: SCENE_UPDATE_SCHEMA.into(),
        }]
    }

    fn messages(&mut self, frame: &ObservationFrame, out: &mut Vec<(usize, Vec<u8>)>) {
        // A state that is not finite (the episode ends on it) has no scene to draw.
        if !frame
            .joints
            .iter()
            .chain(&frame.ball)
            .all(|v| v.is_finite())
        {
            return;
        }
        let at =
            json!({"sec": frame.send_ns / 1_000_000_000, "nsec": frame.send_ns % 1_000_000_000});
        let table = entity(
            "table",
            &at,
            vec![json!({
                "pose": pose(DVec3::new(0.0, 0.0, -0.5 * TABLE_THICKNESS), DQuat::IDENTITY),
                "size": {"x": 2.0 * TABLE_HALF_WIDTH, "y": 2.0 * TABLE_HALF_LENGTH, "z": TABLE_THICKNESS},
                "color": color(0.05, 0.25, 0.55, 1.0),
            })],
            vec![],
            vec![],
        );
        let net = entity(
            "net",
            &at,
            vec![json!({
                "pose": pose(DVec3::new(0.0, 0.0, 0.5 * NET_HEIGHT), DQuat::IDENTITY),
                "size": {"x": 2.0 * NET_HALF_WIDTH, "y": 2.0 * NET_HALF_THICKNESS, "z": NET_HEIGHT},
                "color": color(0.9, 0.9, 0.9, 0.6),
            })],
            vec![],
            vec![],
        );
        let ball_at = DVec3::from_array(frame.ball);
        let ball = entity(
            "ball",
            &at,
            vec![],
            vec![json!({
                "pose": pose(ball_at, DQuat::IDENTITY),
                "size": vector(DVec3::splat(2.0 * self.ball_radius)),
                "color": color(1.0, 0.55, 0.0, 1.0),
            })],
            vec![],
        );
        self.pose.set(&frame.joints);
        let mut cylinders: Vec<Value> = link_capsules(&self.pose)
            .iter()
            .map(|&(a, b, radius)| cylinder_between(a, b, 2.0 * radius, color(0.8, 0.45, 0.1, 1.0)))
            .collect();
        // The paddle: a disc whose axis is its face normal.
        let normal = self.pose.paddle_normal();
        let centre = self.pose.paddle_centre;
        cylinders.push(cylinder_between(
            centre - normal * (0.5 * PADDLE_THICKNESS),
            centre + normal * (0.5 * PADDLE_THICKNESS),
            2.0 * PADDLE_RADIUS,
            color(0.75, 0.05, 0.05, 1.0),
        ));
        let arm = entity("arm", &at, vec![], vec![], cylinders);
        let update = json!({"deletions": [], "entities": [table, net, ball, arm]});
        out.push((
            0,
            serde_json::to_vec(&update).expect("a JSON value serializes"),
        ));
    }
}
