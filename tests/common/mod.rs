//! Helpers for the integration tests: they run the real `safepix` binary in
//! a fresh temporary directory, every wait bounded by a watchdog.

#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

pub fn safepix() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_safepix"));
    c.stdin(Stdio::null());
    c
}

/// `safepix train` of LS³ at the smoke sizes on Navigation into `run_dir`:
/// 2 actors, `iterations` of K = 4.
pub fn ls3_smoke(run_dir: &std::path::Path, iterations: usize) -> std::process::Command {
    let mut cmd = safepix();
    cmd.args([
        "train",
        "--algo",
        "ls3",
        "--env",
        "navigation",
        "--preset",
        "smoke",
    ]);
    cmd.args(["--actors", "2", "--episodes-per-iteration", "4"]);
    cmd.arg("--iterations").arg(iterations.to_string());
    cmd.arg("--run-dir").arg(run_dir);
    cmd
}

/// `safepix seeds --run-dir D… --out OUT`, to its end (it runs nothing, so
/// it is quick).
pub fn gather_seeds(dirs: &[&Path], out: &Path) -> std::process::Output {
    gather_seeds_with(dirs, out, &[])
}

/// Asserts a finished command succeeded; its stderr is the message.
pub fn assert_success(out: &std::process::Output) {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// The table a `safepix seeds` printed (its stdout), once it succeeded.
pub fn gathered_table(out: &std::process::Output) -> serde_json::Value {
    assert_success(out);
    serde_json::from_slice(&out.stdout).unwrap()
}

/// `safepix seeds` over `dirs` into `out` with extra flags (`--keep`).
pub fn gather_seeds_with(dirs: &[&Path], out: &Path, flags: &[&str]) -> std::process::Output {
    let mut cmd = safepix();
    cmd.arg("seeds").args(flags);
    for d in dirs {
        cmd.arg("--run-dir").arg(d);
    }
    cmd.arg("--out").arg(out).output().unwrap()
}

/// A fresh directory under the system temp dir, removed on drop.
pub struct TempDir(pub PathBuf);

impl TempDir {
    pub fn new(tag: &str) -> Self {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap()
            .as_nanos();
        let p =
            std::env::temp_dir().join(format!("safepix-test-{tag}-{}-{nanos}", std::process::id()));
        std::fs::create_dir_all(&p).unwrap();
        Self(p)
    }

    pub fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// A child whose stdout and stderr lines are collected by threads.
pub struct Running {
    pub child: Child,
    pub stdout: mpsc::Receiver<String>,
    pub stderr: mpsc::Receiver<String>,
    pub out_lines: Vec<String>,
    pub err_lines: Vec<String>,
    /// Where the next `wait_stderr` starts looking.
    cursor: usize,
}

fn pump(r: impl std::io::Read + Send + 'static) -> mpsc::Receiver<String> {
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(r).lines().map_while(Result::ok) {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    rx
}

impl Running {
    pub fn start(mut cmd: Command) -> Self {
        cmd.stdout(Stdio::piped()).stderr(Stdio::piped());
        let mut child = cmd.spawn().expect("start safepix");
        let stdout = pump(child.stdout.take().unwrap());
        let stderr = pump(child.stderr.take().unwrap());
        Self {
            child,
            stdout,
            stderr,
            out_lines: vec![],
            err_lines: vec![],
            cursor: 0,
        }
    }

    pub fn drain(&mut self) {
        self.out_lines.extend(self.stdout.try_iter());
        for l in self.stderr.try_iter() {
            eprintln!("  | {l}");
            self.err_lines.push(l);
        }
    }

    /// Waits until a stderr line after the previous match satisfies
    /// `pred`, returning it. (Lines that arrived together with the previous
    /// match are searched too: waits for a sequence of lines never miss one.)
    pub fn wait_stderr(&mut self, timeout: Duration, pred: impl Fn(&str) -> bool) -> String {
        let deadline = Instant::now() + timeout;
        let mut seen = self.cursor;
        loop {
            self.drain();
            if let Some(i) = self.err_lines[seen..].iter().position(|l| pred(l)) {
                self.cursor = seen + i + 1;
                return self.err_lines[seen + i].clone();
            }
            seen = self.err_lines.len();
            if Instant::now() > deadline {
                let _ = self.child.kill();
                panic!(
                    "timed out waiting for a stderr line; got:\n{}",
                    self.err_lines.join("\n")
                );
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// Waits for exit within `timeout` (the watchdog kills it otherwise).
    pub fn wait(&mut self, timeout: Duration) -> ExitStatus {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                std::thread::sleep(Duration::from_millis(50));
                self.drain();
                return s;
            }
            self.drain();
            if Instant::now() > deadline {
                let _ = self.child.kill();
                let _ = self.child.wait();
                panic!(
                    "watchdog: process did not exit within {timeout:?}; stderr:\n{}",
                    self.err_lines.join("\n")
                );
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// The last JSON object printed on stdout.
    pub fn json(&self) -> serde_json::Value {
        let line = self
            .out_lines
            .iter()
            .rev()
            .find(|l| l.starts_with('{'))
            .expect("a JSON line on stdout");
        serde_json::from_str(line).unwrap()
    }
}

/// Pids of every `safepix: started … pid N` line.
pub fn started_pids(lines: &[String]) -> Vec<(String, i32)> {
    lines
        .iter()
        .filter_map(|l| {
            let rest = l.strip_prefix("safepix: started ")?;
            let (name, pid) = rest.rsplit_once(" pid ")?;
            Some((name.to_owned(), pid.trim().parse().ok()?))
        })
        .collect()
}

pub fn alive(pid: i32) -> bool {
    // A reaped or never-existing pid: kill(0) fails. Zombies count as dead.
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
    !stat.is_empty() && !stat.contains(") Z ")
}

/// Files a run left in /dev/shm and whether its iceoryx2 root still exists.
pub fn leftovers(run_id: u64) -> (Vec<String>, bool) {
    let prefix = safepix_shm_schemas::topology::shm_prefix(run_id);
    let files = std::fs::read_dir("/dev/shm")
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with(&prefix))
        .collect();
    (
        files,
        Path::new(&safepix_shm_schemas::topology::root_dir(run_id)).exists(),
    )
}

/// Fails when run `run_id` left shared memory or its iceoryx2 root behind.
pub fn assert_no_leftovers(run_id: u64) {
    let (files, root) = leftovers(run_id);
    assert!(
        files.is_empty() && !root,
        "stale shared memory of {run_id:016x}: {files:?}"
    );
}

/// The run id of a run's summary (`learner.run_id`, hex).
pub fn summary_run_id(summary: &serde_json::Value) -> u64 {
    u64::from_str_radix(summary["learner"]["run_id"].as_str().unwrap(), 16).unwrap()
}

/// The id of the first run a process started (its first `safepix: run` line).
pub fn first_run_id(err_lines: &[String]) -> u64 {
    run_id_of(
        err_lines
            .iter()
            .find(|l| l.starts_with("safepix: run "))
            .expect("a run line"),
    )
}

pub fn run_id_of(line: &str) -> u64 {
    // "safepix: run <hex>: collecting …"
    let rest = line.strip_prefix("safepix: run ").expect("run line");
    u64::from_str_radix(&rest[..16], 16).unwrap()
}
