//! Seeded mutation fuzzing of Rally's parsers: policy blobs (`rally_policy::parse_blob`),
//! experiment files (`rally_trainer::config::Experiment::parse`) and the frames a peer
//! sends over shared memory (`shm_schemas`' observation, command and verdict frames).
//!
//! Each input is a corpus entry (a real blob, a real experiment file, a real frame)
//! changed by a stack of random mutations: byte flips and overwrites, inserted, deleted,
//! duplicated and spliced ranges, and, for text, numbers replaced by extreme values, words
//! by other words of the corpus, lines deleted or repeated. Input `i` of a run depends
//! only on the run's seed and `i`, so a run's counts are the same on any thread count and
//! any input can be regenerated alone. The oracle: the parser returns (accepting or
//! refusing) without panicking, a refusal is one line, and what it accepts survives the
//! uses that follow acceptance (a blob runs and round-trips; an experiment builds its
//! simulator, its policy and its ES state and round-trips through TOML). This is not
//! coverage-guided: mutations start from valid inputs so that most reach deep into the
//! validation, which is where the parsers' checks live.

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::Path;

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use shm_schemas::frames::FRAME_JOINT_COUNT;

/// What is fuzzed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Target {
    /// Policy blobs, through `rally_policy::parse_blob`.
    Blob,
    /// Experiment files, through `rally_trainer::config::Experiment::parse`.
    Experiment,
    /// Observation, command and verdict frames as a peer could write them.
    Frames,
}

impl Target {
    /// Every target, in the order `--target all` runs them.
    pub const ALL: [Target; 3] = [Target::Blob, Target::Experiment, Target::Frames];

    /// The target's command-line name.
    pub fn name(self) -> &'static str {
        match self {
            Target::Blob => "blob",
            Target::Experiment => "experiment",
            Target::Frames => "frames",
        }
    }

    /// The target named `text`, or why there is none.
    pub fn parse(text: &str) -> Result<Target, String> {
        Target::ALL
            .into_iter()
            .find(|t| t.name() == text)
            .ok_or_else(|| {
                format!("unknown fuzz target `{text}`, expected blob, experiment or frames")
            })
    }
}

/// How a run makes its inputs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Generator {
    /// Byte and text mutations of corpus entries ([`input`]).
    Mutation,
    /// Structured, property-based inputs built with `arbitrary` from the corpus entries'
    /// structure ([`crate::fuzz_structured`]).
    Structured,
}

impl Generator {
    /// Both, in the order `--generator all` runs them.
    pub const ALL: [Generator; 2] = [Generator::Mutation, Generator::Structured];

    /// The generator's command-line name.
    pub fn name(self) -> &'static str {
        match self {
            Generator::Mutation => "mutation",
            Generator::Structured => "structured",
        }
    }

    /// The generator named `text`, or why there is none.
    pub fn parse(text: &str) -> Result<Generator, String> {
        Generator::ALL
            .into_iter()
            .find(|g| g.name() == text)
            .ok_or_else(|| format!("unknown generator `{text}`, expected mutation or structured"))
    }

    /// Input `index` of a run seeded `seed`.
    pub fn input(self, target: Target, corpus: &[Vec<u8>], seed: u64, index: u64) -> Vec<u8> {
        match self {
            Generator::Mutation => input(target, corpus, seed, index),
            Generator::Structured => crate::fuzz_structured::input(target, corpus, seed, index),
        }
    }
}

/// One input's verdict.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Verdict {
    /// The parser accepted the input and it survived the uses that follow.
    Accepted,
    /// The parser refused the input with a one-line reason.
    Refused,
    /// The oracle failed: a panic, a multi-line refusal, or an accepted input that does
    /// not survive its uses. The text says which.
    Failed(String),
}

/// The counts of a run.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct FuzzReport {
    /// Inputs generated and tried.
    pub inputs: u64,
    /// Inputs the parser accepted (and that survived their uses).
    pub accepted: u64,
    /// Inputs the parser refused cleanly.
    pub refused: u64,
    /// (input index, what failed), the first few.
    pub failures: Vec<(u64, String)>,
    /// Inputs on which the oracle failed (all of them; `failures` keeps the first few).
    pub failure_count: u64,
}

