//! The fuzzer's oracle over a short run of every target: no input may panic a parser, be
//! refused in more than one line, or be accepted and then fail its uses. The long runs
//! (millions of inputs) are `cargo run --release -p rally-benches --bin fuzz`.

use std::path::Path;

use rally_benches::fuzz::{self, Generator, Target, Verdict};

const SMOKE_INPUTS: u64 = 20_000;

fn root() -> &'static Path {
    Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/.."))
}

#[test]
fn no_input_of_a_short_run_fails_the_oracle() {
    for target in Target::ALL {
        let corpus = fuzz::corpus(target, root()).expect("corpus");
        let report = fuzz::run(target, &corpus, SMOKE_INPUTS, 2026, 2);
        assert_eq!(report.inputs, SMOKE_INPUTS, "{}", target.name());
        assert_eq!(
            report.failure_count,
            0,
            "{}: {:?}",
            target.name(),
            report.failures
        );
        // The mutations reach both sides of every parser.
        assert!(report.accepted > 0, "{}: nothing accepted", target.name());
        assert!(report.refused > 0, "{}: nothing refused", target.name());
    }
}

#[test]
fn a_run_is_the_same_on_any_thread_count_and_each_input_regenerates_alone() {
    let corpus = fuzz::corpus(Target::Experiment, root()).expect("corpus");
    let one = fuzz::run(Target::Experiment, &corpus, 3_000, 9, 1);
    let three = fuzz::run(Target::Experiment, &corpus, 3_000, 9, 3);
    assert_eq!(one, three);
    let again = fuzz::input(Target::Experiment, &corpus, 9, 1234);
    assert_eq!(again, fuzz::input(Target::Experiment, &corpus, 9, 1234));
    assert_ne!(again, fuzz::input(Target::Experiment, &corpus, 10, 1234));
}

#[test]
fn the_corpus_itself_is_accepted_and_known_bad_inputs_are_refused() {
    for target in Target::ALL {
        for (i, entry) in fuzz::corpus(target, root())
            .expect("corpus")
            .iter()
            .enumerate()
        {
            assert_eq!(
                fuzz::check(target, entry),
                Verdict::Accepted,
                "{} corpus entry {i}",
                target.name()
            );
        }
    }
    assert_eq!(fuzz::check(Target::Blob, b"not a blob"), Verdict::Refused);
    assert_eq!(
        fuzz::check(Target::Experiment, b"[training]\nupdates = -3\n"),
        Verdict::Refused
    );
    let nan_observation = [0xffu8; 64];
    assert_eq!(
        fuzz::check(Target::Frames, &nan_observation),
        Verdict::Refused
    );
}

#[test]
fn a_panicking_parser_is_a_failure_not_a_crash() {
    fuzz::silence_panics();
    let verdict = fuzz::guarded(|| panic!("boom"));
    fuzz::restore_panic_output();
    assert_eq!(verdict, Verdict::Failed("panic: boom".into()));
}

#[test]
fn no_structured_input_of_a_short_run_fails_the_oracle() {
    for target in Target::ALL {
        let corpus = fuzz::corpus(target, root()).expect("corpus");
        let report = fuzz::run_with(
            Generator::Structured,
            target,
            &corpus,
            SMOKE_INPUTS,
            2026,
            2,
        );
        assert_eq!(report.inputs, SMOKE_INPUTS, "{}", target.name());
        assert_eq!(
            report.failure_count,
            0,
            "{}: {:?}",
            target.name(),
            report.failures
        );
        assert!(report.accepted > 0, "{}: nothing accepted", target.name());
        assert!(report.refused > 0, "{}: nothing refused", target.name());
    }
    // Each structured input regenerates alone, and differs from the mutation input.
    let corpus = fuzz::corpus(Target::Blob, root()).expect("corpus");
    let again = Generator::Structured.input(Target::Blob, &corpus, 9, 77);
    assert_eq!(
        again,
        Generator::Structured.input(Target::Blob, &corpus, 9, 77)
    );
    assert_ne!(
        again,
        Generator::Mutation.input(Target::Blob, &corpus, 9, 77)
    );
}
