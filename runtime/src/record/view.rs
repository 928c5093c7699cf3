//! A recording as a [`View`] (`rally view RUN.mcap`): the scene's primitives per tick from
//! `/scene` (its cubes, the table and the net, as in its first message; its spheres and
//! cylinders, the ball, the arm's links and the paddle, at every tick), the ticks from the
//! observation frames, each tick's end-to-end latency from `/rally/command`, and marks
//! from `/rally/miss`, the standby's answers in time (the report's `standby_answers`) and
//! `/rally/param_swap`. The runtime reads
//! the scene as primitives, so it draws the arm without knowing its kinematics.

use std::collections::HashMap;
use std::path::Path;

use rally_view::{Cuboid, MarkKind, Rgba, Shape, TickInfo, Track, View, rotate};
use serde_json::Value;

use crate::record::reader::{ReadRecordingError, RecordedMessage, Recording};
use crate::record::topics;

/// The scene's topic (written by the simulator's backend: sim-process's scene).
pub const SCENE_TOPIC: &str = "/scene";

/// How many ticks `rally view` shows without `--max-ticks`: ten minutes of the loop.
pub const DEFAULT_MAX_TICKS: usize = 60_000;

/// Commands are kept for this many observations past the last one viewed: a late answer
/// is read after its tick's observation, before the next few.
const LATE_ANSWER_TICKS: usize = 64;

/// One moving primitive of one scene message: (entity id, shape, index in the entity).
type TrackKey = (String, Shape, usize);

/// What one `/scene` message holds, reduced to what the view draws.
struct SceneSample {
    cuboids: Vec<Cuboid>,
    primitives: Vec<(TrackKey, f64, Rgba, [f64; 6])>,
}

/// A recording and the view of its first `max_ticks` observations.
pub struct RecordingView {
    /// The recording, read and checked whole.
    pub recording: Recording,
    /// Its view.
    pub view: View,
    /// Observations in the recording (the view may hold fewer).
    pub observations: usize,
}

