//! The one exit convention of `rally`, `sim-process`, `policy-process` and `trainer`:
//! every error is one line on standard error, prefixed with the program's name; bad input
//! (arguments, files, blobs) exits [`BAD_INPUT`], a run that started and failed exits
//! [`RUN_FAILED`], `--help` and `--version` print to standard output and exit 0.

pub mod stop;

use std::process::ExitCode;

/// Exit code for bad input: arguments, files, blobs, anything refused before a run.
pub const BAD_INPUT: u8 = 2;
/// Exit code for a run that started and then failed.
pub const RUN_FAILED: u8 = 1;

/// Parses the command line, or returns the exit code of `--help`, `--version` (printed,
/// 0) or of bad arguments (one line on standard error, [`BAD_INPUT`]).
pub fn parse<C: clap::Parser>(program: &str) -> Result<C, ExitCode> {
    parse_from(program, std::env::args_os())
}

/// [`parse`] over given arguments (the first is the program's path).
pub fn parse_from<C, I, T>(program: &str, args: I) -> Result<C, ExitCode>
where
    C: clap::Parser,
    I: IntoIterator<Item = T>,
    T: Into<std::ffi::OsString> + Clone,
{
    match C::try_parse_from(args) {
        Ok(cli) => Ok(cli),
        Err(error) if !error.use_stderr() => {
            print!("{error}");
            Err(ExitCode::SUCCESS)
        }
        Err(error) => Err(fail(program, one_line(program, &error), BAD_INPUT)),
    }
}

/// Prints `program: message` on standard error and returns exit code `code`.
pub fn fail(program: &str, message: impl std::fmt::Display, code: u8) -> ExitCode {
    // Not eprintln!, which panics when standard error is a closed pipe; and the whole line in
    // one write, which a pipe keeps whole (standard error is unbuffered, so a formatted
    // write is several, and a child's line could be cut by its launcher's in between).
    use std::io::Write;
    let line = format!("{program}: {message}\n");
    let _ = std::io::stderr().write_all(line.as_bytes());
    ExitCode::from(code)
}

/// Clap's usage error as one line: its first paragraph, which names the problem and the
/// arguments (a missing argument is on the lines after the first), without the usage and
/// the help hints.
pub fn one_line(program: &str, error: &clap::Error) -> String {
    if error.kind() == clap::error::ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand {
        return format!("a subcommand is required (see {program} --help)");
    }
    let rendered = error.render().to_string();
    let first_paragraph = rendered.split("\n\n").next().unwrap_or_default();
    let words: Vec<&str> = first_paragraph.split_whitespace().collect();
    if words.is_empty() {
        "invalid arguments".to_string()
    } else {
        words.join(" ").trim_start_matches("error: ").to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser, Debug)]
    #[command(name = "demo", version)]
    struct Demo {
        #[arg(long)]
        count: u32,
        #[arg(long)]
        name: String,
    }

    fn message(args: &[&str]) -> String {
        let error = Demo::try_parse_from(args).unwrap_err();
        one_line("demo", &error)
    }

    #[test]
    fn usage_errors_are_one_line_naming_the_problem() {
        let missing = message(&["demo", "--count", "3"]);
        assert!(!missing.contains('\n'), "{missing}");
        assert!(missing.contains("--name"), "{missing}");
        let bad = message(&["demo", "--count", "x", "--name", "a"]);
        assert!(!bad.contains('\n') && bad.contains("--count"), "{bad}");
        assert!(!bad.starts_with("error:"), "{bad}");
    }

    #[test]
    fn parse_gives_the_exit_codes_of_the_convention() {
        assert!(parse_from::<Demo, _, _>("demo", ["demo", "--count", "1", "--name", "a"]).is_ok());
        assert_eq!(
            parse_from::<Demo, _, _>("demo", ["demo", "--count", "x"]).unwrap_err(),
            ExitCode::from(BAD_INPUT)
        );
        assert_eq!(
            parse_from::<Demo, _, _>("demo", ["demo", "--version"]).unwrap_err(),
            ExitCode::SUCCESS
        );
    }
}
