//! Episodes as one self-contained HTML page (`rally view RUN.mcap`, `trainer rollout
//! --view-html`): the page replays them in 3-D (the scene's boxes, spheres and cylinders,
//! drawn by its own script on a 2-D canvas) with play, pause, speed and a scrub bar, and
//! a timeline of each tick's end-to-end latency, its misses, the episode boundaries and
//! the ball's events. It needs no network: the script and the data are in the file.
//!
//! This crate knows drawable primitives, not physics, frames or files: whoever has the
//! episodes (the runtime's recording reader, the trainer's rollouts) turns them into a
//! [`View`]. The data is embedded as JSON whose per-tick arrays are little-endian
//! `Float32`/`Float64` arrays in base64 (docs/RECORDING.md, "Watch"), so an hour of a run
//! costs about 300 bytes a tick.

use std::io::Write;

use base64::Engine;
use serde_json::{Value, json};

/// The embedded data's format name (the page refuses data of another).
pub const DATA_FORMAT: &str = "rally.view.v1";

/// Floats stored per track and tick: a sphere's centre, or a cylinder's two end centres.
pub const SAMPLE_WIDTH: usize = 6;

/// The page, with [`DATA_PLACEHOLDER`] where the data goes.
const TEMPLATE: &str = include_str!("view.html");

/// Where the data goes in the template.
const DATA_PLACEHOLDER: &str = "__RALLY_VIEW_DATA__";

/// An RGBA colour, each channel in 0..=1.
pub type Rgba = [f32; 4];

/// A box that does not move (the table, the net): drawn at every tick.
#[derive(Debug, Clone, PartialEq)]
pub struct Cuboid {
    /// Its centre (m, world frame: x across the table, y along it, z up).
    pub centre: [f64; 3],
    /// Its full extents along its own axes (m).
    pub size: [f64; 3],
    /// Its orientation as a unit quaternion (x, y, z, w).
    pub orientation: [f64; 4],
    /// Its colour.
    pub color: Rgba,
}

/// What a track draws.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Shape {
    /// A sphere (the ball): its sample is its centre.
    Sphere,
    /// A cylinder (an arm link, the paddle's disc): its sample is its two end centres.
    Cylinder,
}

impl Shape {
    fn name(self) -> &'static str {
        match self {
            Shape::Sphere => "sphere",
            Shape::Cylinder => "cylinder",
        }
    }
}

/// One moving primitive: its shape, size and colour are fixed, its position is sampled at
/// every tick (or absent at a tick, e.g. a state that was not finite).
#[derive(Debug, Clone, PartialEq)]
pub struct Track {
    /// What it is (`ball`, `arm/2`), shown nowhere but kept for a reader of the data.
    pub name: String,
    /// Sphere or cylinder.
    pub shape: Shape,
    /// Its radius (m).
    pub radius: f64,
    /// Its colour.
    pub color: Rgba,
}

/// One tick of the timeline.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TickInfo {
    /// Its number (a recording's observation sequence, a rollout's step).
    pub tick: u64,
    /// The episode (throw) it belongs to; a change of it is drawn as a boundary.
    pub episode: u64,
    /// Simulated time since the episode started (s).
    pub time_s: f64,
    /// The end-to-end latency of its command (µs), where there is one.
    pub latency_us: Option<f64>,
}

/// What a mark on the timeline says happened at a tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MarkKind {
    /// A deadline miss (its label: the cause).
    Miss,
    /// The hot standby answered the tick.
    Standby,
    /// The active parameters changed.
    Swap,
    /// The paddle hit the ball.
    Hit,
    /// The ball touched something else (table, net, floor, arm; its label says which).
    Ball,
}

impl MarkKind {
    fn name(self) -> &'static str {
        match self {
            MarkKind::Miss => "miss",
            MarkKind::Standby => "standby",
            MarkKind::Swap => "swap",
            MarkKind::Hit => "hit",
            MarkKind::Ball => "ball",
        }
    }
}

/// A mark on the timeline.
#[derive(Debug, Clone, PartialEq)]
pub struct Mark {
    /// The tick's index in the view (not its number).
    pub index: usize,
    /// What happened.
    pub kind: MarkKind,
    /// Said when the scrub bar is on it.
    pub label: String,
}

