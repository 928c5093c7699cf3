//! Helpers for tests that start the real binaries (`sim-process`, `policy-process`, `rally`)
//! from the same target directory as the test executable.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Output, Stdio};
use std::time::{Duration, Instant};

use rally_runtime::ipc::{self, Role};
use rally_runtime::report::RunReport;
use shm_schemas::frames::InstanceName;

/// Generous bound for process start-up and shutdown on a loaded 2-core CI machine.
pub const GENEROUS: Duration = Duration::from_secs(30);

/// Options every test passes to the serve commands: tests run in parallel on two cores, so
/// no SCHED_FIFO (two FIFO busy-pollers on one core would starve each other) and no mlock.
pub const TEST_SCHED: [&str; 2] = ["--no-fifo", "--no-mlock"];

/// `target/<profile>/<name>`: the test executable lives in `target/<profile>/deps/`.
pub fn binary(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    let profile_dir = exe
        .parent()
        .and_then(Path::parent)
        .expect("the test executable lives in target/<profile>/deps");
    let path = profile_dir.join(name);
    assert!(
        path.is_file(),
        "{} is missing: build the workspace first (cargo build --release --workspace)",
        path.display()
    );
    path
}

/// A unique instance name and a scratch directory for one test.
pub struct Scratch {
    pub instance: String,
    pub dir: PathBuf,
}

impl Scratch {
    pub fn new(test: &str) -> Self {
        let instance = format!("{test}-{}", std::process::id());
        let dir = std::env::temp_dir().join(format!("rally-it-{instance}"));
        std::fs::create_dir_all(&dir).expect("scratch dir");
        Self { instance, dir }
    }

    pub fn path(&self, name: &str) -> PathBuf {
        self.dir.join(name)
    }

    pub fn path_str(&self, name: &str) -> String {
        self.path(name)
            .to_str()
            .expect("UTF-8 temp path")
            .to_owned()
    }

    pub fn instance_name(&self) -> InstanceName {
        InstanceName::new(&self.instance).expect("valid instance")
    }

    /// A fresh CNN blob from `policy-process new` (the shipped default may not exist yet).
    pub fn new_blob(&self, name: &str, seed: u64) -> String {
        let path = self.path_str(name);
        let out = Command::new(binary("policy-process"))
            .args([
                "new",
                "--arch",
                "cnn",
                "--seed",
                &seed.to_string(),
                "--output",
                &path,
            ])
            .output()
            .expect("run policy-process new");
        assert!(
            out.status.success(),
            "policy-process new failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        path
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// A child process, killed if the test ends early.
pub struct Proc {
    child: Option<Child>,
    name: String,
}

impl Proc {
    pub fn spawn(binary_name: &str, args: &[&str]) -> Self {
        let child = Command::new(binary(binary_name))
            .args(args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {binary_name}: {e}"));
        Self {
            child: Some(child),
            name: format!("{binary_name} {}", args.join(" ")),
        }
    }

    /// `sim-process serve --instance I --report R <TEST_SCHED> <extra>`.
    pub fn sim(scratch: &Scratch, report: &str, extra: &[&str]) -> Self {
        let mut args = vec!["serve", "--instance", &scratch.instance, "--report", report];
        args.extend(TEST_SCHED);
        args.extend(extra);
        Self::spawn("sim-process", &args)
    }

    /// `policy-process serve --instance I --policy P <TEST_SCHED> <extra>`.
    pub fn policy(scratch: &Scratch, blob: &str, extra: &[&str]) -> Self {
        let mut args = vec!["serve", "--instance", &scratch.instance, "--policy", blob];
        args.extend(TEST_SCHED);
        args.extend(extra);
        Self::spawn("policy-process", &args)
    }

    pub fn pid(&self) -> i32 {
        self.child.as_ref().expect("running").id() as i32
    }

    pub fn is_running(&mut self) -> bool {
        matches!(self.child.as_mut().map(Child::try_wait), Some(Ok(None)))
    }

    pub fn kill9(&mut self) {
        // SAFETY: signalling our own child.
        unsafe { libc::kill(self.pid(), libc::SIGKILL) };
        let _ = self.child.as_mut().expect("running").wait();
    }

    /// Waits up to `timeout` for the exit; returns status, stdout and stderr.
    pub fn finish(&mut self, timeout: Duration) -> (ExitStatus, String, String) {
        let started = Instant::now();
        while self.is_running() {
            if started.elapsed() > timeout {
                let child = self.child.as_mut().expect("running");
                let _ = child.kill();
                let out = self
                    .child
                    .take()
                    .expect("running")
                    .wait_with_output()
                    .unwrap();
                panic!(
                    "{} did not exit within {timeout:?}\nstdout:\n{}\nstderr:\n{}",
                    self.name,
                    String::from_utf8_lossy(&out.stdout),
                    String::from_utf8_lossy(&out.stderr)
                );
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let Output {
            status,
            stdout,
            stderr,
        } = self
            .child
            .take()
            .expect("running")
            .wait_with_output()
            .unwrap();
        (
            status,
            String::from_utf8_lossy(&stdout).into_owned(),
            String::from_utf8_lossy(&stderr).into_owned(),
        )
    }

    /// Like [`Proc::finish`] but requires a successful exit.
    pub fn finish_ok(&mut self) -> (String, String) {
        let (status, out, err) = self.finish(GENEROUS);
        assert!(status.success(), "{} failed ({status}):\n{err}", self.name);
        (out, err)
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Some(child) = self.child.as_mut() {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

pub fn read_report(path: &str) -> RunReport {
    RunReport::read_json(Path::new(path)).unwrap_or_else(|e| panic!("{e}"))
}

/// Polls `condition` every 10 ms for up to `timeout`.
pub fn wait_for(timeout: Duration, mut condition: impl FnMut() -> bool) -> bool {
    let started = Instant::now();
    while started.elapsed() < timeout {
        if condition() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    false
}

/// Subscribes to the instance's observations (as a monitor) and returns a function giving
/// the highest sequence number seen so far.
pub fn observation_monitor(instance: &InstanceName) -> impl FnMut() -> u64 + use<> {
    let node = ipc::create_node(Role::PingPong, instance).expect("monitor node");
    let service = ipc::observation_service(&node, instance).expect("observation service");
    let subscriber = service
        .subscriber_builder()
        .create()
        .expect("monitor subscriber");
    let mut highest = 0;
    move || {
        let _keep_alive = (&node, &service);
        while let Some(sample) = subscriber.receive().expect("receive") {
            highest = highest.max(sample.payload().sequence);
        }
        highest
    }
}
