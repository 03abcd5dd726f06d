//! Helpers for the cross-process integration tests: the real binaries from
//! `target/release`, `launch/local.sh`, a smoke configuration with a small
//! demonstrations file recorded once per test run, and bounded waits.
//!
//! Every wait here has a deadline; on a deadline the processes a helper
//! started are killed and the test fails with what they printed.

use serde_json::Value;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Output, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

/// The workspace root.
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("tests/ has a parent")
        .to_owned()
}

/// The cargo target directory.
pub fn target_dir() -> PathBuf {
    std::env::var_os("CARGO_TARGET_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| repo_root().join("target"))
}

/// `target/release/<name>`, which `cargo test --release --workspace`
/// builds before any test runs.
pub fn bin(name: &str) -> PathBuf {
    let path = target_dir().join("release").join(name);
    assert!(
        path.is_file(),
        "{} is missing: run `cargo build --release -p actor -p learner -p replay-server -p runtime` \
         (or the whole `cargo test --release --workspace`) first",
        path.display()
    );
    path
}

/// A run id unique to this test process and `name`.
pub fn run_id(name: &str) -> String {
    format!("t{}-{name}", std::process::id())
}

/// The shared fixture: a directory (`target/system-tests/<pid>`) holding a smoke-profile
/// demonstrations file (3 short expert episodes at 32x32) and
/// `smoke.toml` pointing at it.
pub struct Fixture {
    pub dir: PathBuf,
    pub config: PathBuf,
    pub demos: PathBuf,
}

/// The fixture, made on first use (once per test binary).
pub fn fixture() -> &'static Fixture {
    static FIXTURE: OnceLock<Fixture> = OnceLock::new();
    FIXTURE.get_or_init(|| {
        // target/system-tests/<pid>: kept after the run for inspection;
        // the directories of earlier runs (whose process is gone) are
        // removed here.
        let base = target_dir().join("system-tests");
        if let Ok(entries) = std::fs::read_dir(&base) {
            for e in entries.flatten() {
                let stale = e
                    .file_name()
                    .to_str()
                    .and_then(|n| n.parse::<u32>().ok())
                    .is_some_and(|pid| !pid_alive(pid));
                if stale {
                    let _ = std::fs::remove_dir_all(e.path());
                }
            }
        }
        let dir = base.join(std::process::id().to_string());
        std::fs::create_dir_all(&dir).expect("fixture directory");
        let demos = dir.join("smoke-demos.mcap");
        let out = run_bounded(
            Command::new(bin("actor"))
                .args([
                    "record-demos",
                    "--task",
                    "stack",
                    "--split",
                    "train",
                    "--episodes",
                    "3",
                    "--seed",
                    "1000",
                    "--image-size",
                    "32",
                    "--out",
                ])
                .arg(&demos),
            Duration::from_secs(120),
        );
        assert!(out.status.success(), "record-demos failed: {}", text(&out));
        let config = write_config(&dir, "smoke.toml", &[("run.demos", &quote(&demos))]);
        Fixture { dir, config, demos }
    })
}

/// TOML string literal of a path.
pub fn quote(path: &Path) -> String {
    format!("{:?}", path.display().to_string())
}

/// `configs/smoke.toml` with `overrides` (`key`, TOML value) applied,
/// written to `dir/name` (through `learner config-set`, which validates it).
pub fn write_config(dir: &Path, name: &str, overrides: &[(&str, &str)]) -> PathBuf {
    let out = dir.join(name);
    let mut cmd = Command::new(bin("learner"));
    cmd.arg("config-set")
        .arg("--config")
        .arg(repo_root().join("configs/smoke.toml"))
        .arg("--out")
        .arg(&out);
    for (k, v) in overrides {
        cmd.arg(format!("{k}={v}"));
    }
    let o = run_bounded(&mut cmd, Duration::from_secs(30));
    assert!(o.status.success(), "config-set failed: {}", text(&o));
    out
}

/// stdout and stderr of a finished process, for messages.
pub fn text(o: &Output) -> String {
    format!(
        "status {:?}\n--- stdout\n{}\n--- stderr\n{}",
        o.status,
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

/// Runs `cmd` to completion, killing it (and failing) after `limit`.
pub fn run_bounded(cmd: &mut Command, limit: Duration) -> Output {
    let child = cmd
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("cannot start {cmd:?}: {e}"));
    wait_output(child, limit, &format!("{cmd:?}"))
}

/// Waits for `child` up to `limit`; on the deadline kills it and fails.
pub fn wait_output(mut child: Child, limit: Duration, what: &str) -> Output {
    let deadline = Instant::now() + limit;
    loop {
        match child.try_wait() {
            Ok(Some(_)) => return child.wait_with_output().expect("output"),
            Ok(None) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(50)),
            _ => {
                // A launcher leads its own process group: take its children
                // down with it.
                let _ = Command::new("kill")
                    .args(["-KILL", "--", &format!("-{}", child.id())])
                    .stderr(Stdio::null())
                    .status();
                let _ = child.kill();
                let o = child.wait_with_output().expect("output");
                panic!("{what} did not finish within {limit:?}\n{}", text(&o));
            }
        }
    }
}