/// Reads `path` (refused as [`Recording::open`] refuses it) and makes the view of its first
/// `max_ticks` observations. A recording without a scene (recorded by a backend that has
/// none) is refused as not viewable.
pub fn view_recording(path: &Path, max_ticks: usize) -> Result<RecordingView, ReadRecordingError> {
    let mut scenes: HashMap<u64, SceneSample> = HashMap::new();
    let mut statics: Option<Vec<Cuboid>> = None;
    let mut commands: HashMap<u64, (Option<f64>, bool)> = HashMap::new();
    let mut misses: Vec<(u64, String)> = Vec::new();
    let mut swaps: Vec<(u64, String)> = Vec::new();
    let mut observations_seen = 0usize;
    let recording = Recording::open_visiting(path, &mut |message: RecordedMessage<'_>| {
        match message.topic {
            topics::OBSERVATION_FRAME => observations_seen += 1,
            // Only the messages of the ticks the view holds are kept.
            SCENE_TOPIC if observations_seen <= max_ticks => {
                let sample = scene_sample(&json_of(&message)?)
                    .map_err(|e| format!("its {SCENE_TOPIC} message is not a scene: {e}"))?;
                if statics.is_none() {
                    statics = Some(sample.cuboids.clone());
                }
                scenes.insert(message.log_time, sample);
            }
            topics::COMMAND if observations_seen <= max_ticks + LATE_ANSWER_TICKS => {
                let command = json_of(&message)?;
                let tick = command["tick"]
                    .as_u64()
                    .ok_or_else(|| format!("a {} message has no tick", topics::COMMAND))?;
                // The first command read for a tick is its answer (a late one comes later).
                // A standby answer read after the deadline is a miss, not the standby's tick.
                commands.entry(tick).or_insert((
                    command["end_to_end_us"].as_f64(),
                    command["standby"].as_bool().unwrap_or(false)
                        && command["on_time"].as_bool().unwrap_or(false),
                ));
            }
            topics::MISS => {
                let miss = json_of(&message)?;
                if let Some(tick) = miss["tick"].as_u64() {
                    misses.push((tick, miss["cause"].as_str().unwrap_or("").to_owned()));
                }
            }
            topics::PARAM_SWAP => {
                let swap = json_of(&message)?;
                if let Some(tick) = swap["tick"].as_u64() {
                    swaps.push((tick, swap["hash"].as_str().unwrap_or("").to_owned()));
                }
            }
            _ => {}
        }
        Ok(())
    })?;
    let Some(statics) = statics else {
        return Err(ReadRecordingError::Foreign(
            path.to_path_buf(),
            format!("it has no {SCENE_TOPIC} messages to draw"),
        ));
    };
    // The tracks, in the order they first appear.
    let mut keys: Vec<TrackKey> = Vec::new();
    let mut tracks: Vec<Track> = Vec::new();
    let mut observed = recording.observations.iter().take(max_ticks);
    let mut sampled = Vec::new();
    for frame in observed.by_ref() {
        if let Some(scene) = scenes.get(&frame.send_ns) {
            for (key, radius, color, _) in &scene.primitives {
                if !keys.contains(key) {
                    keys.push(key.clone());
                    tracks.push(Track {
                        name: format!("{}/{}", key.0, keys.len() - 1),
                        shape: key.1,
                        radius: *radius,
                        color: *color,
                    });
                }
            }
        }
        sampled.push(frame);
    }
    let mode = recording.mode().to_owned();
    let period_s = recording.config["period_us"].as_f64().unwrap_or(10_000.0) / 1e6;
    let mut view = View::new(
        format!(
            "Rally: {}",
            path.file_name().map_or_else(
                || path.display().to_string(),
                |n| n.to_string_lossy().into_owned()
            )
        ),
        tracks,
        period_s,
    );
    view.statics = statics;
    if mode == "realtime" {
        view.deadline_us = recording.config["command_deadline_us"].as_f64();
    }
    let observations = recording.observations.len();
    // A soak runs for a duration and records throws as 0.
    let length = match (
        recording.config["throws"].as_u64(),
        recording.config["duration_s"].as_f64(),
    ) {
        (Some(throws), _) if throws > 0 => format!("{throws} throws"),
        (_, Some(seconds)) => format!("{seconds} s"),
        _ => "?".into(),
    };
    view.source = format!(
        "{mode} recording, seed {}, {length}, {observations} ticks, {} misses",
        recording.config["seed"],
        misses.len()
    );
    if sampled.len() < observations {
        view.note = Some(format!(
            "the first {} of {observations} ticks (--max-ticks)",
            sampled.len()
        ));
    }
    let mut index_of_tick: HashMap<u64, usize> = HashMap::with_capacity(sampled.len());
    for frame in sampled {
        let (latency_us, standby) = commands
            .get(&frame.sequence)
            .copied()
            .unwrap_or((None, false));
        let index = view.push_tick(TickInfo {
            tick: frame.sequence,
            episode: frame.episode,
            time_s: frame.sim_time_s,
            latency_us,
        });
        index_of_tick.insert(frame.sequence, index);
        if let Some(scene) = scenes.get(&frame.send_ns) {
            for (key, _, _, sample) in &scene.primitives {
                let track = keys.iter().position(|k| k == key).expect("a track per key");
                match key.1 {
                    Shape::Sphere => view.set_sphere(track, [sample[0], sample[1], sample[2]]),
                    Shape::Cylinder => view.set_cylinder(
                        track,
                        [sample[0], sample[1], sample[2]],
                        [sample[3], sample[4], sample[5]],
                    ),
                }
            }
        }
        if standby {
            view.mark(index, MarkKind::Standby, "");
        }
    }
    for (tick, cause) in misses {
        if let Some(&index) = index_of_tick.get(&tick) {
            view.mark(index, MarkKind::Miss, cause);
        }
    }
    for (tick, hash) in swaps {
        if let Some(&index) = index_of_tick.get(&tick) {
            view.mark(index, MarkKind::Swap, hash);
        }
    }
    Ok(RecordingView {
        recording,
        view,
        observations,
    })
}

fn json_of(message: &RecordedMessage<'_>) -> Result<Value, String> {
    serde_json::from_slice(message.data)
        .map_err(|e| format!("its {} message is not JSON: {e}", message.topic))
}

fn triple(value: &Value, what: &str) -> Result<[f64; 3], String> {
    let get = |axis: &str| {
        value[axis]
            .as_f64()
            .ok_or_else(|| format!("{what} has no number {axis}"))
    };
    Ok([get("x")?, get("y")?, get("z")?])
}

fn pose(value: &Value) -> Result<([f64; 3], [f64; 4]), String> {
    let position = triple(&value["pose"]["position"], "a pose's position")?;
    let q = &value["pose"]["orientation"];
    let [x, y, z] = triple(q, "a pose's orientation")?;
    let w = q["w"]
        .as_f64()
        .ok_or("a pose's orientation has no number w")?;
    Ok((position, [x, y, z, w]))
}

fn rgba(value: &Value) -> Rgba {
    let c = &value["color"];
    ["r", "g", "b", "a"].map(|k| c[k].as_f64().unwrap_or(1.0) as f32)
}

