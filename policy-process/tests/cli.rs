//! The `policy-process` binary end to end: new -> inspect -> infer, and the
//! one-line, exit-code-2 failures.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use rally_policy::robot::OBS_LEN;
use rally_policy::{ActionFilter, Policy, PolicyParams, load};

fn binary() -> Command {
    Command::new(env!("CARGO_BIN_EXE_policy-process"))
}

fn run(args: &[&str]) -> Output {
    binary().args(args).output().unwrap()
}

struct Scratch(PathBuf);

impl Scratch {
    fn new(name: &str) -> Self {
        let dir =
            std::env::temp_dir().join(format!("rally-policy-cli-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        Self(dir)
    }

    fn path(&self, file: &str) -> PathBuf {
        self.0.join(file)
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn text(path: &Path) -> &str {
    path.to_str().unwrap()
}

fn stderr(output: &Output) -> String {
    String::from_utf8_lossy(&output.stderr).into_owned()
}

/// `policy-process new --arch ARCH --seed SEED [EXTRA...] --output BLOB`.
fn new_blob(arch: &str, seed: &str, extra: &[&str], blob: &Path) -> Output {
    let mut args = vec!["new", "--arch", arch, "--seed", seed];
    args.extend_from_slice(extra);
    args.extend(["--output", text(blob)]);
    run(&args)
}

/// `policy-process infer --params BLOB --input CSV [EXTRA...]`.
fn infer(blob: &Path, input: &Path, extra: &[&str]) -> Output {
    let mut args = vec!["infer", "--params", text(blob), "--input", text(input)];
    args.extend_from_slice(extra);
    run(&args)
}

/// [`new_blob`] that must succeed, and the blob it wrote.
fn create(arch: &str, seed: &str, extra: &[&str], blob: &Path) -> (Output, PolicyParams) {
    let created = new_blob(arch, seed, extra, blob);
    assert!(created.status.success(), "{}", stderr(&created));
    (created, load(blob).unwrap())
}

/// Exit code 2 and exactly one stderr line containing `needle`.
fn assert_bad_input(output: &Output, needle: &str) {
    let message = stderr(output);
    assert_eq!(output.status.code(), Some(2), "stderr: {message}");
    assert_eq!(message.lines().count(), 1, "stderr: {message}");
    assert!(message.starts_with("policy-process: "), "{message}");
    assert!(
        message.contains(needle),
        "expected `{needle}` in: {message}"
    );
}

fn episode_rows(steps: usize) -> Vec<[f32; OBS_LEN]> {
    (0..steps)
        .map(|t| std::array::from_fn(|i| ((t * 7 + i * 3) as f32 * 0.037).sin() * 1.5))
        .collect()
}

fn write_episode(path: &Path, rows: &[[f32; OBS_LEN]], header: bool) {
    let mut csv = String::new();
    if header {
        csv.push_str("x,y,j1,j2,j3,j4,j5,j6,ball_x,ball_y,ball_z\n");
    }
    for row in rows {
        let fields: Vec<String> = row.iter().map(f32::to_string).collect();
        csv.push_str(&fields.join(", "));
        csv.push('\n');
    }
    std::fs::write(path, csv).unwrap();
}

fn parse_actions(csv: &str) -> Vec<Vec<f32>> {
    let mut lines = csv.lines();
    assert_eq!(lines.next(), Some("a_x,a_y,a_j1,a_j2,a_j3,a_j4,a_j5,a_j6"));
    lines
        .map(|line| line.split(',').map(|v| v.parse().unwrap()).collect())
        .collect()
}

#[test]
fn new_inspect_infer_end_to_end() {
    let scratch = Scratch::new("e2e");
    let blob = scratch.path("policy.safetensors");
    let (created, params) = create("cnn", "42", &[], &blob);
    let hash = params.content_hash().to_string();
    assert!(String::from_utf8_lossy(&created.stdout).contains(&hash));

    let inspected = run(&["inspect", text(&blob)]);
    assert!(inspected.status.success());
    let report = String::from_utf8_lossy(&inspected.stdout);
    assert!(report.contains(&format!("hash: {hash}")), "{report}");
    assert!(
        report.contains("parameters: 976 (network) + 22 (normalizer)"),
        "{report}"
    );
    assert!(
        report.contains("architecture: cnn channels 8,12,8 gating 1,1,0"),
        "{report}"
    );
    assert!(report.contains("conv2.gate.weight [12, 8, 2]"), "{report}");

    let rows = episode_rows(60);
    let input = scratch.path("episode.csv");
    write_episode(&input, &rows, true);
    let output = scratch.path("actions.csv");
    let inferred = infer(&blob, &input, &["--output", text(&output)]);
    assert!(inferred.status.success(), "{}", stderr(&inferred));
    let actions = parse_actions(&std::fs::read_to_string(&output).unwrap());
    assert_eq!(actions.len(), rows.len());
    let mut policy = Policy::new(&params);
    for (row, written) in rows.iter().zip(&actions) {
        assert_eq!(policy.act(row).unwrap().as_slice(), written.as_slice());
    }

    // Same seed, same blob.
    let again = scratch.path("again.safetensors");
    create("cnn", "42", &[], &again);
    assert_eq!(
        std::fs::read(&blob).unwrap(),
        std::fs::read(&again).unwrap()
    );
}

#[test]
fn infer_applies_the_blob_filter_and_the_override() {
    let scratch = Scratch::new("filter");
    let blob = scratch.path("mlp.safetensors");
    let (_, params) = create("mlp", "3", &["--action-filter-hz", "10"], &blob);
    assert_eq!(params.num_params(), 5048);
    assert_eq!(params.action_filter_hz(), Some(10.0));
    let rows = episode_rows(40);
    let input = scratch.path("episode.csv");
    write_episode(&input, &rows, false);

    let expect = |cutoff: f64| {
        let mut policy = Policy::new(&params);
        policy.set_action_filter(Some(ActionFilter::new(cutoff).unwrap()));
        rows.iter()
            .map(|row| policy.act(row).unwrap().to_vec())
            .collect::<Vec<_>>()
    };
    // Without --output the actions go to standard output; the blob's 10 Hz applies.
    let default = infer(&blob, &input, &[]);
    assert!(default.status.success(), "{}", stderr(&default));
    assert_eq!(
        parse_actions(&String::from_utf8_lossy(&default.stdout)),
        expect(10.0)
    );

    let overridden = infer(&blob, &input, &["--action-filter-hz", "2"]);
    assert!(overridden.status.success(), "{}", stderr(&overridden));
    let actions = parse_actions(&String::from_utf8_lossy(&overridden.stdout));
    assert_eq!(actions, expect(2.0));
    assert_ne!(actions, expect(10.0));
}

#[test]
fn new_builds_the_ppo_sizes_and_custom_gating() {
    let scratch = Scratch::new("ppo");
    let blob = scratch.path("ppo.safetensors");
    let (_, params) = create(
        "cnn",
        "1",
        &["--channels", "32,64,32", "--gating", "1,1,1"],
        &blob,
    );
    assert_eq!(params.num_params(), 1472 + 8320 + 8256 + 264);
    assert!(params.tensor("conv3.gate.weight").is_some());
    assert!(params.tensor("head.weight").is_some());
}

#[test]
fn bad_input_is_one_line_and_exit_code_2() {
    let scratch = Scratch::new("bad");
    let blob = scratch.path("policy.safetensors");
    create("cnn", "1", &[], &blob);
    let csv = |name: &str, body: &str| {
        let path = scratch.path(name);
        std::fs::write(&path, body).unwrap();
        path
    };
    let row = "0,0,0,0,0,0,0,0,1,2,3";
    let infer_csv = |input: &Path| infer(&blob, input, &[]);

    assert_bad_input(
        &infer_csv(&csv("short.csv", &format!("{row}\n1,2,3\n"))),
        "line 2 has 3 fields",
    );
    assert_bad_input(
        &infer_csv(&csv(
            "word.csv",
            &format!("{row}\n0,0,0,zero,0,0,0,0,1,2,3\n"),
        )),
        "line 2 field 4: `zero` is not a number",
    );
    assert_bad_input(
        &infer_csv(&csv(
            "nan.csv",
            &format!("h\n{row}\n0,0,0,0,0,0,0,0,NaN,2,3\n"),
        )),
        "line 3 field 9 is not finite",
    );
    assert_bad_input(
        &infer_csv(&csv("empty.csv", "a,b,c\n\n")),
        "no observation rows",
    );
    assert_bad_input(&infer_csv(&scratch.path("missing.csv")), "cannot read");
    assert_bad_input(
        &infer(&blob, &csv("ok.csv", row), &["--action-filter-hz", "75"]),
        "outside (0, 50) Hz",
    );

    let garbage = csv("garbage.safetensors", "not a blob at all, just text");
    assert_bad_input(
        &run(&["inspect", text(&garbage)]),
        "garbage.safetensors: not a safetensors blob",
    );
    assert_bad_input(
        &run(&["inspect", text(&scratch.path("nope"))]),
        "cannot read",
    );

    let bad_new = [
        ("cnn", &["--channels", "8,12"][..], "3 layers"),
        ("mlp", &["--gating", "1,1"], "--gating"),
        ("cnn", &["--gating", "1,2,0"], "not 0 or 1"),
        ("rnn", &[], "rnn"),
        ("cnn", &["--obs-clip", "0"], "clip"),
    ];
    for (arch, extra, needle) in bad_new {
        assert_bad_input(&new_blob(arch, "1", extra, &blob), needle);
    }
    assert_bad_input(
        &run(&["new", "--arch", "cnn", "--output", text(&blob)]),
        "--seed",
    );
    let unwritable = Path::new("/nonexistent-dir/x.safetensors");
    assert_bad_input(&new_blob("cnn", "1", &[], unwritable), "cannot write");
    assert_bad_input(&run(&["frobnicate"]), "frobnicate");
}

/// Runs the binary, killing it (and failing) if it has not exited after 10 s.
fn run_within_10_s(args: &[&str]) -> Output {
    let mut child = binary()
        .args(args)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let started = std::time::Instant::now();
    while child.try_wait().unwrap().is_none() {
        if started.elapsed() > std::time::Duration::from_secs(10) {
            let _ = child.kill();
            let _ = child.wait();
            panic!("policy-process {args:?} blocked for 10 s");
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    child.wait_with_output().unwrap()
}

#[test]
fn what_is_not_a_regular_file_is_refused_without_blocking_or_reading_it() {
    let scratch = Scratch::new("fifo");
    let fifo = scratch.path("blob.fifo");
    let made = Command::new("mkfifo").arg(&fifo).status().unwrap();
    assert!(made.success());
    assert_bad_input(
        &run_within_10_s(&["inspect", text(&fifo)]),
        "not a regular file (a FIFO)",
    );
    assert_bad_input(
        &run_within_10_s(&["infer", "--params", text(&fifo), "--input", "x.csv"]),
        "not a regular file (a FIFO)",
    );
    assert_bad_input(
        &run_within_10_s(&["inspect", "/dev/zero"]),
        "cannot read /dev/zero: not a regular file (a character device)",
    );
    assert_bad_input(
        &run_within_10_s(&["inspect", text(&scratch.0)]),
        "not a regular file (a directory)",
    );
    let serve = run_within_10_s(&["serve", "--instance", "cli-fifo", "--policy", text(&fifo)]);
    assert_bad_input(&serve, "not a regular file (a FIFO)");
    let serve = run_within_10_s(&["serve", "--instance", "cli-fifo", "--policy", "/dev/zero"]);
    assert_bad_input(&serve, "not a regular file (a character device)");
}

#[test]
fn serve_refuses_a_connect_timeout_that_does_not_fit() {
    let scratch = Scratch::new("timeout");
    let blob = scratch.path("p.safetensors");
    create("cnn", "1", &[], &blob);
    for timeout in ["NaN", "1e300", "0"] {
        assert_bad_input(
            &run_within_10_s(&[
                "serve",
                "--instance",
                "cli-timeout",
                "--policy",
                text(&blob),
                "--connect-timeout-s",
                timeout,
            ]),
            "invalid arguments: --connect-timeout-s must be positive and at most 3600 seconds",
        );
    }
    assert_bad_input(
        &run(&[
            "serve",
            "--instance",
            "x",
            "--policy",
            "p",
            "--spin-window-us",
            "2000000",
        ]),
        "--spin-window-us",
    );
}

#[test]
fn combine_writes_a_hierarchical_blob_that_inspect_and_infer_read() {
    let scratch = Scratch::new("combine");
    let (forehand_path, backhand_path, combined) = (
        scratch.path("f.safetensors"),
        scratch.path("b.safetensors"),
        scratch.path("h.safetensors"),
    );
    let (_, forehand) = create("cnn", "1", &[], &forehand_path);
    let (_, backhand) = create("mlp", "2", &[], &backhand_path);
    let output = run(&[
        "combine",
        "--forehand",
        text(&forehand_path),
        "--backhand",
        text(&backhand_path),
        "--threshold-x",
        "0.1",
        "--samples",
        "5",
        "--output",
        text(&combined),
    ]);
    assert!(output.status.success(), "{}", stderr(&output));
    let rally_policy::PolicyBlob::Hierarchical(params) =
        rally_policy::PolicyBlob::load(&combined).unwrap()
    else {
        panic!("combine wrote a single network");
    };
    assert_eq!(
        (params.forehand.clone(), params.backhand.clone()),
        (forehand, backhand)
    );
    assert_eq!((params.rule.threshold_x, params.rule.samples), (0.1, 5));
    let shown = String::from_utf8(run(&["inspect", text(&combined)]).stdout).unwrap();
    assert!(
        shown.contains(&format!("hash: {}", params.content_hash())),
        "{shown}"
    );
    assert!(shown.contains("backhand.fc1.weight"), "{shown}");
    // Infer runs it over an episode like any blob.
    let input = scratch.path("episode.csv");
    write_episode(&input, &episode_rows(12), false);
    let inferred = infer(&combined, &input, &[]);
    assert!(inferred.status.success(), "{}", stderr(&inferred));
    assert_eq!(
        parse_actions(&String::from_utf8(inferred.stdout).unwrap()).len(),
        12
    );
    assert_bad_input(
        &infer(&combined, &input, &["--action-filter-hz", "3"]),
        "applies to single-network blobs",
    );
    // A bad rule or a missing sub-network is one line naming it.
    let bad = |extra: &[&str], needle: &str| {
        let mut args = vec![
            "combine",
            "--forehand",
            text(&forehand_path),
            "--backhand",
            text(&backhand_path),
            "--output",
            text(&combined),
        ];
        args.extend_from_slice(extra);
        assert_bad_input(&run(&args), needle);
    };
    bad(&["--samples", "99"], "samples 99 is not in [2, 32]");
    bad(&["--threshold-x", "2"], "threshold x 2");
    bad(&["--drag-constant", "-1"], "drag constant -1");
    let missing = run(&[
        "combine",
        "--forehand",
        text(&forehand_path),
        "--backhand",
        "/nonexistent/b.safetensors",
        "--output",
        text(&combined),
    ]);
    assert_bad_input(&missing, "/nonexistent/b.safetensors");
}