/// Polls `cond` every 50 ms until it holds or `limit` passes; returns
/// whether it held.
pub fn wait_until(limit: Duration, mut cond: impl FnMut() -> bool) -> bool {
    let deadline = Instant::now() + limit;
    while Instant::now() < deadline {
        if cond() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    cond()
}

/// Waits up to `limit` for `cond` while the launcher `launcher` runs; if it
/// never holds, stops the launcher like Ctrl-C and fails, saying `what`
/// did not happen and what the launcher printed. Gives the launcher back.
pub fn wait_or_stop(
    launcher: Child,
    limit: Duration,
    what: &str,
    cond: impl FnMut() -> bool,
) -> Child {
    if wait_until(limit, cond) {
        return launcher;
    }
    signal(launcher.id(), "TERM");
    let out = wait_output(launcher, Duration::from_secs(60), "launch/local.sh");
    panic!("{what} within {limit:?}: {}", text(&out));
}

/// `lockstep --steps STEPS --seed SEED --config CONFIG`,
/// bounded by two minutes; its one-line JSON report.
pub fn lockstep(config: &Path, steps: u32, seed: u64) -> Value {
    let out = run_bounded(
        Command::new(bin("lockstep"))
            .args(["--steps"])
            .arg(steps.to_string())
            .arg("--seed")
            .arg(seed.to_string())
            .arg("--config")
            .arg(config),
        Duration::from_secs(120),
    );
    assert!(out.status.success(), "{}", text(&out));
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("{e}: {}", text(&out)))
}

/// `launch/local.sh` with the given arguments (always `--no-build`), output
/// piped. Its own process group, so a test can signal it like a terminal.
pub fn spawn_local(args: &[&str]) -> Child {
    let mut cmd = Command::new("bash");
    cmd.arg(repo_root().join("launch/local.sh"))
        .args(args)
        .arg("--no-build")
        .env("LOCAL_GRACE_S", "10")
        .env("RUST_LOG", "info")
        .process_group(0)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    cmd.spawn().expect("start launch/local.sh")
}

/// Runs `launch/local.sh` to completion within `limit`.
pub fn run_local(args: &[&str], limit: Duration) -> Output {
    wait_output(spawn_local(args), limit, "launch/local.sh")
}

/// Reads a JSON file (None while it does not exist or is being replaced).
pub fn read_json(path: &Path) -> Option<Value> {
    let t = std::fs::read_to_string(path).ok()?;
    serde_json::from_str(t.trim()).ok()
}

/// The last line of a command's stdout, parsed as JSON (the summary line
/// the binaries end with); panics with the command's output otherwise.
pub fn last_json_line(o: &Output) -> Value {
    let stdout = String::from_utf8_lossy(&o.stdout);
    let line = stdout
        .lines()
        .last()
        .unwrap_or_else(|| panic!("no JSON line: {}", text(o)));
    serde_json::from_str(line).unwrap_or_else(|e| panic!("{e}: {}", text(o)))
}

/// A u64 field of a JSON object (0 when absent).
pub fn field(v: &Value, key: &str) -> u64 {
    v.get(key).and_then(Value::as_u64).unwrap_or(0)
}

/// Whether a process with this pid exists (and is not a zombie).
pub fn pid_alive(pid: u32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Ok(stat) => !stat
            .rsplit_once(')')
            .is_some_and(|(_, rest)| rest.trim_start().starts_with('Z')),
        Err(_) => false,
    }
}

/// The pids recorded in the stats files of a run directory.
pub fn recorded_pids(run_dir: &Path) -> Vec<u32> {
    let mut pids = Vec::new();
    if let Ok(entries) = std::fs::read_dir(run_dir) {
        for e in entries.flatten() {
            let p = e.path();
            if p.to_string_lossy().ends_with(".stats.json")
                && let Some(v) = read_json(&p)
                && let Some(pid) = v.get("pid").and_then(Value::as_u64)
            {
                pids.push(pid as u32);
            }
        }
    }
    pids
}

/// Fails unless no process of the run is alive and no iceoryx2 node of the
/// run id is registered any more.
pub fn assert_nothing_left(run_dir: &Path, run_id: &str) {
    for pid in recorded_pids(run_dir) {
        assert!(
            wait_until(Duration::from_secs(10), || !pid_alive(pid)),
            "process {pid} of {} is still running",
            run_dir.display()
        );
    }
    let o = run_bounded(
        Command::new(bin("learner")).args(["cleanup", "--check", "--run-id", run_id]),
        Duration::from_secs(30),
    );
    assert!(o.status.success(), "shared memory left: {}", text(&o));
}

/// Sends `signal` (a name such as `KILL`, `TERM`, `INT`) to a process,
/// with the system's `kill` command.
pub fn signal(pid: u32, signal: &str) {
    let o = run_bounded(
        Command::new("kill")
            .arg(format!("-{signal}"))
            .arg(pid.to_string()),
        Duration::from_secs(10),
    );
    assert!(o.status.success(), "kill -{signal} {pid}: {}", text(&o));
}

/// The exit status of a finished run, as text.
pub fn status_text(s: ExitStatus) -> String {
    format!("{s:?}")
}
