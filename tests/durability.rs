//! Crash consistency of a run directory (`docs/RELIABILITY.md`, "Crash
//! consistency"): the system calls of real smoke runs of both algorithms,
//! traced with strace, show every file a resume reads synced before it is
//! renamed into place and its directory synced after, and every state file
//! renamed only once the checkpoint files and logs it counts are on disk.
//!
//! Needs `strace` (scripts/test.sh installs it when it can); without it the
//! tests say so and pass, unless `SAFEPIX_STRACE_TEST=required` (CI).

mod common;

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use common::{Running, TempDir, safepix};

const WATCHDOG: Duration = Duration::from_secs(300);

#[derive(Debug, Clone, PartialEq)]
enum Op {
    /// fsync / fdatasync of a file or directory (its path, from `-y`).
    Sync(String),
    Rename {
        from: String,
        to: String,
    },
}

fn strace_available() -> bool {
    let ok = Command::new("strace")
        .args(["-o", "/dev/null", "true"])
        .status()
        .is_ok_and(|s| s.success());
    if !ok {
        let required = std::env::var("SAFEPIX_STRACE_TEST").is_ok_and(|v| v == "required");
        assert!(
            !required,
            "SAFEPIX_STRACE_TEST=required but strace does not run here"
        );
        eprintln!("durability: strace is not available; skipping (install strace to run it)");
    }
    ok
}

/// The quoted strings of an strace argument list, in order.
fn quoted(args: &str) -> Vec<String> {
    let mut out = vec![];
    let mut rest = args;
    while let Some(start) = rest.find('"') {
        let after = &rest[start + 1..];
        let Some(end) = after.find('"') else { break };
        out.push(after[..end].to_owned());
        rest = &after[end + 1..];
    }
    out
}

/// The fsyncs and renames of a trace (`strace -f -y`), in the order the
/// calls started; failed renames are left out.
fn parse(trace: &str) -> Vec<Op> {
    let mut ops = vec![];
    for line in trace.lines() {
        // "PID call(args) = ret" or "PID call(args <unfinished ...>".
        let Some((_, call)) = line.split_once(' ') else {
            continue;
        };
        let call = call.trim_start();
        if call.starts_with("fsync(") || call.starts_with("fdatasync(") {
            if let Some(a) = call.find('<')
                && let Some(b) = call[a + 1..].find('>')
            {
                ops.push(Op::Sync(call[a + 1..a + 1 + b].to_owned()));
            }
        } else if call.starts_with("rename") {
            if call.contains("= -1") {
                continue;
            }
            let q = quoted(call);
            if q.len() >= 2 {
                ops.push(Op::Rename {
                    from: q[0].clone(),
                    to: q[1].clone(),
                });
            }
        }
    }
    ops
}

fn parent(path: &str) -> String {
    Path::new(path)
        .parent()
        .map(|p| p.display().to_string())
        .unwrap_or_default()
}

/// Runs `cmd` under strace into `run_dir`; the trace's operations.
fn traced(run_dir: &Path, cmd: Command) -> Vec<Op> {
    let trace = run_dir.with_extension("strace");
    let mut traced = Command::new("strace");
    traced.args(["-f", "-qq", "-y", "-e", "signal=none"]);
    traced.args(["-e", "trace=fsync,fdatasync,rename,renameat,renameat2"]);
    traced.arg("-o").arg(&trace);
    traced.arg(cmd.get_program()).args(cmd.get_args());
    traced.stdin(std::process::Stdio::null());
    let mut run = Running::start(traced);
    let status = run.wait(WATCHDOG);
    assert!(status.success(), "the traced run failed: {status:?}");
    let text = std::fs::read_to_string(&trace).expect("the strace output");
    let _ = std::fs::remove_file(&trace);
    parse(&text)
}

/// Every rename of a temporary file into the run directory: the file was
/// synced before it and its directory after. Returns the renamed names.
fn assert_renames_durable(ops: &[Op], run_dir: &Path) -> Vec<String> {
    let root = run_dir.display().to_string();
    let mut names = vec![];
    for (i, op) in ops.iter().enumerate() {
        let Op::Rename { from, to } = op else {
            continue;
        };
        if !to.starts_with(&root) || !from.ends_with(".tmp") {
            continue;
        }
        assert!(
            ops[..i].contains(&Op::Sync(from.clone())),
            "{from} was renamed to {to} without being synced first"
        );
        assert!(
            ops[i + 1..].contains(&Op::Sync(parent(to))),
            "the directory of {to} was not synced after the rename"
        );
        names.push(Path::new(to).file_name().unwrap().to_string_lossy().into());
    }
    names
}

