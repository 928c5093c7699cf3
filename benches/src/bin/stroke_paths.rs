//! A picture of a policy's two strokes: the paddle's path and the ball's in one successful
//! forehand return and one successful backhand return, seen from above and from the side,
//! as SVG. The stroke of a return is the paddle face at the hit (the evaluation's
//! classifier: the face normal's y component at the contact step).
//!
//! cargo run --release -p rally-benches --bin stroke_paths -- PARAMS OUTPUT.svg [DIST] [SEED]
//!
//! PARAMS is any blob (single or hierarchical); DIST is `full` (default), `forehand` or
//! `backhand`; episodes are played from SEED (default 4242, the evaluation's seed) on until
//! both strokes have a successful return or 10,000 episodes have run. Prints which episodes
//! it drew.

use std::fmt::Write as _;
use std::process::ExitCode;

use glam::DVec3;
use rally_policy::actions_to_velocities;
use rally_policy::hierarchical::{AnyPolicy, PolicyBlob};
use rally_sim::kinematics::ArmPose;
use rally_sim::table::{NET_HEIGHT, TABLE_HALF_LENGTH, TABLE_HALF_WIDTH};
use rally_sim::{BallDistribution, BallEvent, SimConfig, World};

/// One drawn return: the paddle centre and the ball at every step, and the hit's step.
struct Return {
    seed: u64,
    paddle: Vec<DVec3>,
    ball: Vec<DVec3>,
    hit_step: usize,
}

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Stroke {
    Forehand,
    Backhand,
}

/// Plays the episode of `seed`; the return and its stroke if the policy returned the ball.
fn play(
    world: &mut World,
    policy: &mut AnyPolicy,
    seed: u64,
) -> Result<Option<(Stroke, Return)>, String> {
    let mut observation = world
        .reset(seed)
        .map_err(|e| format!("throw of seed {seed}: {e}"))?;
    policy.reset();
    let (mut paddle, mut ball) = (Vec::new(), Vec::new());
    let mut hit: Option<(usize, Stroke)> = None;
    loop {
        let pose = ArmPose::new(world.joints());
        paddle.push(pose.paddle_centre);
        ball.push(world.ball().position);
        let actions = policy
            .act(&observation.to_f32())
            .map_err(|e| format!("seed {seed}: the policy refused an observation: {e}"))?;
        let step = world.step(&actions_to_velocities(&actions));
        if hit.is_none() && step.events.contains(BallEvent::Paddle) {
            // The pose of the contact step, as the evaluation's classifier reads it.
            let stroke = if ArmPose::new(world.joints()).paddle_normal().y >= 0.0 {
                Stroke::Forehand
            } else {
                Stroke::Backhand
            };
            hit = Some((paddle.len(), stroke));
        }
        observation = step.observation;
        if step.done {
            break;
        }
    }
    paddle.push(ArmPose::new(world.joints()).paddle_centre);
    ball.push(world.ball().position);
    let Some((hit_step, stroke)) = hit else {
        return Ok(None);
    };
    Ok(world.record().success.then_some((
        stroke,
        Return {
            seed,
            paddle,
            ball,
            hit_step,
        },
    )))
}

/// One panel: world (horizontal, vertical) coordinates mapped into a box.
struct Panel {
    left: f64,
    top: f64,
    scale: f64,
    /// World coordinates of the panel's left and top edges.
    origin: (f64, f64),
}

impl Panel {
    fn point(&self, (h, v): (f64, f64)) -> (f64, f64) {
        (
            self.left + (h - self.origin.0) * self.scale,
            self.top + (self.origin.1 - v) * self.scale,
        )
    }