/// The primitives of a `foxglove.SceneUpdate`: cubes as boxes, spheres by their centres,
/// cylinders (which stand on their local z axis) by their two end centres.
fn scene_sample(update: &Value) -> Result<SceneSample, String> {
    let mut sample = SceneSample {
        cuboids: Vec::new(),
        primitives: Vec::new(),
    };
    let entities = update["entities"].as_array().ok_or("no entities")?;
    for entity in entities {
        let id = entity["id"].as_str().unwrap_or("").to_owned();
        let list = |name: &str| entity[name].as_array().cloned().unwrap_or_default();
        for cube in list("cubes") {
            let (centre, orientation) = pose(&cube)?;
            sample.cuboids.push(Cuboid {
                centre,
                size: triple(&cube["size"], "a cube's size")?,
                orientation,
                color: rgba(&cube),
            });
        }
        for (index, sphere) in list("spheres").iter().enumerate() {
            let (centre, _) = pose(sphere)?;
            let size = triple(&sphere["size"], "a sphere's size")?;
            sample.primitives.push((
                (id.clone(), Shape::Sphere, index),
                0.5 * size[0],
                rgba(sphere),
                [centre[0], centre[1], centre[2], 0.0, 0.0, 0.0],
            ));
        }
        for (index, cylinder) in list("cylinders").iter().enumerate() {
            let (centre, orientation) = pose(cylinder)?;
            let size = triple(&cylinder["size"], "a cylinder's size")?;
            let half = rotate(orientation, [0.0, 0.0, 0.5 * size[2]]);
            sample.primitives.push((
                (id.clone(), Shape::Cylinder, index),
                0.5 * size[0],
                rgba(cylinder),
                [
                    centre[0] - half[0],
                    centre[1] - half[1],
                    centre[2] - half[2],
                    centre[0] + half[0],
                    centre[1] + half[1],
                    centre[2] + half[2],
                ],
            ));
        }
    }
    Ok(sample)
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn a_scene_update_becomes_boxes_and_end_centres() {
        let half = std::f64::consts::FRAC_1_SQRT_2;
        let update = json!({"deletions": [], "entities": [
            {"id": "table", "cubes": [{"pose": {"position": {"x": 0, "y": 0, "z": -0.015}, "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}},
                "size": {"x": 1.5, "y": 2.7, "z": 0.03}, "color": {"r": 0, "g": 0, "b": 1, "a": 1}}]},
            {"id": "ball", "spheres": [{"pose": {"position": {"x": 0.1, "y": 0.2, "z": 0.3}, "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}},
                "size": {"x": 0.04, "y": 0.04, "z": 0.04}, "color": {"r": 1, "g": 0.5, "b": 0, "a": 1}}]},
            // A cylinder of length 2 at the origin, turned 90 degrees about x: from +y to -y.
            {"id": "arm", "cylinders": [{"pose": {"position": {"x": 0, "y": 0, "z": 1}, "orientation": {"x": half, "y": 0, "z": 0, "w": half}},
                "size": {"x": 0.1, "y": 0.1, "z": 2}, "bottom_scale": 1, "top_scale": 1, "color": {"r": 1, "g": 1, "b": 1, "a": 1}}]}
        ]});
        let sample = scene_sample(&update).unwrap();
        assert_eq!(sample.cuboids.len(), 1);
        assert_eq!(sample.cuboids[0].size, [1.5, 2.7, 0.03]);
        assert_eq!(sample.primitives.len(), 2);
        let (key, radius, _, ball) = &sample.primitives[0];
        assert_eq!(key, &("ball".to_string(), Shape::Sphere, 0));
        assert_eq!((*radius, &ball[..3]), (0.02, &[0.1, 0.2, 0.3][..]));
        let (_, radius, _, ends) = &sample.primitives[1];
        assert_eq!(*radius, 0.05);
        let expected = [0.0, 1.0, 1.0, 0.0, -1.0, 1.0];
        assert!(
            ends.iter()
                .zip(expected)
                .all(|(a, b)| (a - b).abs() < 1e-12),
            "{ends:?}"
        );
    }

    #[test]
    fn a_scene_without_entities_is_refused() {
        assert!(scene_sample(&json!({"deletions": []})).is_err());
        let bad =
            json!({"entities": [{"id": "ball", "spheres": [{"pose": {"position": {"x": "no"}}}]}]});
        let error = scene_sample(&bad).err().unwrap();
        assert!(error.contains("position has no number x"), "{error}");
    }
}