/// Every rename of a state file (`state_name`): each rename into the run
/// directory before it had its directory synced before it, and each of
/// `logs` (paths under the run directory) was synced since the previous
/// state file. Returns how many state files were written.
fn assert_states_ordered(ops: &[Op], run_dir: &Path, state_name: &str, logs: &[&str]) -> usize {
    let root = run_dir.display().to_string();
    let mut states = 0;
    let mut since_state = 0;
    for (i, op) in ops.iter().enumerate() {
        let Op::Rename { to, .. } = op else { continue };
        if !to.ends_with(state_name) || !to.starts_with(&root) {
            continue;
        }
        states += 1;
        for (j, earlier) in ops[..i].iter().enumerate() {
            if let Op::Rename { to: t, .. } = earlier
                && t.starts_with(&root)
                && !t.ends_with(state_name)
                && !t.contains(".part-")
            {
                assert!(
                    ops[j + 1..i].contains(&Op::Sync(parent(t))),
                    "{state_name} was renamed into place before the directory entry of {t} was synced"
                );
            }
        }
        for log in logs {
            let path = run_dir.join(log).display().to_string();
            assert!(
                ops[since_state..i].contains(&Op::Sync(path.clone())),
                "{state_name} was written without {path} synced since the previous state"
            );
        }
        since_state = i + 1;
    }
    states
}

#[test]
fn an_ls3_run_syncs_every_checkpoint_before_the_state_that_names_it() {
    if !strace_available() {
        return;
    }
    let tmp = TempDir::new("durable-ls3");
    let run_dir = tmp.path().join("run");
    let mut cmd = safepix();
    cmd.args(["train", "--algo", "ls3", "--env", "navigation"]);
    cmd.args(["--preset", "smoke", "--actors", "1"]);
    cmd.args(["--iterations", "2", "--episodes-per-iteration", "2"]);
    cmd.arg("--run-dir").arg(&run_dir);
    let ops = traced(&run_dir, cmd);
    let names = assert_renames_durable(&ops, &run_dir);
    for expected in [
        "config.toml",
        "ls3.json",
        "policy-v1.bin",
        "policy-v3.bin",
        "ls3-networks-v3.bin",
        "ls3-optim-v3.bin",
        "iteration-0002.mcap",
        "ls3-state.json",
    ] {
        assert!(
            names.iter().any(|n| n == expected),
            "{expected} was not written durably; durable renames: {names:?}"
        );
    }
    let states = assert_states_ordered(&ops, &run_dir, "ls3-state.json", &["metrics.jsonl"]);
    assert_eq!(states, 2, "one state file per online update");
}

#[test]
fn a_safe_slac_run_syncs_its_replay_and_checkpoints_before_each_state() {
    if !strace_available() {
        return;
    }
    let tmp = TempDir::new("durable-slac");
    let run_dir = tmp.path().join("run");
    let mut cmd = safepix();
    cmd.args(["train", "--algo", "safe-slac", "--env", "point-goal1"]);
    cmd.args(["--preset", "smoke"]);
    cmd.arg("--run-dir").arg(&run_dir);
    let ops = traced(&run_dir, cmd);
    let names = assert_renames_durable(&ops, &run_dir);
    for expected in ["config.toml", "slac.json", "slac-state.json"] {
        assert!(
            names.iter().any(|n| n == expected),
            "{expected} was not written durably; durable renames: {names:?}"
        );
    }
    assert!(names.iter().any(|n| n.starts_with("slac-networks-u")));
    assert!(names.iter().any(|n| n.starts_with("slac-optim-u")));
    let states = assert_states_ordered(
        &ops,
        &run_dir,
        "slac-state.json",
        &["replay.log", "metrics.jsonl"],
    );
    assert!(states >= 2, "checkpoints during the run and at its end");
}

#[test]
fn the_trace_parser_reads_strace_lines() {
    let trace = "\
101 fsync(7</tmp/r/checkpoints/a.bin.tmp>) = 0
101 rename(\"/tmp/r/checkpoints/a.bin.tmp\", \"/tmp/r/checkpoints/a.bin\") = 0
102 renameat2(AT_FDCWD, \"/tmp/r/x.tmp\", AT_FDCWD, \"/tmp/r/x\", 0 <unfinished ...>
101 fsync(8</tmp/r/checkpoints> <unfinished ...>
101 <... fsync resumed>) = 0
103 rename(\"/tmp/r/y.tmp\", \"/tmp/r/y\") = -1 ENOENT (No such file or directory)
";
    assert_eq!(
        parse(trace),
        vec![
            Op::Sync("/tmp/r/checkpoints/a.bin.tmp".into()),
            Op::Rename {
                from: "/tmp/r/checkpoints/a.bin.tmp".into(),
                to: "/tmp/r/checkpoints/a.bin".into()
            },
            Op::Rename {
                from: "/tmp/r/x.tmp".into(),
                to: "/tmp/r/x".into()
            },
            Op::Sync("/tmp/r/checkpoints".into()),
        ]
    );
    // A rename without its syncs is caught.
    let ops = vec![Op::Rename {
        from: "/tmp/r/s.json.tmp".into(),
        to: "/tmp/r/s.json".into(),
    }];
    let caught =
        std::panic::catch_unwind(|| assert_renames_durable(&ops, Path::new("/tmp/r"))).is_err();
    assert!(caught, "an unsynced rename must fail the check");
}