/// Episodes to watch: static boxes, moving tracks sampled per tick, the timeline.
#[derive(Debug, Clone)]
pub struct View {
    /// The page's title.
    pub title: String,
    /// Where the episodes come from, shown under the title.
    pub source: String,
    /// Anything the viewer should know about the data (e.g. that it was cut short).
    pub note: Option<String>,
    /// Simulated time between ticks (s): playing at 1x shows one tick per this.
    pub period_s: f64,
    /// The command deadline after each observation (µs), drawn on the latency plot.
    pub deadline_us: Option<f64>,
    /// Boxes drawn at every tick.
    pub statics: Vec<Cuboid>,
    tracks: Vec<Track>,
    ticks: Vec<TickInfo>,
    samples: Vec<f32>,
    marks: Vec<Mark>,
}

impl View {
    /// An empty view of `tracks`, one tick every `period_s`.
    pub fn new(title: impl Into<String>, tracks: Vec<Track>, period_s: f64) -> View {
        View {
            title: title.into(),
            source: String::new(),
            note: None,
            period_s,
            deadline_us: None,
            statics: Vec::new(),
            tracks,
            ticks: Vec::new(),
            samples: Vec::new(),
            marks: Vec::new(),
        }
    }

    /// The tracks.
    pub fn tracks(&self) -> &[Track] {
        &self.tracks
    }

    /// The ticks so far.
    pub fn ticks(&self) -> &[TickInfo] {
        &self.ticks
    }

    /// The marks so far.
    pub fn marks(&self) -> &[Mark] {
        &self.marks
    }

    /// Track `track`'s sample at tick `index`, `None` where it is absent.
    pub fn sample(&self, index: usize, track: usize) -> Option<[f32; SAMPLE_WIDTH]> {
        let start = (index * self.tracks.len() + track) * SAMPLE_WIDTH;
        let sample: [f32; SAMPLE_WIDTH] = self.samples[start..start + SAMPLE_WIDTH]
            .try_into()
            .expect("a sample's width");
        sample.iter().all(|v| v.is_finite()).then_some(sample)
    }

    /// Appends a tick with every track absent; returns its index.
    pub fn push_tick(&mut self, info: TickInfo) -> usize {
        self.ticks.push(info);
        self.samples.extend(std::iter::repeat_n(
            f32::NAN,
            self.tracks.len() * SAMPLE_WIDTH,
        ));
        self.ticks.len() - 1
    }

    fn slot(&mut self, track: usize, shape: Shape) -> &mut [f32] {
        assert!(!self.ticks.is_empty(), "push a tick before its samples");
        assert_eq!(
            self.tracks[track].shape,
            shape,
            "track {track} is not a {}",
            shape.name()
        );
        let start = ((self.ticks.len() - 1) * self.tracks.len() + track) * SAMPLE_WIDTH;
        &mut self.samples[start..start + SAMPLE_WIDTH]
    }

    /// Places sphere track `track` at `centre` in the last tick. A sample that is not
    /// finite stays absent (the page draws nothing for it).
    pub fn set_sphere(&mut self, track: usize, centre: [f64; 3]) {
        let slot = self.slot(track, Shape::Sphere);
        if centre.iter().all(|v| v.is_finite()) {
            for (to, from) in slot.iter_mut().zip(centre) {
                *to = from as f32;
            }
            slot[3..].fill(0.0);
        }
    }

    /// Places cylinder track `track` from `a` to `b` (its end centres) in the last tick.
    pub fn set_cylinder(&mut self, track: usize, a: [f64; 3], b: [f64; 3]) {
        let slot = self.slot(track, Shape::Cylinder);
        if a.iter().chain(&b).all(|v| v.is_finite()) {
            for (to, from) in slot.iter_mut().zip(a.into_iter().chain(b)) {
                *to = from as f32;
            }
        }
    }

    /// Marks tick `index` on the timeline.
    pub fn mark(&mut self, index: usize, kind: MarkKind, label: impl Into<String>) {
        assert!(index < self.ticks.len(), "mark of a tick not pushed");
        self.marks.push(Mark {
            index,
            kind,
            label: label.into(),
        });
    }