/// Failures kept in a report (all are counted).
const KEPT_FAILURES: usize = 20;

/// The corpus of a target: the files it starts from, as bytes.
pub fn corpus(target: Target, root: &Path) -> Result<Vec<Vec<u8>>, String> {
    let mut entries = Vec::new();
    match target {
        Target::Blob => {
            for path in files_with_extension(&root.join("policies"), "safetensors")? {
                entries.push(read(&path)?);
            }
            // Every architecture, with and without filter and clip.
            use rally_policy::{Architecture, CnnSpec, MlpSpec, PolicyParams};
            let mlp = MlpSpec::new(&[16, 8]).map_err(|e| e.to_string())?;
            for (i, architecture) in [Architecture::Cnn(CnnSpec::ES), Architecture::Mlp(mlp)]
                .into_iter()
                .enumerate()
            {
                let mut params = PolicyParams::initialize(architecture, 7 + i as u64);
                params
                    .set_action_filter_hz(Some(5.0))
                    .map_err(|e| e.to_string())?;
                entries.push(params.to_bytes());
            }
        }
        Target::Experiment => {
            for path in files_with_extension(&root.join("experiments"), "toml")? {
                // The suite's table of the paper's values is not an experiment.
                if path.file_name().is_some_and(|n| n == "paper-values.toml") {
                    continue;
                }
                entries.push(read(&path)?);
            }
        }
        Target::Frames => {
            use shm_schemas::frames::{CommandFrame, ObservationFrame, ParamVerdict};
            let mut observation = ObservationFrame::ZERO;
            observation.sequence = 41;
            observation.joints = [0.1, -1.8, -1.2, 0.4, 0.3, 0.0, -0.7, 0.0];
            observation.ball = [-0.2, 1.5, 0.3];
            observation.period_us = 10_000;
            entries.push(frame_bytes(&observation));
            entries.push(frame_bytes(&CommandFrame::safe(41, 0xfeed, 0)));
            entries.push(frame_bytes(&ParamVerdict::rejected(
                0xfeed,
                "tensor `conv1.gate.bias` element 3 is NaN",
            )));
            entries.push(frame_bytes(&ParamVerdict::accepted(0xbeef, 1200, 90_000)));
        }
    }
    if entries.is_empty() {
        return Err(format!(
            "no corpus for {} under {}",
            target.name(),
            root.display()
        ));
    }
    Ok(entries)
}

fn read(path: &Path) -> Result<Vec<u8>, String> {
    std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))
}

fn files_with_extension(dir: &Path, extension: &str) -> Result<Vec<std::path::PathBuf>, String> {
    let mut found = Vec::new();
    let mut pending = vec![dir.to_path_buf()];
    while let Some(dir) = pending.pop() {
        let entries = std::fs::read_dir(&dir).map_err(|e| format!("{}: {e}", dir.display()))?;
        for entry in entries {
            let path = entry.map_err(|e| e.to_string())?.path();
            if path.is_dir() {
                pending.push(path);
            } else if path.extension().is_some_and(|e| e == extension) {
                found.push(path);
            }
        }
    }
    found.sort();
    Ok(found)
}

fn frame_bytes<T: Copy>(frame: &T) -> Vec<u8> {
    let mut bytes = vec![0u8; std::mem::size_of::<T>()];
    // SAFETY: the frames are #[repr(C)] plain data of integers, floats and byte arrays;
    // reading their bytes (padding included, which is initialized by the copy into a
    // zeroed buffer below) is defined.
    unsafe {
        std::ptr::copy_nonoverlapping(
            (frame as *const T).cast::<u8>(),
            bytes.as_mut_ptr(),
            bytes.len(),
        );
    }
    bytes
}