    fn polyline(&self, svg: &mut String, points: impl Iterator<Item = (f64, f64)>, style: &str) {
        let mut path = String::new();
        for p in points {
            let (x, y) = self.point(p);
            let _ = write!(path, "{x:.1},{y:.1} ");
        }
        let _ = writeln!(svg, r#"<polyline fill="none" {style} points="{path}"/>"#);
    }
}

fn draw(returns: &[(Stroke, Return)]) -> String {
    let scale = 160.0;
    // Top view: x across (left to right), y along (opponent up). Side view: y along (left
    // to right, the robot at the left), z up.
    let top = Panel {
        left: 40.0,
        top: 50.0,
        scale,
        origin: (-1.2, 1.6),
    };
    let side = Panel {
        left: 480.0,
        top: 50.0,
        scale,
        origin: (-2.2, 1.3),
    };
    let mut svg = String::new();
    let _ = writeln!(
        svg,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="1150" height="600" font-family="sans-serif" font-size="13">"#
    );
    let _ = writeln!(svg, r#"<rect width="100%" height="100%" fill="white"/>"#);
    let _ = writeln!(
        svg,
        r#"<text x="40" y="30">from above (x across, opponent up)</text>"#
    );
    let _ = writeln!(
        svg,
        r#"<text x="480" y="30">from the side (y along, robot left; z up)</text>"#
    );
    // The table and net in both views.
    let (w, l) = (TABLE_HALF_WIDTH, TABLE_HALF_LENGTH);
    top.polyline(
        &mut svg,
        [(-w, -l), (w, -l), (w, l), (-w, l), (-w, -l)].into_iter(),
        r#"stroke="seagreen" stroke-width="2""#,
    );
    top.polyline(
        &mut svg,
        [(-w, 0.0), (w, 0.0)].into_iter(),
        r#"stroke="seagreen" stroke-dasharray="4 3""#,
    );
    side.polyline(
        &mut svg,
        [(-l, 0.0), (l, 0.0)].into_iter(),
        r#"stroke="seagreen" stroke-width="3""#,
    );
    side.polyline(
        &mut svg,
        [(0.0, 0.0), (0.0, NET_HEIGHT)].into_iter(),
        r#"stroke="seagreen" stroke-width="2""#,
    );
    let mut legend_y = 470.0;
    for (stroke, r) in returns {
        let colour = match stroke {
            Stroke::Forehand => "firebrick",
            Stroke::Backhand => "royalblue",
        };
        let paddle = format!(r#"stroke="{colour}" stroke-width="2.5""#);
        let ball = format!(r#"stroke="{colour}" stroke-width="1" stroke-dasharray="3 3""#);
        top.polyline(&mut svg, r.paddle.iter().map(|p| (p.x, p.y)), &paddle);
        top.polyline(&mut svg, r.ball.iter().map(|p| (p.x, p.y)), &ball);
        side.polyline(&mut svg, r.paddle.iter().map(|p| (p.y, p.z)), &paddle);
        side.polyline(&mut svg, r.ball.iter().map(|p| (p.y, p.z)), &ball);
        let hit = r.paddle[r.hit_step];
        for (panel, at) in [(&top, (hit.x, hit.y)), (&side, (hit.y, hit.z))] {
            let (x, y) = panel.point(at);
            let _ = writeln!(
                svg,
                r#"<circle cx="{x:.1}" cy="{y:.1}" r="5" fill="{colour}"/>"#
            );
        }
        let _ = writeln!(
            svg,
            r#"<line x1="480" y1="{legend_y}" x2="510" y2="{legend_y}" {paddle}/><text x="518" y="{:.0}">{stroke:?} return (episode seed {}): paddle centre, solid; ball, dashed; dot: the hit at step {}</text>"#,
            legend_y + 4.0,
            r.seed,
            r.hit_step
        );
        legend_y += 24.0;
    }
    let _ = writeln!(svg, "</svg>");
    svg
}

fn run(args: &[String]) -> Result<String, String> {
    let [params, output, rest @ ..] = args else {
        return Err("usage: stroke_paths PARAMS OUTPUT.svg [full|forehand|backhand] [SEED]".into());
    };
    let distribution = match rest.first().map(String::as_str) {
        None | Some("full") => BallDistribution::Full,
        Some("forehand") => BallDistribution::Forehand,
        Some("backhand") => BallDistribution::Backhand,
        Some(other) => {
            return Err(format!(
                "DIST must be full, forehand or backhand, got `{other}`"
            ));
        }
    };
    let first_seed: u64 = match rest.get(1) {
        None => 4242,
        Some(text) => text
            .parse()
            .map_err(|_| format!("SEED must be a whole number, got `{text}`"))?,
    };
    let blob = PolicyBlob::load(params).map_err(|e| format!("{params}: {e}"))?;
    let mut policy = AnyPolicy::new(&blob);
    let mut world = World::new(SimConfig {
        distribution,
        ..SimConfig::default()
    })
    .map_err(|e| format!("simulator: {e}"))?;
    let mut found: Vec<(Stroke, Return)> = Vec::new();
    for seed in first_seed..first_seed + 10_000 {
        if let Some((stroke, r)) = play(&mut world, &mut policy, seed)?
            && !found.iter().any(|(s, _)| *s == stroke)
        {
            found.push((stroke, r));
            if found.len() == 2 {
                break;
            }
        }
    }
    if found.is_empty() {
        return Err("no successful return in 10,000 episodes: nothing to draw".into());
    }
    found.sort_by_key(|(stroke, _)| *stroke == Stroke::Backhand);
    std::fs::write(output, draw(&found)).map_err(|e| format!("{output}: {e}"))?;
    Ok(found
        .iter()
        .map(|(stroke, r)| {
            format!(
                "{stroke:?} return: episode seed {}, hit at step {}",
                r.seed, r.hit_step
            )
        })
        .chain(
            (found.len() < 2)
                .then(|| "only one stroke returned a ball in 10,000 episodes".to_string()),
        )
        .collect::<Vec<_>>()
        .join("\n"))
}

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    match run(&args) {
        Ok(summary) => {
            println!("{summary}");
            ExitCode::SUCCESS
        }
        Err(message) => {
            eprintln!("stroke_paths: {message}");
            ExitCode::from(2)
        }
    }
}
