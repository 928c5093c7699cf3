//! `sim-process`: the simulator's command line.
//!
//! Every subcommand is one variant of [`Command`] and one function; bad
//! input of any kind ends in a one-line `error: ...` on stderr and exit
//! code 2.

mod scene;
mod serve;

use std::fmt::Write as _;
use std::process::ExitCode;

use clap::{Args, Parser, Subcommand, ValueEnum};
use glam::DVec3;
use rally_sim::command::held_still;
use rally_sim::config::PosePerturbation;
use rally_sim::{BallDistribution, SimConfig, Throw, World, bench};
use shm_schemas::robot::CONTROL_DT;

#[derive(Parser)]
#[command(
    name = "sim-process",
    version,
    about = "Rally's table-tennis simulator"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Ball trajectory of one throw with the robot held still.
    Trajectory(TrajectoryArgs),
    /// Accepted throws sampled from a ball distribution.
    Throws(ThrowsArgs),
    /// Full-episode throughput with a fixed joint-velocity pattern.
    Bench(BenchArgs),
    /// Serve the 100 Hz loop over shared memory (owns the clock).
    Serve(Box<serve::ServeArgs>),
    /// Re-simulate a recording's world (`rally replay --world`): the world of the recorded
    /// command line, stepped with the recorded commands, every observation compared bit for
    /// bit with the recorded one (exit 0 only when all are identical).
    ReplayWorld(ReplayWorldArgs),
}

#[derive(Args)]
struct ReplayWorldArgs {
    /// The recording (`rally play|soak --record RUN.mcap`).
    recording: std::path::PathBuf,
}

#[derive(Clone, Copy, ValueEnum)]
enum Format {
    Csv,
    Json,
}

#[derive(Args)]
struct TrajectoryArgs {
    /// Initial ball state X0,Y0,Z0,VX,VY,VZ (m, m/s).
    #[arg(long, value_parser = parse_throw, allow_hyphen_values = true)]
    throw: [f64; 6],
    /// Control steps to simulate (at most; the episode may end earlier).
    #[arg(long, default_value_t = 300, allow_hyphen_values = true, value_parser = clap::value_parser!(u32).range(1..=100_000))]
    steps: u32,
    #[arg(long, value_enum, default_value_t = Format::Csv)]
    format: Format,
}

#[derive(Args)]
struct ThrowsArgs {
    /// forehand, backhand, full or range:A,B
    #[arg(long, value_parser = parse_distribution)]
    dist: BallDistribution,
    /// Number of throws.
    #[arg(long, allow_hyphen_values = true, value_parser = clap::value_parser!(u64).range(1..=10_000_000))]
    n: u64,
    #[arg(long, allow_hyphen_values = true)]
    seed: u64,
    #[arg(long, value_enum, default_value_t = Format::Csv)]
    format: Format,
}

#[derive(Args)]
struct BenchArgs {
    #[arg(long, default_value_t = 3.0, allow_hyphen_values = true, value_parser = parse_seconds)]
    seconds: f64,
    #[arg(long, default_value_t = 1, allow_hyphen_values = true, value_parser = clap::value_parser!(u32).range(1..=1024))]
    threads: u32,
    /// Also run the first releases' robot (kinematic, no ball-arm contact), alternating
    /// with today's three times, and print both medians and their ratio.
    #[arg(long)]
    compare_first_release: bool,
}

fn parse_throw(text: &str) -> Result<[f64; 6], String> {
    let parts: Vec<&str> = text.split(',').collect();
    if parts.len() != 6 {
        return Err(format!(
            "expected 6 comma-separated numbers X0,Y0,Z0,VX,VY,VZ, got {}",
            parts.len()
        ));
    }
    let mut values = [0.0; 6];
    for (value, part) in values.iter_mut().zip(&parts) {
        *value = part
            .trim()
            .parse::<f64>()
            .map_err(|_| format!("{part:?} is not a number"))?;
        if !value.is_finite() {
            return Err(format!("{part:?} is not a finite number"));
        }
    }
    Ok(values)
}

fn parse_distribution(text: &str) -> Result<BallDistribution, String> {
    text.parse()
        .map_err(|error: rally_sim::DistributionError| error.to_string())
}

fn parse_seconds(text: &str) -> Result<f64, String> {
    match text.parse::<f64>() {
        Ok(seconds) if seconds.is_finite() && seconds > 0.0 && seconds <= 3600.0 => Ok(seconds),
        Ok(_) => Err(format!("{text:?} must be a number of seconds in (0, 3600]")),
        Err(_) => Err(format!("{text:?} is not a number")),
    }
}

/// A CSV number: shortest round-trip form, in exponent notation when the
/// plain form would be very long (tiny or huge magnitudes).
struct Number(f64);