/// A frame of type `T` from the first bytes of `input` (zero-padded): what a peer could
/// have written into the shared sample.
fn frame_from<T: Copy>(input: &[u8]) -> T {
    let mut bytes = vec![0u8; std::mem::size_of::<T>()];
    let n = input.len().min(bytes.len());
    bytes[..n].copy_from_slice(&input[..n]);
    // SAFETY: every bit pattern is a valid value of the frames' fields (u32, u64, f64, u8
    // arrays); read_unaligned because the Vec's buffer has u8 alignment.
    unsafe { std::ptr::read_unaligned(bytes.as_ptr().cast::<T>()) }
}

/// The seed of input `index` of a run seeded `seed` (the project's one seed scheme).
fn input_seed(seed: u64, index: u64) -> u64 {
    shm_schemas::seeds::derive(&[seed, index])
}

/// Input `index` of a run: a corpus entry with 1-6 stacked mutations.
pub fn input(target: Target, corpus: &[Vec<u8>], seed: u64, index: u64) -> Vec<u8> {
    let mut rng = ChaCha8Rng::seed_from_u64(input_seed(seed, index));
    let mut bytes = corpus[rng.random_range(0..corpus.len())].clone();
    let text = target == Target::Experiment;
    for _ in 0..rng.random_range(1..=6) {
        mutate(&mut bytes, corpus, text, &mut rng);
    }
    bytes
}

/// Values that break parsers: limits, signs, non-numbers, overflows.
const INTERESTING_NUMBERS: [&str; 18] = [
    "0",
    "-1",
    "1",
    "-0.0",
    "1e308",
    "1e999",
    "-1e999",
    "nan",
    "inf",
    "-inf",
    "4000000000000",
    "18446744073709551616",
    "9223372036854775807",
    "1e-320",
    "0.5",
    "255",
    "65536",
    "\"x\"",
];
const INTERESTING_BYTES: [u8; 12] = [
    0, 0xff, 0x7f, 0x80, b'"', b'{', b'}', b',', b'[', b']', b'=', b'\n',
];
const INTERESTING_WORDS: [u64; 8] = [
    0,
    u64::MAX,
    1 << 31,
    1 << 32,
    1 << 63,
    0x7ff0_0000_0000_0000, // +inf as f64
    0x7ff8_0000_0000_0000, // NaN as f64
    0x7f80_0000,           // +inf as f32
];

fn mutate(bytes: &mut Vec<u8>, corpus: &[Vec<u8>], text: bool, rng: &mut ChaCha8Rng) {
    let kinds = if text { 12 } else { 9 };
    let len = bytes.len();
    match rng.random_range(0..kinds) {
        0 if len > 0 => {
            let at = rng.random_range(0..len);
            bytes[at] ^= 1 << rng.random_range(0..8);
        }
        1 if len > 0 => {
            let at = rng.random_range(0..len);
            bytes[at] = INTERESTING_BYTES[rng.random_range(0..INTERESTING_BYTES.len())];
        }
        2 => {
            let at = rng.random_range(0..=len);
            let junk: Vec<u8> = (0..rng.random_range(1..32)).map(|_| rng.random()).collect();
            bytes.splice(at..at, junk);
        }
        3 if len > 0 => {
            let at = rng.random_range(0..len);
            let end = (at + rng.random_range(1..64)).min(len);
            bytes.drain(at..end);
        }
        4 if len > 0 => {
            let at = rng.random_range(0..len);
            let end = (at + rng.random_range(1..64)).min(len);
            let copy = bytes[at..end].to_vec();
            let to = rng.random_range(0..=len);
            bytes.splice(to..to, copy);
        }
        5 => bytes.truncate(rng.random_range(0..=len)),
        6 => {
            // Splice: this input's prefix, another entry's suffix.
            let other = &corpus[rng.random_range(0..corpus.len())];
            let cut = rng.random_range(0..=len);
            let from = rng.random_range(0..=other.len());
            bytes.truncate(cut);
            bytes.extend_from_slice(&other[from..]);
        }
        7 if len >= 8 => {
            let at = rng.random_range(0..=len - 8);
            let word = INTERESTING_WORDS[rng.random_range(0..INTERESTING_WORDS.len())];
            bytes[at..at + 8].copy_from_slice(&word.to_le_bytes());
        }
        8 => replace_number(bytes, rng),
        9 => replace_word(bytes, corpus, rng),
        10 => delete_or_repeat_line(bytes, rng),
        11 => replace_number(bytes, rng),
        _ => {}
    }
}