    /// The data the page embeds (format [`DATA_FORMAT`]).
    pub fn to_json(&self) -> Value {
        fn base64_of(bytes: impl Iterator<Item = u8>) -> String {
            base64::engine::general_purpose::STANDARD.encode(bytes.collect::<Vec<u8>>())
        }
        let f32s =
            |values: &mut dyn Iterator<Item = f32>| base64_of(values.flat_map(|v| v.to_le_bytes()));
        let f64s =
            |values: &mut dyn Iterator<Item = f64>| base64_of(values.flat_map(|v| v.to_le_bytes()));
        json!({
            "format": DATA_FORMAT,
            "title": self.title,
            "source": self.source,
            "note": self.note,
            "period_s": self.period_s,
            "deadline_us": self.deadline_us,
            "statics": self.statics.iter().map(|c| json!({
                "centre": c.centre, "size": c.size, "orientation": c.orientation, "color": c.color,
            })).collect::<Vec<_>>(),
            "tracks": self.tracks.iter().map(|t| json!({
                "name": t.name, "shape": t.shape.name(), "radius": t.radius, "color": t.color,
            })).collect::<Vec<_>>(),
            "ticks": self.ticks.len(),
            // Tick numbers and episodes as Float64: exact up to 2^53.
            "tick": f64s(&mut self.ticks.iter().map(|t| t.tick as f64)),
            "episode": f64s(&mut self.ticks.iter().map(|t| t.episode as f64)),
            "time_s": f32s(&mut self.ticks.iter().map(|t| t.time_s as f32)),
            "latency_us": f32s(&mut self.ticks.iter().map(|t| t.latency_us.map_or(f32::NAN, |v| v as f32))),
            "samples": f32s(&mut self.samples.iter().copied()),
            "marks": self.marks.iter().map(|m| json!([m.index, m.kind.name(), m.label])).collect::<Vec<_>>(),
        })
    }

    /// Writes the page: the template with the data in it.
    pub fn write_html(&self, out: &mut dyn Write) -> std::io::Result<()> {
        let (before, after) = TEMPLATE
            .split_once(DATA_PLACEHOLDER)
            .expect("the template has the data placeholder");
        // Inside a <script> element only "</" could end it early; '<' occurs in JSON only
        // inside strings, where \u003c means the same.
        let data = self.to_json().to_string().replace('<', "\\u003c");
        out.write_all(before.as_bytes())?;
        out.write_all(data.as_bytes())?;
        out.write_all(after.as_bytes())?;
        out.flush()
    }
}

/// The data embedded in a page [`View::write_html`] wrote (for tests and tools that check
/// a page): the JSON of [`View::to_json`].
pub fn embedded_data(page: &str) -> Result<Value, String> {
    let opening = "<script id=\"rally-view-data\" type=\"application/json\">";
    let start = page
        .find(opening)
        .ok_or("the page has no rally-view-data element")?
        + opening.len();
    let length = page[start..]
        .find("</script>")
        .ok_or("the page's data element is not closed")?;
    serde_json::from_str(&page[start..start + length]).map_err(|e| format!("the page's data: {e}"))
}

/// One of the data's base64 arrays of little-endian `Float32` (`samples`, `time_s`,
/// `latency_us`).
pub fn decode_f32s(data: &Value, key: &str) -> Result<Vec<f32>, String> {
    Ok(decode(data, key)?
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
        .collect())
}

/// One of the data's base64 arrays of little-endian `Float64` (`tick`, `episode`).
pub fn decode_f64s(data: &Value, key: &str) -> Result<Vec<f64>, String> {
    Ok(decode(data, key)?
        .chunks_exact(8)
        .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")))
        .collect())
}

fn decode(data: &Value, key: &str) -> Result<Vec<u8>, String> {
    let text = data[key]
        .as_str()
        .ok_or_else(|| format!("the data has no array {key}"))?;
    base64::engine::general_purpose::STANDARD
        .decode(text)
        .map_err(|e| format!("the data's {key}: {e}"))
}