impl std::fmt::Display for Number {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let magnitude = self.0.abs();
        if magnitude != 0.0 && !(1e-4..1e7).contains(&magnitude) {
            write!(f, "{:e}", self.0)
        } else {
            write!(f, "{}", self.0)
        }
    }
}

/// Failure of a subcommand: a one-line message.
struct Failure(String);

impl<E: std::fmt::Display> From<E> for Failure {
    fn from(error: E) -> Self {
        Failure(error.to_string())
    }
}

fn trajectory(args: &TrajectoryArgs) -> Result<String, Failure> {
    let config = SimConfig {
        time_limit_steps: args.steps as usize,
        pose_perturbation: PosePerturbation {
            linear: 0.0,
            angular: 0.0,
        },
        ..SimConfig::default()
    };
    let [x0, y0, z0, vx, vy, vz] = args.throw;
    let throw = Throw::from_state(&config, DVec3::new(x0, y0, z0), DVec3::new(vx, vy, vz))?;
    let mut world = World::new(config.clone())?;
    world.reset_with_throw(0, throw);
    let mut rows = vec![(0usize, world.ball(), "none")];
    for step in 1..=args.steps as usize {
        let result = world.step(&held_still());
        rows.push((step, result.ball, result.events.name()));
        if result.done {
            break;
        }
    }
    let mut out = String::new();
    match args.format {
        Format::Csv => {
            out.push_str("step,t,x,y,z,vx,vy,vz,event\n");
            for (step, ball, event) in &rows {
                let (p, v) = (ball.position, ball.velocity);
                let t = *step as f64 * CONTROL_DT;
                writeln!(
                    out,
                    "{step},{t},{},{},{},{},{},{},{event}",
                    Number(p.x),
                    Number(p.y),
                    Number(p.z),
                    Number(v.x),
                    Number(v.y),
                    Number(v.z)
                )
                .expect("writing to a String cannot fail");
            }
        }
        Format::Json => {
            let rows: Vec<_> = rows
                .iter()
                .map(|(step, ball, event)| {
                    let (p, v) = (ball.position, ball.velocity);
                    serde_json::json!({
                        "step": step, "t": *step as f64 * CONTROL_DT,
                        "x": p.x, "y": p.y, "z": p.z, "vx": v.x, "vy": v.y, "vz": v.z,
                        "event": event,
                    })
                })
                .collect();
            let document = serde_json::json!({
                "params": {
                    "dt": CONTROL_DT,
                    "gravity": config.gravity,
                    "ball_radius": config.ball_radius,
                    "table_restitution": config.table_restitution,
                    "table_tangential": config.table_tangential,
                    "paddle_restitution": config.paddle_restitution,
                    "paddle_tangential": config.paddle_tangential,
                    "net_restitution": config.net_restitution,
                    "drag": config.drag.enabled,
                },
                "rows": rows,
            });
            out = document.to_string();
            out.push('\n');
        }
    }
    Ok(out)
}

fn throws(args: &ThrowsArgs) -> Result<String, Failure> {
    // The throws of episodes 0..n of a run seeded `--seed`: those `rally play --seed` and
    // `trainer eval --seed` play on the same distribution.
    let config = SimConfig {
        distribution: args.dist,
        ..SimConfig::default()
    };
    let world = World::new(config)?;
    let mut out = String::new();
    let mut rows = Vec::new();
    if let Format::Csv = args.format {
        out.push_str("x0,y0,z0,vx,vy,vz,x1,y1\n");
    }
    for episode in 0..args.n {
        let throw = world.throw_of(shm_schemas::seeds::eval_episode(args.seed, episode))?;
        let (p, v, t) = (throw.position, throw.velocity, throw.target);
        match args.format {
            Format::Csv => writeln!(
                out,
                "{},{},{},{},{},{},{},{}",
                Number(p.x),
                Number(p.y),
                Number(p.z),
                Number(v.x),
                Number(v.y),
                Number(v.z),
                Number(t.x),
                Number(t.y)
            )
                .expect("writing to a String cannot fail"),
            Format::Json => rows.push(serde_json::json!({
                "x0": p.x, "y0": p.y, "z0": p.z, "vx": v.x, "vy": v.y, "vz": v.z, "x1": t.x, "y1": t.y,
            })),
        }
    }
    if let Format::Json = args.format {
        out = serde_json::json!({ "distribution": args.dist.to_string(), "seed": args.seed, "throws": rows })
            .to_string();
        out.push('\n');
    }
    Ok(out)
}