/// Replaces a run of digits (a number in a TOML file or a JSON header) with an
/// interesting number.
fn replace_number(bytes: &mut Vec<u8>, rng: &mut ChaCha8Rng) {
    let starts: Vec<usize> = (0..bytes.len())
        .filter(|&i| bytes[i].is_ascii_digit() && (i == 0 || !bytes[i - 1].is_ascii_digit()))
        .collect();
    if starts.is_empty() {
        return;
    }
    let start = starts[rng.random_range(0..starts.len())];
    let mut end = start;
    while end < bytes.len() && (bytes[end].is_ascii_digit() || bytes[end] == b'.') {
        end += 1;
    }
    let number = INTERESTING_NUMBERS[rng.random_range(0..INTERESTING_NUMBERS.len())];
    bytes.splice(start..end, number.bytes());
}

fn words(bytes: &[u8]) -> Vec<(usize, usize)> {
    let mut spans = Vec::new();
    let mut i = 0;
    while i < bytes.len() {
        if bytes[i].is_ascii_alphabetic() || bytes[i] == b'_' {
            let start = i;
            while i < bytes.len() && (bytes[i].is_ascii_alphanumeric() || bytes[i] == b'_') {
                i += 1;
            }
            spans.push((start, i));
        } else {
            i += 1;
        }
    }
    spans
}

/// Replaces a word (a key, a value such as `forehand`) with a word from any corpus entry.
fn replace_word(bytes: &mut Vec<u8>, corpus: &[Vec<u8>], rng: &mut ChaCha8Rng) {
    let here = words(bytes);
    let donor = &corpus[rng.random_range(0..corpus.len())];
    let there = words(donor);
    if here.is_empty() || there.is_empty() {
        return;
    }
    let (start, end) = here[rng.random_range(0..here.len())];
    let (from, to) = there[rng.random_range(0..there.len())];
    let word = donor[from..to].to_vec();
    bytes.splice(start..end, word);
}

fn delete_or_repeat_line(bytes: &mut Vec<u8>, rng: &mut ChaCha8Rng) {
    let mut lines: Vec<Vec<u8>> = bytes.split(|&b| b == b'\n').map(<[u8]>::to_vec).collect();
    let at = rng.random_range(0..lines.len());
    if rng.random_bool(0.5) {
        lines.remove(at);
    } else {
        let line = lines[at].clone();
        let to = rng.random_range(0..=lines.len());
        lines.insert(to, line);
    }
    *bytes = lines.join(&b'\n');
}

/// Runs the target's parser and the uses that follow acceptance on one input.
pub fn check(target: Target, input: &[u8]) -> Verdict {
    guarded(|| check_unguarded(target, input))
}

/// Runs `judge`, turning a panic into [`Verdict::Failed`] with its message.
pub fn guarded(judge: impl FnOnce() -> Verdict) -> Verdict {
    match catch_unwind(AssertUnwindSafe(judge)) {
        Ok(verdict) => verdict,
        Err(payload) => {
            let message = payload
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| payload.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_else(|| "non-string panic".into());
            Verdict::Failed(format!("panic: {message}"))
        }
    }
}

fn refused(message: String) -> Verdict {
    if message.contains('\n') || message.is_empty() {
        Verdict::Failed(format!("refusal is not one line: {message:?}"))
    } else {
        Verdict::Refused
    }
}

fn check_unguarded(target: Target, input: &[u8]) -> Verdict {
    match target {
        Target::Blob => check_blob(input),
        Target::Experiment => check_experiment(input),
        Target::Frames => check_frames(input),
    }
}

