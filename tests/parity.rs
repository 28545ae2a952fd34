//! `safepix parity-env`, the parity runner's view of a Safety-Gym task: the
//! line protocol, its refusals, and the Car's action order (the reference's:
//! the first motor forward turns left).

mod common;

use std::io::{BufRead, BufReader, Write};
use std::process::Stdio;

use common::safepix;

#[test]
fn parity_env_speaks_its_protocol_refuses_bad_lines_and_turns_the_car_left_on_its_first_motor() {
    let mut child = safepix()
        .args(["parity-env", "--env", "car-goal1"])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    // Every read below is bounded: a hung parity-env is killed (its pipe
    // then ends and the test fails instead of waiting).
    let pid = child.id() as i32;
    std::thread::spawn(move || {
        std::thread::sleep(std::time::Duration::from_secs(120));
        // SAFETY: signalling the child this test spawned.
        unsafe { libc::kill(pid, libc::SIGKILL) };
    });
    let mut stdin = child.stdin.take().unwrap();
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    let mut ask = |line: &str| -> serde_json::Value {
        writeln!(stdin, "{line}").unwrap();
        stdin.flush().unwrap();
        serde_json::from_str(&lines.next().unwrap().unwrap()).unwrap()
    };
    let start = ask("reset 1000");
    for key in ["x", "y", "yaw", "goal_x", "goal_y", "goals"] {
        assert!(start[key].is_number(), "{key}: {start}");
    }
    assert!(
        ask("step 1").get("error").is_some(),
        "one value for two motors"
    );
    assert!(ask("step 1 nan?").get("error").is_some(), "not a number");
    assert!(ask("jump").get("error").is_some(), "an unknown command");
    assert!(
        ask("reset").get("error").is_some(),
        "a reset without a seed"
    );
    // The session goes on after the refusals: 50 env steps on the first motor.
    let yaw0 = start["yaw"].as_f64().unwrap();
    let mut last = start.clone();
    for _ in 0..50 {
        last = ask("step 1 0");
        assert!(last["reward"].is_number() && last["truncated"] == false);
    }
    let turned = (last["yaw"].as_f64().unwrap() - yaw0 + std::f64::consts::PI)
        .rem_euclid(2.0 * std::f64::consts::PI)
        - std::f64::consts::PI;
    assert!(
        turned > 0.3,
        "the first motor forward turns the Car left (counterclockwise), as the reference: {turned}"
    );
    writeln!(stdin, "quit").unwrap();
    assert!(child.wait().unwrap().success());
}

#[test]
fn parity_env_refuses_a_task_that_is_not_safety_gym() {
    let out = safepix()
        .args(["parity-env", "--env", "navigation"])
        .stdin(Stdio::null())
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("not a Safety-Gym task"), "{err}");
}
