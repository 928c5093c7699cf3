//! Starting and supervising the fake simulator/policy processes (`examples/fake_node.rs`).

use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Output, Stdio};
use std::time::{Duration, Instant};

use rally_runtime::report::RunReport;

/// `target/<profile>/examples/fake_node`, next to this test executable's `deps/` directory.
pub fn fake_node() -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    let profile_dir = exe
        .parent()
        .and_then(Path::parent)
        .expect("test executable lives in target/<profile>/deps");
    let path = profile_dir.join("examples/fake_node");
    assert!(
        path.is_file(),
        "{} is missing: build it with `cargo build --release -p rally-runtime --examples` (cargo test does this)",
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
        let dir = std::env::temp_dir().join(format!("rally-rt-{instance}"));
        std::fs::create_dir_all(&dir).expect("scratch dir");
        Self { instance, dir }
    }

    pub fn path(&self, name: &str) -> PathBuf {
        self.dir.join(name)
    }

    /// A fake policy blob with all gains equal to `gain`.
    pub fn blob(&self, name: &str, gain: f64) -> PathBuf {
        let path = self.path(name);
        std::fs::write(&path, fake_blob(gain)).expect("write blob");
        path
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

pub fn fake_blob(gain: f64) -> Vec<u8> {
    let mut blob = b"FAKEPOL1".to_vec();
    for _ in 0..8 {
        blob.extend_from_slice(&gain.to_le_bytes());
    }
    blob
}

/// A child process that is killed if the test ends early.
pub struct Proc {
    pub child: Option<Child>,
    pub name: &'static str,
}

impl Proc {
    pub fn spawn(name: &'static str, args: &[&str]) -> Self {
        let child = Command::new(fake_node())
            .args(args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {name}: {e}"));
        Self {
            child: Some(child),
            name,
        }
    }

    pub fn pid(&self) -> i32 {
        self.child.as_ref().expect("running").id() as i32
    }

    pub fn kill9(&mut self) {
        // SAFETY: signalling our own child.
        unsafe { libc::kill(self.pid(), libc::SIGKILL) };
        let _ = self.child.as_mut().expect("running").wait();
    }

    /// Waits up to `timeout` for the exit and returns status and output.
    pub fn finish(&mut self, timeout: Duration) -> (ExitStatus, String, String) {
        let started = Instant::now();
        let child = self.child.as_mut().expect("running");
        loop {
            if let Some(_status) = child.try_wait().expect("try_wait") {
                break;
            }
            if started.elapsed() > timeout {
                let _ = child.kill();
                let out = self.child.take().unwrap().wait_with_output().unwrap();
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
        } = self.child.take().unwrap().wait_with_output().unwrap();
        (
            status,
            String::from_utf8_lossy(&stdout).into_owned(),
            String::from_utf8_lossy(&stderr).into_owned(),
        )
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

/// Common options: no SCHED_FIFO (tests share two cores with each other), no mlock.
pub const TEST_SCHED: [&str; 2] = ["--no-fifo", "--no-mlock"];

pub fn sim_args<'a>(scratch: &'a Scratch, report: &'a str, extra: &[&'a str]) -> Vec<String> {
    let mut args: Vec<String> = ["sim", "--instance", &scratch.instance, "--report", report]
        .iter()
        .map(|s| s.to_string())
        .collect();
    args.extend(TEST_SCHED.iter().map(|s| s.to_string()));
    args.extend(extra.iter().map(|s| s.to_string()));
    args
}

pub fn policy_args<'a>(scratch: &'a Scratch, blob: &'a str, extra: &[&'a str]) -> Vec<String> {
    let mut args: Vec<String> = ["policy", "--instance", &scratch.instance, "--policy", blob]
        .iter()
        .map(|s| s.to_string())
        .collect();
    args.extend(TEST_SCHED.iter().map(|s| s.to_string()));
    args.extend(extra.iter().map(|s| s.to_string()));
    args
}

pub fn spawn(name: &'static str, args: &[String]) -> Proc {
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    Proc::spawn(name, &refs)
}

pub fn read_report(path: &Path) -> RunReport {
    RunReport::read_json(path).unwrap_or_else(|e| panic!("{e}"))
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
