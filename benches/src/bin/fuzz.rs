//! Fuzzes Rally's parsers (policy blobs, experiment files, shared-memory frames) with
//! seeded mutations of a corpus of real inputs, or with structured inputs built from the
//! corpus by `arbitrary` (`--generator structured`), and prints the counts; any failure (a
//! panic, a refusal of more than one line, an accepted input that does not survive its
//! uses) is listed with the input's index, which `--show INDEX` regenerates.
//!
//! cargo run --release -p rally-benches --bin fuzz -- [--target blob|experiment|frames|all]
//!     [--generator mutation|structured] [--inputs N] [--seed S] [--threads T] [--show INDEX]
//!
//! Exit 0 when no input failed, 1 when some did, 2 on bad arguments.

use std::path::Path;
use std::time::Instant;

use rally_benches::fuzz::{self, Generator, Target};

struct Args {
    targets: Vec<Target>,
    generator: Generator,
    inputs: u64,
    seed: u64,
    threads: usize,
    show: Option<u64>,
}

fn parse_args() -> Result<Args, String> {
    let mut args = Args {
        targets: Target::ALL.to_vec(),
        generator: Generator::Mutation,
        inputs: 100_000,
        seed: 1,
        threads: std::thread::available_parallelism().map_or(1, |n| n.get()),
        show: None,
    };
    let mut argv = std::env::args().skip(1);
    while let Some(flag) = argv.next() {
        let mut value = || argv.next().ok_or_else(|| format!("{flag} needs a value"));
        let number = |text: String, flag: &str| {
            text.parse::<u64>()
                .map_err(|_| format!("{flag} must be a non-negative integer, got `{text}`"))
        };
        match flag.as_str() {
            "--target" => {
                let text = value()?;
                args.targets = if text == "all" {
                    Target::ALL.to_vec()
                } else {
                    vec![Target::parse(&text)?]
                };
            }
            "--generator" => args.generator = Generator::parse(&value()?)?,
            "--inputs" => args.inputs = number(value()?, "--inputs")?,
            "--seed" => args.seed = number(value()?, "--seed")?,
            "--threads" => {
                let threads = number(value()?, "--threads")?;
                if !(1..=256).contains(&threads) {
                    return Err(format!("--threads must be 1-256, got {threads}"));
                }
                args.threads = threads as usize;
            }
            "--show" => args.show = Some(number(value()?, "--show")?),
            other => return Err(format!("unknown argument `{other}`")),
        }
    }
    Ok(args)
}

fn main() {
    let args = parse_args().unwrap_or_else(|message| {
        eprintln!("error: {message}");
        std::process::exit(2);
    });
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let mut failed = false;
    for target in &args.targets {
        let corpus = fuzz::corpus(*target, &root).unwrap_or_else(|message| {
            eprintln!("error: {message}");
            std::process::exit(2);
        });
        if let Some(index) = args.show {
            let bytes = args.generator.input(*target, &corpus, args.seed, index);
            println!(
                "{} input {index} (seed {}), {} bytes: {:?}\nverdict: {:?}",
                target.name(),
                args.seed,
                bytes.len(),
                String::from_utf8_lossy(&bytes),
                fuzz::check(*target, &bytes)
            );
            continue;
        }
        fuzz::silence_panics();
        let start = Instant::now();
        let report = fuzz::run_with(
            args.generator,
            *target,
            &corpus,
            args.inputs,
            args.seed,
            args.threads,
        );
        let seconds = start.elapsed().as_secs_f64();
        fuzz::restore_panic_output();
        println!(
            "{:<10} {} {} inputs (corpus {}, seed {}, {} threads) in {seconds:.1} s ({:.0}/s): {} accepted, {} refused, {} failed",
            target.name(),
            report.inputs,
            args.generator.name(),
            corpus.len(),
            args.seed,
            args.threads,
            report.inputs as f64 / seconds,
            report.accepted,
            report.refused,
            report.failure_count
        );
        for (index, what) in &report.failures {
            println!("  input {index}: {what}");
        }
        failed |= report.failure_count > 0;
    }
    std::process::exit(i32::from(failed));
}