/// Rotates `v` by the unit quaternion `q` (x, y, z, w).
pub fn rotate(q: [f64; 4], v: [f64; 3]) -> [f64; 3] {
    let [x, y, z, w] = q;
    // v + 2 w (u × v) + 2 u × (u × v), u the quaternion's vector part.
    let cross = |a: [f64; 3], b: [f64; 3]| {
        [
            a[1] * b[2] - a[2] * b[1],
            a[2] * b[0] - a[0] * b[2],
            a[0] * b[1] - a[1] * b[0],
        ]
    };
    let u = [x, y, z];
    let t = cross(u, v).map(|c| 2.0 * c);
    let ut = cross(u, t);
    [
        v[0] + w * t[0] + ut[0],
        v[1] + w * t[1] + ut[1],
        v[2] + w * t[2] + ut[2],
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn two_track_view() -> View {
        let tracks = vec![
            Track {
                name: "ball".into(),
                shape: Shape::Sphere,
                radius: 0.02,
                color: [1.0, 0.5, 0.0, 1.0],
            },
            Track {
                name: "arm/0".into(),
                shape: Shape::Cylinder,
                radius: 0.05,
                color: [0.8, 0.4, 0.1, 1.0],
            },
        ];
        let mut view = View::new("</script><b>x</b>", tracks, 0.01);
        let first = view.push_tick(TickInfo {
            tick: 7,
            episode: 0,
            time_s: 0.0,
            latency_us: Some(123.5),
        });
        view.set_sphere(0, [0.1, 0.2, 0.3]);
        view.set_cylinder(1, [0.0, 0.0, 0.0], [0.0, 0.0, 0.29]);
        let second = view.push_tick(TickInfo {
            tick: 8,
            episode: 1,
            time_s: 0.01,
            latency_us: None,
        });
        view.set_sphere(0, [f64::NAN, 0.0, 0.0]);
        view.set_cylinder(1, [1.0, 2.0, 3.0], [4.0, 5.0, 6.0]);
        view.mark(first, MarkKind::Hit, "paddle");
        view.mark(second, MarkKind::Miss, "policy_late");
        view
    }

    #[test]
    fn the_data_round_trips_through_its_encoding() {
        let view = two_track_view();
        assert_eq!(view.sample(1, 0), None, "a non-finite centre is absent");
        assert_eq!(view.sample(1, 1), Some([1.0, 2.0, 3.0, 4.0, 5.0, 6.0]));
        let data = view.to_json();
        assert_eq!(data["format"], DATA_FORMAT);
        assert_eq!(data["ticks"], 2);
        let samples = decode_f32s(&data, "samples").unwrap();
        assert_eq!(samples.len(), 2 * 2 * SAMPLE_WIDTH);
        assert_eq!(&samples[..3], &[0.1, 0.2, 0.3]);
        assert_eq!(&samples[6..12], &[0.0, 0.0, 0.0, 0.0, 0.0, 0.29]);
        assert!(samples[12..18].iter().all(|v| v.is_nan()));
        assert_eq!(&samples[18..24], &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        let latency = decode_f32s(&data, "latency_us").unwrap();
        assert_eq!(latency[0], 123.5);
        assert!(latency[1].is_nan());
        assert_eq!(decode_f64s(&data, "tick").unwrap(), [7.0, 8.0]);
        assert_eq!(decode_f64s(&data, "episode").unwrap(), [0.0, 1.0]);
        assert_eq!(data["marks"][1], json!([1, "miss", "policy_late"]));
        assert_eq!(data["tracks"][1]["shape"], "cylinder");
    }

    #[test]
    fn the_page_embeds_the_data_once_and_nothing_from_a_network() {
        let view = two_track_view();
        let mut page = Vec::new();
        view.write_html(&mut page).unwrap();
        let page = String::from_utf8(page).unwrap();
        assert!(!page.contains(DATA_PLACEHOLDER));
        // The title's "</script>" cannot close the data's element.
        assert_eq!(
            page.matches("</script>").count(),
            TEMPLATE.matches("</script>").count()
        );
        assert_eq!(embedded_data(&page).unwrap(), view.to_json());
        // Self-contained: no script, style or image fetched from anywhere.
        for needle in ["http:", "https:", "src=", "href=", "url(", "import "] {
            assert!(!page.contains(needle), "the page contains {needle:?}");
        }
    }

    #[test]
    #[should_panic(expected = "is not a sphere")]
    fn a_sample_of_the_wrong_shape_is_refused() {
        let mut view = two_track_view();
        view.set_sphere(1, [0.0; 3]);
    }

    #[test]
    fn rotation_by_a_quaternion() {
        let half = std::f64::consts::FRAC_1_SQRT_2;
        // 90 degrees about x takes z to -y.
        let r = rotate([half, 0.0, 0.0, half], [0.0, 0.0, 1.0]);
        assert!((r[0]).abs() < 1e-12 && (r[1] + 1.0).abs() < 1e-12 && r[2].abs() < 1e-12);
        assert_eq!(
            rotate([0.0, 0.0, 0.0, 1.0], [1.0, 2.0, 3.0]),
            [1.0, 2.0, 3.0]
        );
    }
}
