//! Rally's test kit: the one counting allocator. A test binary installs it with
//!
//! ```ignore
//! #[global_allocator]
//! static GLOBAL: rally_test_kit::CountingAllocator = rally_test_kit::CountingAllocator;
//! ```
//!
//! and counts what a piece of work allocates with [`during`] (or [`set_counting`] and
//! [`counts`] around work that spans calls). Counting is per thread and only on threads
//! that asked for it: the test harness's own threads, and other tests running in
//! parallel, allocate at will. It depends on nothing, so any crate can take it as a
//! dev-dependency without a cycle.
//!
//! Also the one way a test runs a program that must succeed: [`output_ok`]; and the one way
//! a test opens a `rally view` page in headless Chromium: [`chromium_selftest`].

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

/// The system allocator, counting the events of the threads that counting is on for.
pub struct CountingAllocator;

thread_local! {
    static COUNTING: Cell<bool> = const { Cell::new(false) };
    static ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
    static FREES: Cell<u64> = const { Cell::new(0) };
}

/// Allocator events of one thread.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Counts {
    /// `alloc` and `realloc` calls.
    pub allocations: u64,
    /// `dealloc` calls.
    pub frees: u64,
}

impl Counts {
    /// Every event: allocations and frees.
    pub fn events(&self) -> u64 {
        self.allocations + self.frees
    }
}

impl std::ops::Sub for Counts {
    type Output = Counts;
    fn sub(self, earlier: Counts) -> Counts {
        Counts {
            allocations: self.allocations - earlier.allocations,
            frees: self.frees - earlier.frees,
        }
    }
}

/// `try_with`: the allocator also runs while this thread's locals are being destroyed.
fn note(counter: &'static std::thread::LocalKey<Cell<u64>>) {
    if COUNTING.try_with(Cell::get).unwrap_or(false) {
        let _ = counter.try_with(|n| n.set(n.get() + 1));
    }
}

// SAFETY: every call goes to the system allocator unchanged; the counting touches only
// thread-local cells, which never allocate.
unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note(&ALLOCATIONS);
        // SAFETY: the caller's contract, passed on.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        note(&FREES);
        // SAFETY: the caller's contract, passed on.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note(&ALLOCATIONS);
        // SAFETY: the caller's contract, passed on.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

/// Turns counting on or off for the calling thread.
pub fn set_counting(on: bool) {
    COUNTING.with(|counting| counting.set(on));
}

/// The calling thread's events so far (while counting was on).
pub fn counts() -> Counts {
    Counts {
        allocations: ALLOCATIONS.with(Cell::get),
        frees: FREES.with(Cell::get),
    }
}

/// Runs `work` with counting on for this thread; returns its result and its events.
pub fn during<T>(work: impl FnOnce() -> T) -> (T, Counts) {
    let before = counts();
    let was = COUNTING.with(Cell::get);
    set_counting(true);
    let result = work();
    set_counting(was);
    (result, counts() - before)
}

/// Runs `command` to its end and returns its output; panics with its stderr unless it
/// exited successfully.
pub fn output_ok(command: &mut std::process::Command) -> std::process::Output {
    let out = command.output().expect("the program starts");
    assert!(
        out.status.success(),
        "{:?} failed ({}): {}",
        command,
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// The Chromium the page tests drive: `RALLY_CHROMIUM`, else `chromium` or
/// `chromium-browser` on the PATH. Panics, saying that Chromium is needed, when none runs:
/// a page test fails without it, it does not skip (`.ci/run` installs Debian's).
pub fn chromium() -> String {
    let candidates = match std::env::var("RALLY_CHROMIUM") {
        Ok(path) => vec![path],
        Err(_) => vec!["chromium".into(), "chromium-browser".into()],
    };
    for candidate in &candidates {
        let runs = std::process::Command::new(candidate)
            .arg("--version")
            .output()
            .is_ok_and(|o| o.status.success());
        if runs {
            return candidate.clone();
        }
    }
    panic!(
        "the page test needs Chromium: none of {candidates:?} runs (apt-get install chromium, as .ci/run does, or set RALLY_CHROMIUM)"
    );
}

/// Opens the `rally view` page `page` at `#selftest` in headless Chromium (its profile in
/// `profile_dir`) and returns the text its self-test hook wrote into `<pre id="selftest">`
/// (JSON: docs/RECORDING.md, "Watch"); panics if the browser failed or the page wrote none.
pub fn chromium_selftest(page: &std::path::Path, profile_dir: &std::path::Path) -> String {
    // Virtual time: the page's load and its hook run before the budget is spent however
    // slowly the machine goes; `timeout` only keeps a hung browser from hanging the test.
    let out = output_ok(
        std::process::Command::new("timeout")
            .arg("300")
            .arg(chromium())
            .args([
                "--headless=new",
                "--no-sandbox",
                "--disable-gpu",
                "--no-first-run",
                "--window-size=1000,700",
                "--virtual-time-budget=10000",
            ])
            .arg(format!("--user-data-dir={}", profile_dir.display()))
            .arg("--dump-dom")
            .arg(format!("file://{}#selftest", page.display())),
    );
    let dom = String::from_utf8_lossy(&out.stdout);
    let opening = "<pre id=\"selftest\">";
    let start = dom
        .find(opening)
        .unwrap_or_else(|| panic!("the page wrote no #selftest result; its DOM: {dom}"))
        + opening.len();
    let length = dom[start..].find("</pre>").expect("the result's end");
    // The DOM dump escapes only &, < and > in text; the JSON has none but in strings.
    dom[start..start + length]
        .replace("&lt;", "<")
        .replace("&gt;", ">")
        .replace("&amp;", "&")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[global_allocator]
    static GLOBAL: CountingAllocator = CountingAllocator;

    #[test]
    fn counts_this_threads_work_and_nothing_outside_it() {
        let (_, work) = during(|| drop(std::hint::black_box(vec![0u8; 16])));
        assert_eq!(
            work,
            Counts {
                allocations: 1,
                frees: 1
            }
        );
        let before = counts();
        drop(std::hint::black_box(vec![0u8; 16]));
        assert_eq!(counts(), before, "counting is off outside `during`");
        let (_, nothing) = during(|| std::hint::black_box(1 + 1));
        assert_eq!(nothing.events(), 0);
    }
}