fn bench(args: &BenchArgs) -> Result<String, Failure> {
    let threads = args.threads as usize;
    if !args.compare_first_release {
        let report = bench::run(&SimConfig::default(), args.seconds, threads)?;
        return Ok(format!("{}\n", serde_json::to_string(&report)?));
    }
    let (mut honest, mut first) = (Vec::new(), Vec::new());
    for _ in 0..3 {
        let old = SimConfig::default().first_release_robot();
        first.push(bench::run(&old, args.seconds, threads)?.control_steps_per_s);
        honest.push(bench::run(&SimConfig::default(), args.seconds, threads)?.control_steps_per_s);
    }
    let ratios: Vec<f64> = honest.iter().zip(&first).map(|(h, f)| h / f).collect();
    let median = |values: &[f64]| {
        let mut sorted = values.to_vec();
        sorted.sort_by(f64::total_cmp);
        sorted[sorted.len() / 2]
    };
    let report = serde_json::json!({
        "threads": threads,
        "control_steps_per_s": median(&honest),
        "first_release_control_steps_per_s": median(&first),
        "ratio_per_pair": ratios,
        "median_ratio": median(&ratios),
    });
    Ok(format!("{report}\n"))
}

/// `replay-world`: the simulator's options are those of the recorded command line (parsed
/// as `serve` parses them, so the same distribution, seed and throws), the world this
/// binary's, the comparison the runtime's.
fn replay_world(args: &ReplayWorldArgs) -> ExitCode {
    use rally_runtime::loops::replay_world::{WorldRun, resimulate};
    let path = args.recording.display();
    let bad = |message: String| rally_cli::fail("sim-process", message, rally_cli::BAD_INPUT);
    let recording = match rally_runtime::record::reader::Recording::open(&args.recording) {
        Ok(recording) => recording,
        Err(e) => return bad(e.to_string()),
    };
    let argv: Vec<String> = recording.config["argv"]
        .as_array()
        .map(|a| {
            a.iter()
                .filter_map(|v| v.as_str().map(String::from))
                .collect()
        })
        .unwrap_or_default();
    let serve = match Cli::try_parse_from(&argv) {
        Ok(Cli {
            command: Command::Serve(serve),
        }) => serve,
        Ok(_) => {
            return bad(format!(
                "cannot re-simulate {path}: its recorded command line is not a sim-process serve"
            ));
        }
        Err(e) => {
            return bad(format!(
                "cannot re-simulate {path}: its recorded command line does not parse: {}",
                rally_cli::one_line("sim-process", &e)
            ));
        }
    };
    let run = WorldRun {
        seed: serve.serve.seed,
        throws: serve.serve.throws,
        period_us: serve.serve.period_us,
        mode: serve.serve.mode,
    };
    let mut world = match serve::world_backend(serve.dist) {
        Ok(world) => world,
        Err(e) => return bad(format!("cannot re-simulate {path}: {e}")),
    };
    let outcome = match resimulate(&recording, &run, &mut world) {
        Ok(outcome) => outcome,
        Err(e) => return bad(format!("cannot re-simulate {path}: {e}")),
    };
    let mode = recording.mode();
    if outcome.identical() {
        println!(
            "world replay: {} observations of {path} ({mode} run, {} episodes re-simulated): all bit-identical",
            outcome.compared, outcome.episodes
        );
        return ExitCode::SUCCESS;
    }
    match &outcome.first {
        Some(first) => println!(
            "world replay: {} of {} observations differ ({mode} run); first at tick {}, {}: recorded {}, re-simulated {}",
            outcome.differing,
            outcome.compared,
            first.tick,
            first.field,
            first.recorded,
            first.resimulated
        ),
        None => println!(
            "world replay: {} observations of {path} come after the re-simulated run's end",
            outcome.past_the_end
        ),
    }
    rally_cli::fail(
        "sim-process",
        format!(
            "the re-simulated world diverged from {path}{}",
            outcome
                .first
                .as_ref()
                .map_or(String::new(), |first| format!(" at tick {}", first.tick))
        ),
        rally_cli::RUN_FAILED,
    )
}

fn main() -> ExitCode {
    let cli = match rally_cli::parse::<Cli>("sim-process") {
        Ok(cli) => cli,
        Err(code) => return code,
    };
    let result = match &cli.command {
        Command::Trajectory(args) => trajectory(args),
        Command::Throws(args) => throws(args),
        Command::Bench(args) => bench(args),
        Command::Serve(args) => return serve::run(args),
        Command::ReplayWorld(args) => return replay_world(args),
    };
    match result {
        Ok(text) => {
            use std::io::Write;
            // A closed pipe (e.g. `| head`) is not an error of ours.
            let _ = std::io::stdout().lock().write_all(text.as_bytes());
            ExitCode::SUCCESS
        }
        Err(Failure(message)) => rally_cli::fail("sim-process", message, rally_cli::BAD_INPUT),
    }
}