fn check_blob(input: &[u8]) -> Verdict {
    use rally_policy::hierarchical::PolicyBlob;
    // The parser the policy process and `rally publish` use: either kind of blob.
    let blob = match PolicyBlob::parse(input) {
        Ok(blob) => blob,
        Err(error) => return refused(error.to_string()),
    };
    // Accepted: every network in it runs (the probe already ran each once; run them again
    // from outside) and the blob round-trips to the same content.
    let (networks, bytes) = match &blob {
        PolicyBlob::Single(params) => (vec![params], params.to_bytes()),
        PolicyBlob::Hierarchical(pair) => (vec![&pair.forehand, &pair.backhand], pair.to_bytes()),
    };
    for params in networks {
        if let Err(error) = rally_policy::probe(params) {
            return Verdict::Failed(format!("accepted blob fails the probe: {error}"));
        }
    }
    match PolicyBlob::parse(&bytes) {
        Ok(again) if again.content_hash() == blob.content_hash() => Verdict::Accepted,
        Ok(_) => Verdict::Failed("accepted blob does not round-trip to the same hash".into()),
        Err(error) => Verdict::Failed(format!("accepted blob's bytes are refused: {error}")),
    }
}

fn check_experiment(input: &[u8]) -> Verdict {
    let Ok(source) = std::str::from_utf8(input) else {
        // Experiment::load reads text; bytes that are not UTF-8 never reach the parser.
        return Verdict::Refused;
    };
    use rally_trainer::config::Experiment;
    let path = Path::new("fuzz.toml");
    let experiment = match Experiment::parse(source, path) {
        Ok(experiment) => experiment,
        Err(error) => return refused(error.to_string()),
    };
    // Accepted: what a run builds first from it must build (or refuse in one line), and
    // the experiment must round-trip through its TOML.
    for (stage, spec) in experiment.stages.iter().enumerate() {
        if let Err(message) = experiment.sim_config(spec.ball) {
            return Verdict::Failed(format!(
                "stage {stage}: accepted, but its simulator is refused: {message}"
            ));
        }
        if let Err(message) = experiment.stage_thresholds(stage) {
            return Verdict::Failed(format!(
                "stage {stage}: accepted, but its thresholds are refused: {message}"
            ));
        }
        let _ = spec.es_config(&experiment.es);
    }
    match rally_trainer::train::initial_params(&experiment) {
        Ok(params) => {
            let _ = rally_trainer::es::EsState::new(&experiment.es, params.flat().to_vec());
        }
        Err(error) => {
            return Verdict::Failed(format!("accepted, but its policy is refused: {error}"));
        }
    }
    match Experiment::parse(&experiment.to_toml(), path) {
        Ok(again) if again == experiment => Verdict::Accepted,
        Ok(_) => Verdict::Failed("accepted experiment does not round-trip through TOML".into()),
        Err(error) => Verdict::Failed(format!("accepted experiment's TOML is refused: {error}")),
    }
}

fn check_frames(input: &[u8]) -> Verdict {
    use shm_schemas::frames::{CommandFrame, ObservationFrame, ParamVerdict, SAFE_VELOCITIES};
    // The same bytes read as each frame a peer can write: what the receiving side
    // computes from a frame must not panic whatever the peer wrote.
    let observation: ObservationFrame = frame_from(input);
    let finite = observation.is_finite();
    let command: CommandFrame = frame_from(input);
    let _ = command.velocities.iter().all(|v| v.is_finite());
    let verdict: ParamVerdict = frame_from(input);
    let reason = verdict.reason();
    let _ = format!("{verdict:?}");
    if reason.len() > shm_schemas::frames::VERDICT_REASON_BYTES {
        return Verdict::Failed(format!("verdict reason of {} bytes", reason.len()));
    }
    // The simulator's rule for a command (a non-finite velocity means the safe command),
    // then the command drives the robot: whatever finite values the peer wrote (1e308,
    // subnormals, signs), the robot stays inside its position and velocity limits at
    // every sampled instant of the step, and its observation stays finite.
    let judged = if command.velocities.iter().all(|v| v.is_finite()) {
        command.velocities
    } else {
        SAFE_VELOCITIES
    };
    if let Err(what) = drive_robot(&judged) {
        return Verdict::Failed(what);
    }
    if finite {
        Verdict::Accepted
    } else {
        Verdict::Refused
    }
}

/// Control steps each fuzzed command is held for.
const DRIVEN_STEPS: usize = 4;
/// Samples checked within each step.
const SAMPLES_PER_STEP: usize = 5;

/// Steps a world (one per thread, reset to the same throw for every input) under
/// `command` and checks the robot's limits.
fn drive_robot(command: &[f64; FRAME_JOINT_COUNT]) -> Result<(), String> {
    use shm_schemas::robot::{CONTROL_DT, POSITION_LOWER, POSITION_UPPER, VELOCITY_LIMITS};
    thread_local! {
        static WORLD: std::cell::RefCell<rally_sim::World> = std::cell::RefCell::new(
            rally_sim::World::new(rally_sim::SimConfig::default()).expect("the default world")
        );
    }
    // Limits hold to within the servo's rounding.
    const SLACK: f64 = 1e-9;
    WORLD.with_borrow_mut(|world| {
        world
            .reset(1)
            .map_err(|e| format!("the default throw is refused: {e}"))?;
        for step in 0..DRIVEN_STEPS {
            let result = world.step(command);
            let observation = result.observation;
            if !observation.joints.iter().chain(&observation.ball).all(|v| v.is_finite()) {
                return Err(format!("command {command:?}: observation not finite at step {step}"));
            }
            let motion = world.motion();
            for sample in 0..=SAMPLES_PER_STEP {
                let time = CONTROL_DT * sample as f64 / SAMPLES_PER_STEP as f64;
                let positions = motion.positions_at(time);
                let velocities = motion.velocities_at(time);
                for joint in 0..FRAME_JOINT_COUNT {
                    let (p, v) = (positions[joint], velocities[joint]);
                    if !(POSITION_LOWER[joint] - SLACK..=POSITION_UPPER[joint] + SLACK).contains(&p)
                        || v.abs() > VELOCITY_LIMITS[joint] + SLACK
                    {
                        return Err(format!(
                            "command {command:?}: joint {joint} at {p} moving {v} at step {step}, t {time}"
                        ));
                    }
                }
            }
            if result.done {
                break;
            }
        }
        Ok(())
    })
}

/// Runs inputs `0..inputs` of a run seeded `seed` on `threads` threads (input `i` on
/// thread `i % threads`); the report is the same for every thread count.
pub fn run(
    target: Target,
    corpus: &[Vec<u8>],
    inputs: u64,
    seed: u64,
    threads: usize,
) -> FuzzReport {
    run_with(Generator::Mutation, target, corpus, inputs, seed, threads)
}

/// [`run`] with the inputs of `generator`.
pub fn run_with(
    generator: Generator,
    target: Target,
    corpus: &[Vec<u8>],
    inputs: u64,
    seed: u64,
    threads: usize,
) -> FuzzReport {
    let threads = threads.max(1) as u64;
    let parts: Vec<FuzzReport> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..threads)
            .map(|thread| {
                scope.spawn(move || {
                    let mut report = FuzzReport::default();
                    let mut index = thread;
                    while index < inputs {
                        let bytes = generator.input(target, corpus, seed, index);
                        report.inputs += 1;
                        match check(target, &bytes) {
                            Verdict::Accepted => report.accepted += 1,
                            Verdict::Refused => report.refused += 1,
                            Verdict::Failed(what) => {
                                report.failure_count += 1;
                                report.failures.push((index, what));
                                report.failures.truncate(KEPT_FAILURES);
                            }
                        }
                        index += threads;
                    }
                    report
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("fuzz thread"))
            .collect()
    });
    let mut total = FuzzReport::default();
    for part in parts {
        total.inputs += part.inputs;
        total.accepted += part.accepted;
        total.refused += part.refused;
        total.failure_count += part.failure_count;
        total.failures.extend(part.failures);
    }
    total.failures.sort();
    total.failures.truncate(KEPT_FAILURES);
    total
}

/// Silences the default panic message while fuzzing (a caught panic is reported by
/// `check`); returns the previous hook's guard through `restore_panic_output`.
pub fn silence_panics() {
    std::panic::set_hook(Box::new(|_| {}));
}

/// Restores the default panic output.
pub fn restore_panic_output() {
    let _ = std::panic::take_hook();
}
