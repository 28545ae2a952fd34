//! Actors on another host: two network namespaces joined by a veth pair,
//! the actor host with its own `/dev/shm` and `/tmp` (a mount namespace with
//! private tmpfs), real `safepix` processes on both, the learner host's hub
//! and the actor host's agent talking Zenoh over tcp with the run's key.
//!
//! Needs root and `ip netns` (CI runs as root here); elsewhere each test
//! says why and skips.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_safepix");

/// Simulated hosts: `a` (the learner's), `b` (an actor host) and, with
/// [`Net::with_second_actor_host`], `c`: a veth pair from `a` to each.
struct Net {
    a: String,
    b: String,
    ip_a: String,
    dev_a: String,
    dev_b: String,
    /// The second actor host's namespace and `a`'s address on its link.
    c: Option<(String, String)>,
}

fn ip(args: &[&str]) -> bool {
    Command::new("ip")
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

impl Net {
    /// The namespaces of test `idx`, or `None` (and why) where they cannot be made.
    fn new(idx: u32) -> Option<Net> {
        // SAFETY: geteuid has no preconditions.
        if unsafe { libc::geteuid() } != 0 {
            eprintln!("skipped: network namespaces need root");
            return None;
        }
        let tag = format!("{}x{idx}", std::process::id() % 100_000);
        let (a, b) = (format!("spxa{tag}"), format!("spxb{tag}"));
        let (dev_a, dev_b) = (format!("va{tag}"), format!("vb{tag}"));
        let (ip_a, ip_b) = (format!("10.88.{idx}.1"), format!("10.88.{idx}.2"));
        if !ip(&["netns", "add", &a]) {
            eprintln!("skipped: `ip netns add` is not permitted here");
            return None;
        }
        let net = Net {
            a: a.clone(),
            b: b.clone(),
            ip_a: ip_a.clone(),
            dev_a: dev_a.clone(),
            dev_b: dev_b.clone(),
            c: None,
        };
        let ok = ip(&["netns", "add", &b])
            && ip(&[
                "link", "add", &dev_a, "netns", &a, "type", "veth", "peer", "name", &dev_b,
                "netns", &b,
            ])
            && ip(&[
                "-n",
                &a,
                "addr",
                "add",
                &format!("{ip_a}/24"),
                "dev",
                &dev_a,
            ])
            && ip(&[
                "-n",
                &b,
                "addr",
                "add",
                &format!("{ip_b}/24"),
                "dev",
                &dev_b,
            ])
            && ip(&["-n", &a, "link", "set", &dev_a, "up"])
            && ip(&["-n", &b, "link", "set", &dev_b, "up"])
            && ip(&["-n", &a, "link", "set", "lo", "up"])
            && ip(&["-n", &b, "link", "set", "lo", "up"]);
        if !ok {
            eprintln!("skipped: could not wire two network namespaces with veth");
            return None;
        }
        Some(net)
    }

    /// [`Net::new`] and a second actor host `c` on its own veth link to `a`.
    fn with_second_actor_host(idx: u32) -> Option<Net> {
        let mut net = Net::new(idx)?;
        let tag = format!("{}x{idx}", std::process::id() % 100_000);
        let (c, dev_a2, dev_c) = (
            format!("spxc{tag}"),
            format!("va2{tag}"),
            format!("vc{tag}"),
        );
        let (ip_a2, ip_c) = (format!("10.90.{idx}.1"), format!("10.90.{idx}.2"));
        let ok = ip(&["netns", "add", &c])
            && ip(&[
                "link", "add", &dev_a2, "netns", &net.a, "type", "veth", "peer", "name", &dev_c,
                "netns", &c,
            ])
            && ip(&[
                "-n",
                &net.a,
                "addr",
                "add",
                &format!("{ip_a2}/24"),
                "dev",
                &dev_a2,
            ])
            && ip(&[
                "-n",
                &c,
                "addr",
                "add",
                &format!("{ip_c}/24"),
                "dev",
                &dev_c,
            ])
            && ip(&["-n", &net.a, "link", "set", &dev_a2, "up"])
            && ip(&["-n", &c, "link", "set", &dev_c, "up"])
            && ip(&["-n", &c, "link", "set", "lo", "up"]);
        net.c = Some((c, ip_a2));
        if !ok {
            eprintln!("skipped: could not wire a third network namespace");
            return None;
        }
        Some(net)
    }

    /// A command on the learner host (this host's `/dev/shm` and `/tmp`).
    fn on_a(&self, args: &[&str]) -> Command {
        let mut c = Command::new("ip");
        c.args(["netns", "exec", &self.a, BIN]).args(args);
        c
    }

    /// A command on the actor host: its own mount namespace with private
    /// tmpfs on `/dev/shm` and `/tmp`; after it exits, the host's leftovers
    /// of any run are printed (`leftovers: N`).
    fn on_b(&self, args: &[&str]) -> Command {
        Self::on_actor_host(&self.b, args)
    }

    /// [`Net::on_b`] on the second actor host.
    fn on_c(&self, args: &[&str]) -> Command {
        Self::on_actor_host(&self.c.as_ref().expect("a second actor host").0, args)
    }

    fn on_actor_host(ns: &str, args: &[&str]) -> Command {
        let mut c = Command::new("ip");
        c.args([
            "netns",
            "exec",
            ns,
            "unshare",
            "-m",
            "--propagation",
            "private",
            "sh",
            "-c",
            "mount -t tmpfs -o mode=1777 tmpfs /dev/shm && mount -t tmpfs -o mode=1777 tmpfs /tmp \
             && { \"$0\" \"$@\"; rc=$?; echo \"leftovers: $(ls -A /dev/shm /tmp/safepix-iox2 2>/dev/null | grep -c spx)\" >&2; exit $rc; }",
            BIN,
        ])
        .args(args);
        c
    }
}

impl Drop for Net {
    fn drop(&mut self) {
        ip(&["netns", "del", &self.a]);
        ip(&["netns", "del", &self.b]);
        if let Some((c, _)) = &self.c {
            ip(&["netns", "del", c]);
        }
    }
}

/// A scratch directory outside `/tmp` (the actor host has its own `/tmp`).
fn scratch(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("cluster-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn write_key(dir: &Path) -> PathBuf {
    use std::os::unix::fs::OpenOptionsExt;
    let p = dir.join("cluster.key");
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(0o600)
        .open(&p)
        .unwrap();
    std::io::Write::write_all(
        &mut f,
        b"0123456789abcdef0123456789abcdef0123456789abcdef\n",
    )
    .unwrap();
    p
}

/// A child whose stdout and stderr are read as they come (by a thread
/// each), so a chatty process never blocks on a full pipe while the test
/// waits for it.
struct Proc {
    child: Child,
    out: Arc<Mutex<String>>,
    err: Arc<Mutex<String>>,
}

impl Proc {
    fn wait(&mut self) -> std::io::Result<std::process::ExitStatus> {
        self.child.wait()
    }

    /// What it printed so far: (stdout, stderr).
    fn printed(&self) -> (String, String) {
        let out = self.out.lock().unwrap().clone();
        let err = self.err.lock().unwrap().clone();
        (out, err)
    }
}

/// Reads `pipe` into `into` until EOF (a grandchild holding the pipe open
/// only keeps this thread alive, not the test).
fn keep_reading(mut pipe: impl Read + Send + 'static, into: Arc<Mutex<String>>) {
    std::thread::spawn(move || {
        let mut buf = [0u8; 8192];
        while let Ok(n) = pipe.read(&mut buf) {
            if n == 0 {
                break;
            }
            into.lock()
                .unwrap()
                .push_str(&String::from_utf8_lossy(&buf[..n]));
        }
    });
}

/// Waits for `proc` at most `limit` (past that: SIGTERM, SIGKILL 15 s later,
/// and a panic with what it printed); whether it succeeded, its stdout and
/// stderr.
fn finish(proc: Proc, limit: Duration, what: &str) -> (bool, String, String) {
    finish_beside(proc, limit, what, &[])
}

/// [`finish`], and where `proc` does not finish in time, what the processes
/// `beside` it (still running, e.g. its agents) printed so far goes into the
/// failure too: a hung learner host is read next to its actor hosts.
fn finish_beside(
    mut proc: Proc,
    limit: Duration,
    what: &str,
    beside: &[(&str, &Proc)],
) -> (bool, String, String) {
    let deadline = Instant::now() + limit;
    let status = loop {
        if let Some(s) = proc.child.try_wait().unwrap() {
            break Some(s);
        }
        if Instant::now() >= deadline {
            // SIGTERM first: a supervisor tears its run down (its iceoryx2
            // files in this host's /dev/shm with it) and prints where it
            // stood; SIGKILL only past the grace.
            // SAFETY: kill(2) on our own child's pid, which is not yet reaped.
            unsafe { libc::kill(proc.child.id() as libc::pid_t, libc::SIGTERM) };
            let grace = Instant::now() + Duration::from_secs(15);
            while proc.child.try_wait().unwrap().is_none() && Instant::now() < grace {
                std::thread::sleep(Duration::from_millis(50));
            }
            let _ = proc.child.kill();
            let _ = proc.child.wait();
            break None;
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    // The readers reach EOF just after the exit (or never, where a
    // grandchild keeps the pipe: then what came so far).
    let quiet_until = Instant::now() + Duration::from_secs(2);
    while Arc::strong_count(&proc.out) + Arc::strong_count(&proc.err) > 2
        && Instant::now() < quiet_until
    {
        std::thread::sleep(Duration::from_millis(20));
    }
    let (out, err) = proc.printed();
    if status.is_none() {
        let others: String = beside
            .iter()
            .map(|(name, p)| format!("\n({name}, so far:)\n{}", p.printed().1))
            .collect();
        panic!("{what} did not finish within {limit:?}:\n{err}\n(stdout:)\n{out}{others}");
    }
    (status.unwrap().success(), out, err)
}

fn spawn(mut c: Command, env: &[(&str, String)]) -> Proc {
    for (k, v) in env {
        c.env(k, v);
    }
    let mut child = c
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let out = Arc::new(Mutex::new(String::new()));
    let err = Arc::new(Mutex::new(String::new()));
    keep_reading(child.stdout.take().unwrap(), out.clone());
    keep_reading(child.stderr.take().unwrap(), err.clone());
    Proc { child, out, err }
}

fn hub_env(
    net: &Net,
    port: u16,
    key: &Path,
    hosts: usize,
    per_host: usize,
) -> Vec<(&'static str, String)> {
    vec![
        ("SAFEPIX_CLUSTER_LISTEN", format!("tcp/{}:{port}", net.ip_a)),
        ("SAFEPIX_CLUSTER_KEY", key.display().to_string()),
        ("SAFEPIX_CLUSTER_HOSTS", hosts.to_string()),
        ("SAFEPIX_CLUSTER_ACTORS_PER_HOST", per_host.to_string()),
    ]
}

/// `safepix collect` of random PointGoal1 episodes on the learner host: one
/// local actor, the hub serving one remote host of `per_host` actors.
fn collect_on_a(
    net: &Net,
    port: u16,
    key: &Path,
    per_host: usize,
    episodes: u32,
    max_steps_per_sec: Option<u32>,
    out: &Path,
) -> Proc {
    let episodes = episodes.to_string();
    let mut args = vec![
        "collect",
        "--env",
        "point-goal1",
        "--policy",
        "random",
        "--episodes",
        &episodes,
        "--actors",
        "1",
        "--out",
        out.to_str().unwrap(),
    ];
    let rate = max_steps_per_sec.map(|r| r.to_string());
    if let Some(r) = &rate {
        args.extend(["--max-steps-per-sec", r]);
    }
    spawn(net.on_a(&args), &hub_env(net, port, key, 1, per_host))
}

/// Two random PointGoal1 episodes on the learner host with its one local
/// actor, for a remote host that will not join: the run starts after 5 s,
/// not a minute.
fn collect_waiting_briefly(net: &Net, port: u16, key: &Path, out: &Path) -> Proc {
    let mut env = hub_env(net, port, key, 1, 1);
    env.push(("SAFEPIX_CLUSTER_WAIT", "5".into()));
    spawn(
        net.on_a(&[
            "collect",
            "--env",
            "point-goal1",
            "--policy",
            "random",
            "--episodes",
            "2",
            "--actors",
            "1",
            "--out",
            out.to_str().unwrap(),
        ]),
        &env,
    )
}

/// `safepix agent` as actor host 0, connecting to the learner host's hub.
fn agent_on_b(net: &Net, port: u16, key: &Path, wait_for_hub: u32) -> Command {
    net.on_b(&[
        "agent",
        "--connect",
        &format!("tcp/{}:{port}", net.ip_a),
        "--host-index",
        "0",
        "--key-file",
        key.to_str().unwrap(),
        "--wait-for-hub",
        &wait_for_hub.to_string(),
    ])
}

fn last_json(out: &str) -> serde_json::Value {
    let line = out
        .lines()
        .rev()
        .find(|l| l.starts_with('{'))
        .unwrap_or_else(|| panic!("no JSON line in {out}"));
    serde_json::from_str(line).unwrap()
}

fn leftovers_of(stderr: &str) -> u64 {
    stderr
        .lines()
        .rev()
        .find_map(|l| l.strip_prefix("leftovers: "))
        .and_then(|n| n.trim().parse().ok())
        .unwrap_or_else(|| panic!("no leftovers line in {stderr}"))
}

#[test]
fn a_collection_with_every_actor_on_another_host_balances_to_the_frame() {
    let Some(net) = Net::new(1) else { return };
    let dir = scratch("collect");
    let key = write_key(&dir);
    let out = dir.join("pg1.mcap");
    let port = 17_447;
    let learner = spawn(
        net.on_a(&[
            "collect",
            "--env",
            "point-goal1",
            "--policy",
            "random",
            "--episodes",
            "3",
            "--actors",
            "1",
            "--out",
            out.to_str().unwrap(),
        ]),
        &hub_env(&net, port, &key, 1, 2),
    );
    let agent = spawn(agent_on_b(&net, port, &key, 60), &[]);
    let (ok, stdout, stderr) = finish(learner, Duration::from_secs(300), "the learner host");
    assert!(ok, "{stderr}");
    let (agent_ok, agent_out, agent_err) = finish(agent, Duration::from_secs(60), "the agent");
    assert!(agent_ok, "{agent_err}");
    let summary = last_json(&stdout);
    let frames = &summary["frames"];
    assert_eq!(summary["episodes"], 3, "{summary}");
    assert_eq!(frames["balanced"], true, "{frames}\n{stderr}\n{agent_err}");
    let remote = &frames["remote"];
    assert_eq!(remote["hosts_joined"], 1, "{remote}");
    assert_eq!(remote["hosts_done"], 1, "{remote}");
    assert_eq!(remote["lost_on_link"], 0, "{remote}");
    assert_eq!(remote["duplicates"], 0, "{remote}");
    assert!(remote["republished"].as_u64().unwrap() > 0, "{remote}");
    // Both remote actors reported, and their frames are in the account.
    assert_eq!(remote["hosts"]["actor_reports"], 2, "{remote}");
    assert_eq!(
        remote["hosts"]["forwarded"], remote["republished"],
        "{remote}"
    );
    let agent_report = last_json(&agent_out);
    assert_eq!(agent_report["runs"], 1, "{agent_report}");
    assert_eq!(leftovers_of(&agent_err), 0, "{agent_err}");
    assert!(out.exists());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_host_claiming_the_learner_hosts_actor_is_refused_and_counted() {
    let Some(net) = Net::new(1) else { return };
    let dir = scratch("impersonate");
    let key = write_key(&dir);
    let out = dir.join("pg1.mcap");
    let port = 17_470;
    // Actor 0 is the learner host's; host 0's one actor is actor 1, but
    // its agent (SAFEPIX_TEST_CLAIM_ACTOR) sends every transition as actor 0's.
    let learner = collect_on_a(&net, port, &key, 1, 2, None, &out);
    let agent = spawn(
        agent_on_b(&net, port, &key, 60),
        &[("SAFEPIX_TEST_CLAIM_ACTOR", "0".into())],
    );
    let (_, stdout, stderr) = finish(learner, Duration::from_secs(300), "the learner host");
    let _ = finish(agent, Duration::from_secs(60), "the agent");
    let summary = last_json(&stdout);
    let remote = &summary["frames"]["remote"];
    assert!(
        remote["impersonations"].as_u64().unwrap() > 0,
        "{remote}\n{stderr}"
    );
    assert_eq!(
        remote["republished"], 0,
        "nothing of host 0 reached the learner: {remote}"
    );
    assert!(
        stderr.contains("host 0 spoke for actor 0; its actors are 1..2"),
        "{stderr}"
    );
    // The collection is the local actor's, whole.
    assert_eq!(summary["episodes"], 2, "{summary}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn an_agent_with_the_wrong_key_is_refused() {
    let Some(net) = Net::new(2) else { return };
    let dir = scratch("wrong-key");
    let key = write_key(&dir);
    let wrong = dir.join("wrong.key");
    {
        use std::os::unix::fs::OpenOptionsExt;
        let mut f = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .mode(0o600)
            .open(&wrong)
            .unwrap();
        std::io::Write::write_all(&mut f, b"ffffffffffffffffffffffffffffffffffffffff\n").unwrap();
    }
    let port = 17_448;
    let out = dir.join("pg1.mcap");
    let learner = collect_waiting_briefly(&net, port, &key, &out);
    let agent = spawn(agent_on_b(&net, port, &wrong, 8), &[]);
    let (agent_ok, _, agent_err) = finish(agent, Duration::from_secs(60), "the agent");
    assert!(
        !agent_ok,
        "an agent with the wrong key joined:\n{agent_err}"
    );
    assert!(
        agent_err.contains("hold the run's key"),
        "the refusal does not say why:\n{agent_err}"
    );
    // The learner host's own actor finishes the run; no remote frame came.
    let (ok, stdout, stderr) = finish(learner, Duration::from_secs(300), "the learner host");
    assert!(ok, "{stderr}");
    // The learner host says the host it waited for never came.
    assert!(
        stderr.contains("goes on with 0 of 1 remote host(s)"),
        "{stderr}"
    );
    let summary = last_json(&stdout);
    assert_eq!(summary["frames"]["remote"]["hosts_joined"], 0, "{summary}");
    assert_eq!(summary["frames"]["remote"]["republished"], 0, "{summary}");
    let _ = std::fs::remove_dir_all(&dir);
    let _ = net.dev_b;
}

/// `SAFEPIX_REMOTE_EXEC` for `launch.sh --hosts`: HOST is a network
/// namespace, and each host gets its own `/dev/shm` and `/tmp`. As ssh
/// does, it joins its arguments into one string with spaces and has a
/// shell run it (`sh -c "$*"`), so a launcher that passes words apart
/// instead of one quoted command fails here as over real ssh.
fn netns_exec(dir: &Path) -> PathBuf {
    use std::os::unix::fs::PermissionsExt;
    let p = dir.join("netns-exec");
    std::fs::write(
        &p,
        "#!/bin/sh\nhost=$1; shift\nexec ip netns exec \"$host\" unshare -m --propagation private sh -c \
         'mount -t tmpfs -o mode=1777 tmpfs /dev/shm && mount -t tmpfs -o mode=1777 tmpfs /tmp && exec sh -c \"$1\"' sh \"$*\"\n",
    )
    .unwrap();
    std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o755)).unwrap();
    p
}

#[test]
fn safe_slac_trains_with_actors_on_two_hosts() {
    let Some(net) = Net::new(3) else { return };
    let dir = scratch("slac");
    let key = write_key(&dir);
    let port = 17_449;
    let run_dir = dir.join("run");
    let learner = spawn(
        net.on_a(&[
            "train",
            "--algo",
            "safe-slac",
            "--env",
            "point-goal1",
            "--preset",
            "smoke",
            "--actors",
            "1",
            "--seed",
            "3",
            "--run-dir",
            run_dir.to_str().unwrap(),
        ]),
        &hub_env(&net, port, &key, 1, 1),
    );
    let agent = spawn(agent_on_b(&net, port, &key, 60), &[]);
    let (ok, stdout, stderr) = finish_beside(
        learner,
        Duration::from_secs(400),
        "the learner host",
        &[("the agent", &agent)],
    );
    assert!(ok, "{stderr}");
    let (agent_ok, _, agent_err) = finish(agent, Duration::from_secs(60), "the agent");
    assert!(agent_ok, "{agent_err}");
    let summary = last_json(&stdout);
    let frames = &summary["frames"];
    assert_eq!(frames["balanced"], true, "{frames}\n{agent_err}");
    assert_eq!(frames["actor_reports"], 2, "{frames}");
    let remote = &frames["remote"];
    assert_eq!(remote["hosts_joined"], 1, "{remote}");
    assert_eq!(remote["lost_on_link"], 0, "{remote}");
    assert!(remote["weights_sent"].as_u64().unwrap() > 1, "{remote}");
    assert!(remote["republished"].as_u64().unwrap() > 500, "{remote}");
    let env_steps = summary["env_steps"].as_u64().unwrap();
    assert!((3_000..3_100).contains(&env_steps), "{env_steps}");
    assert_eq!(summary["learner"]["rejected"]["total"], 0, "{summary}");
    assert_eq!(leftovers_of(&agent_err), 0, "{agent_err}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn ls3_trains_on_a_cluster_started_by_launch_sh_with_a_hosts_file() {
    let Some(net) = Net::new(4) else { return };
    let dir = scratch("ls3");
    let hosts = dir.join("hosts");
    std::fs::write(
        &hosts,
        format!(
            "# learner host, then one actor host with two actors\nlearner {} {}:17450\nactors {} 2\n",
            net.a, net.ip_a, net.b
        ),
    )
    .unwrap();
    let run_dir = dir.join("run");
    let mut cmd = Command::new("bash");
    cmd.arg(concat!(env!("CARGO_MANIFEST_DIR"), "/scripts/launch.sh"))
        .args(["--bin", BIN, "--hosts"])
        .arg(&hosts)
        .args([
            "--",
            "train",
            "--preset",
            "smoke",
            "--actors",
            "1",
            "--run-dir",
        ])
        .arg(&run_dir)
        .env("SAFEPIX_REMOTE_EXEC", netns_exec(&dir))
        .env("HOME", &dir);
    let (ok, stdout, stderr) = finish(
        spawn(cmd, &[]),
        Duration::from_secs(600),
        "launch.sh --hosts",
    );
    assert!(ok, "{stderr}");
    // The learner's summary (the agent's report is on the same stdout).
    let summary: serde_json::Value = stdout
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .find(|v| v.get("algo").is_some())
        .unwrap_or_else(|| panic!("no summary in {stdout}\n{stderr}"));
    // Every dataset was collected and every online episode planned on the
    // actor host.
    let frames = &summary["frames"];
    assert_eq!(frames["balanced"], true, "{frames}\n{stderr}");
    assert_eq!(frames["remote"]["hosts_joined"], 1, "{frames}\n{stderr}");
    assert_eq!(frames["remote"]["lost_on_link"], 0, "{frames}");
    assert!(
        stderr
            .matches("safepix agent: host 0 done with run")
            .count()
            >= 2,
        "the agent served the collections and the online run:\n{stderr}"
    );
    // The key launch.sh wrote is private.
    use std::os::unix::fs::PermissionsExt;
    for e in std::fs::read_dir(dir.join(".safepix")).unwrap().flatten() {
        assert_eq!(e.metadata().unwrap().permissions().mode() & 0o077, 0);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_killed_actor_host_loses_only_its_unfinished_episodes_and_rejoins() {
    let Some(net) = Net::new(5) else { return };
    let dir = scratch("kill-host");
    let key = write_key(&dir);
    let port = 17_451;
    let out = dir.join("pg1.mcap");
    let learner = collect_on_a(&net, port, &key, 2, 40, Some(500), &out);
    let agent_cmd = || agent_on_b(&net, port, &key, 60);
    let mut first = spawn(agent_cmd(), &[]);
    // Let the remote actors get into their episodes, then kill the whole
    // host's agent (its actors follow it: parent-death signal).
    std::thread::sleep(Duration::from_secs(6));
    // The agent is the `ip netns exec` chain's last exec: find its pid.
    let pids = String::from_utf8(
        Command::new("pgrep")
            .args(["-f", &format!("agent --connect tcp/{}:{port}", net.ip_a)])
            .output()
            .unwrap()
            .stdout,
    )
    .unwrap();
    for pid in pids.split_whitespace() {
        let comm = std::fs::read_to_string(format!("/proc/{pid}/comm")).unwrap_or_default();
        if comm.trim() == "safepix" {
            // SAFETY: a pid of a process this test started.
            unsafe { libc::kill(pid.parse().unwrap(), libc::SIGKILL) };
        }
    }
    let _ = first.wait();
    std::thread::sleep(Duration::from_secs(1));
    let second = spawn(agent_cmd(), &[]);
    let (ok, stdout, stderr) = finish(learner, Duration::from_secs(400), "the learner host");
    assert!(ok, "{stderr}");
    let (agent_ok, _, agent_err) = finish(second, Duration::from_secs(60), "the second agent");
    assert!(agent_ok, "{agent_err}");
    let summary = last_json(&stdout);
    assert_eq!(summary["episodes"], 40, "{summary}");
    let remote = &summary["frames"]["remote"];
    assert_eq!(remote["hosts_joined"], 2, "{remote}");
    assert_eq!(remote["hosts_lost"], 1, "{remote}");
    assert_eq!(remote["lost_on_link"], 0, "{remote}");
    assert_eq!(remote["duplicates"], 0, "{remote}");
    // The dead remote incarnations' proxies were killed, and their
    // unfinished episodes dropped: as a dead node the learner reaped, or,
    // when a new node's creation reclaimed the dead one first (iceoryx2
    // cleans dead nodes up on node creation), as superseded by the rejoined
    // host's actors (incarnation 1000).
    assert!(
        remote["remote_actor_deaths"].as_u64().unwrap() >= 2,
        "{remote}"
    );
    assert!(
        summary["learner"]["dropped_episodes"].as_u64().unwrap() >= 1,
        "{}\n{stderr}",
        summary["learner"]
    );
    assert!(
        agent_err.contains("incarnation 1000"),
        "the rejoined host's actors take new incarnations:\n{agent_err}"
    );
    assert_eq!(leftovers_of(&agent_err), 0, "{agent_err}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_link_cut_for_ten_seconds_loses_and_repeats_nothing() {
    let Some(net) = Net::new(6) else { return };
    let dir = scratch("cut");
    let key = write_key(&dir);
    let port = 17_452;
    let out = dir.join("pg1.mcap");
    let learner = collect_on_a(&net, port, &key, 1, 40, Some(500), &out);
    let agent = spawn(agent_on_b(&net, port, &key, 60), &[]);
    std::thread::sleep(Duration::from_secs(5));
    assert!(ip(&["-n", &net.b, "link", "set", &net.dev_b, "down"]));
    std::thread::sleep(Duration::from_secs(10));
    assert!(ip(&["-n", &net.b, "link", "set", &net.dev_b, "up"]));
    let (ok, stdout, stderr) = finish(learner, Duration::from_secs(400), "the learner host");
    assert!(ok, "{stderr}");
    let (agent_ok, _, agent_err) = finish(agent, Duration::from_secs(60), "the agent");
    assert!(agent_ok, "{agent_err}");
    let summary = last_json(&stdout);
    let frames = &summary["frames"];
    let remote = &frames["remote"];
    assert!(
        summary["wall_clock_s"].as_f64().unwrap() > 16.0,
        "the run ended before the cut was over: {summary}"
    );
    assert_eq!(
        remote["hosts_joined"], 1,
        "the session survived the cut: {remote}"
    );
    assert_eq!(remote["hosts_lost"], 0, "{remote}");
    assert_eq!(remote["lost_on_link"], 0, "{remote}");
    assert_eq!(remote["duplicates"], 0, "{remote}");
    // Sends the remote actors gave up on while the agent was blocked are
    // counted at the actor; everything else reached the learner.
    assert_eq!(frames["balanced"], true, "{frames}\n{agent_err}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_killed_learner_host_takes_the_actor_host_down_cleanly() {
    let Some(net) = Net::new(7) else { return };
    let dir = scratch("kill-learner");
    let key = write_key(&dir);
    let port = 17_453;
    let out = dir.join("pg1.mcap");
    let mut learner = spawn(
        net.on_a(&[
            "collect",
            "--env",
            "point-goal1",
            "--policy",
            "random",
            "--episodes",
            "1000",
            "--actors",
            "1",
            "--out",
            out.to_str().unwrap(),
        ]),
        &hub_env(&net, port, &key, 1, 2),
    );
    let agent = spawn(agent_on_b(&net, port, &key, 60), &[]);
    std::thread::sleep(Duration::from_secs(6));
    let pids = String::from_utf8(
        Command::new("pgrep")
            .args([
                "-f",
                "collect --env point-goal1 --policy random --episodes 1000",
            ])
            .output()
            .unwrap()
            .stdout,
    )
    .unwrap();
    for pid in pids.split_whitespace() {
        let comm = std::fs::read_to_string(format!("/proc/{pid}/comm")).unwrap_or_default();
        if comm.trim() == "safepix" {
            // SAFETY: a pid of a process this test started.
            unsafe { libc::kill(pid.parse().unwrap(), libc::SIGKILL) };
        }
    }
    let _ = learner.wait();
    let (agent_ok, _, agent_err) = finish(agent, Duration::from_secs(60), "the agent");
    assert!(agent_ok, "{agent_err}");
    assert!(agent_err.contains("has gone"), "{agent_err}");
    assert_eq!(leftovers_of(&agent_err), 0, "{agent_err}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn two_actor_hosts_feed_one_learner_and_balance_to_the_frame() {
    let Some(net) = Net::with_second_actor_host(8) else {
        return;
    };
    let dir = scratch("two-hosts");
    let key = write_key(&dir);
    let port = 17_454;
    let out = dir.join("pg1.mcap");
    let ip_a2 = net.c.as_ref().unwrap().1.clone();
    let mut env = hub_env(&net, port, &key, 2, 1);
    // The hub listens on both links; each host connects to its own.
    env[0].1 = format!("tcp/{}:{port},tcp/{ip_a2}:{port}", net.ip_a);
    let learner = spawn(
        net.on_a(&[
            "collect",
            "--env",
            "point-goal1",
            "--policy",
            "random",
            "--episodes",
            "6",
            "--actors",
            "1",
            "--out",
            out.to_str().unwrap(),
        ]),
        &env,
    );
    let host0 = spawn(agent_on_b(&net, port, &key, 60), &[]);
    let host1 = spawn(
        net.on_c(&[
            "agent",
            "--connect",
            &format!("tcp/{ip_a2}:{port}"),
            "--host-index",
            "1",
            "--key-file",
            key.to_str().unwrap(),
        ]),
        &[],
    );
    let (ok, stdout, stderr) = finish(learner, Duration::from_secs(300), "the learner host");
    assert!(ok, "{stderr}");
    for (h, agent) in [(0, host0), (1, host1)] {
        let (agent_ok, _, agent_err) = finish(agent, Duration::from_secs(60), "an agent");
        assert!(agent_ok, "host {h}: {agent_err}");
        assert_eq!(leftovers_of(&agent_err), 0, "host {h}: {agent_err}");
        assert!(
            agent_err.contains(&format!("with actors {}..{}", 1 + h, 2 + h)),
            "host {h} runs its own slot: {agent_err}"
        );
    }
    let summary = last_json(&stdout);
    let frames = &summary["frames"];
    assert_eq!(frames["balanced"], true, "{frames}\n{stderr}");
    assert_eq!(frames["actor_reports"], 3, "{frames}");
    assert_eq!(frames["remote"]["hosts_joined"], 2, "{frames}");
    assert_eq!(frames["remote"]["hosts_done"], 2, "{frames}");
    assert_eq!(frames["remote"]["lost_on_link"], 0, "{frames}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_deterministic_run_refuses_actors_on_other_hosts() {
    // No namespaces needed: the refusal comes before anything starts.
    let dir = scratch("deterministic");
    for algo in ["ls3", "safe-slac"] {
        let mut cmd = Command::new(BIN);
        cmd.args([
            "train",
            "--algo",
            algo,
            "--preset",
            "smoke",
            "--deterministic",
        ]);
        if algo == "safe-slac" {
            cmd.args(["--env", "point-goal1"]);
        }
        cmd.arg("--run-dir")
            .arg(dir.join(algo))
            .env("SAFEPIX_CLUSTER_LISTEN", "tcp/127.0.0.1:17999");
        let (ok, _, stderr) = finish(spawn(cmd, &[]), Duration::from_secs(60), "train");
        assert!(!ok, "{algo}: a deterministic run took a cluster");
        assert!(
            stderr.contains("cannot take actors on other hosts"),
            "{algo}: {stderr}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bench_pipeline_measures_through_the_bridge() {
    let Some(net) = Net::new(9) else { return };
    let dir = scratch("bench");
    let key = write_key(&dir);
    let port = 17_455;
    let bench = spawn(
        net.on_a(&[
            "bench",
            "pipeline",
            "--remote",
            "--actors",
            "0",
            "--env",
            "point-goal1",
            "--seconds",
            "2",
            "--json",
        ]),
        &hub_env(&net, port, &key, 1, 2),
    );
    let agent = spawn(agent_on_b(&net, port, &key, 60), &[]);
    let (ok, stdout, stderr) = finish(bench, Duration::from_secs(200), "the bench");
    assert!(ok, "{stderr}");
    let (agent_ok, _, agent_err) = finish(agent, Duration::from_secs(60), "the agent");
    assert!(agent_ok, "{agent_err}");
    let out = last_json(&stdout);
    assert_eq!(out["env"], "point-goal1", "{out}");
    assert_eq!(out["remote_hosts_joined"], 1, "{out}");
    assert_eq!(out["lost_on_link"], 0, "{out}");
    assert_eq!(out["rejected"], 0, "{out}");
    assert!(out["frames_per_sec"].as_f64().unwrap() > 100.0, "{out}");
    assert_eq!(leftovers_of(&agent_err), 0, "{agent_err}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn an_actor_host_of_another_schema_version_is_refused_on_both_sides() {
    let Some(net) = Net::new(10) else { return };
    let dir = scratch("schema");
    let key = write_key(&dir);
    let port = 17_456;
    let out = dir.join("pg1.mcap");
    let learner = collect_waiting_briefly(&net, port, &key, &out);
    // An agent that speaks schema version 2 on the link.
    let mut agent_cmd = agent_on_b(&net, port, &key, 60);
    agent_cmd.env("SAFEPIX_TEST_WIRE_SCHEMA", "2");
    let agent = spawn(agent_cmd, &[]);
    let (ok, stdout, stderr) = finish(learner, Duration::from_secs(300), "the learner host");
    assert!(ok, "{stderr}");
    let (agent_ok, agent_out, agent_err) = finish(agent, Duration::from_secs(60), "the agent");
    assert!(agent_ok, "{agent_err}");
    // Both sides name both versions.
    assert!(
        agent_err.contains("refused")
            && agent_err.contains("schema version 1")
            && agent_err.contains("schema version 2"),
        "{agent_err}"
    );
    assert!(
        stderr.contains("refused host 0") && stderr.contains("schema version 2"),
        "{stderr}"
    );
    assert_eq!(last_json(&agent_out)["runs_refused"], 1);
    let summary = last_json(&stdout);
    assert_eq!(summary["frames"]["remote"]["hosts_joined"], 0, "{summary}");
    assert_eq!(summary["episodes"], 2, "{summary}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_bandwidth_capped_link_delivers_every_frame() {
    let Some(net) = Net::new(11) else { return };
    // 100 Mbit/s both ways (tbf: this kernel may lack netem), well under
    // what two actors render, so the agent's publish blocks on the link.
    let tbf = |ns: &str, dev: &str| {
        ip(&["-n", ns, "link", "show", dev])
            && Command::new("ip")
                .args([
                    "netns", "exec", ns, "tc", "qdisc", "replace", "dev", dev, "root", "tbf",
                ])
                .args(["rate", "100mbit", "burst", "256kb", "latency", "50ms"])
                .status()
                .is_ok_and(|s| s.success())
    };
    if !(tbf(&net.a, &net.dev_a) && tbf(&net.b, &net.dev_b)) {
        eprintln!("skipped: tc cannot shape the veth here");
        return;
    }
    let dir = scratch("capped");
    let key = write_key(&dir);
    let port = 17_457;
    let out = dir.join("pg1.mcap");
    let learner = collect_on_a(&net, port, &key, 2, 8, None, &out);
    let agent = spawn(agent_on_b(&net, port, &key, 60), &[]);
    let (ok, stdout, stderr) = finish(learner, Duration::from_secs(300), "the learner host");
    assert!(ok, "{stderr}");
    let (agent_ok, _, agent_err) = finish(agent, Duration::from_secs(90), "the agent");
    assert!(agent_ok, "{agent_err}");
    let summary = last_json(&stdout);
    let frames = &summary["frames"];
    let remote = &frames["remote"];
    assert_eq!(summary["episodes"], 8, "{summary}");
    assert_eq!(remote["hosts_joined"], 1, "{remote}");
    assert_eq!(remote["hosts_done"], 1, "{remote}");
    assert_eq!(remote["lost_on_link"], 0, "{remote}");
    assert_eq!(remote["duplicates"], 0, "{remote}");
    assert!(remote["republished"].as_u64().unwrap() > 0, "{remote}");
    assert_eq!(frames["balanced"], true, "{frames}\n{agent_err}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A tcp proxy that holds every chunk `delay_s` before passing it on, both
/// ways: added latency on the link where the kernel has no netem.
const DELAY_PROXY: &str = r#"
import asyncio, sys, time
lport, host, port, delay = int(sys.argv[1]), sys.argv[2], int(sys.argv[3]), float(sys.argv[4])
async def pump(r, w):
    q = asyncio.Queue()
    async def read():
        while True:
            data = await r.read(1 << 16)
            await q.put((time.monotonic() + delay, data))
            if not data:
                return
    async def write():
        while True:
            due, data = await q.get()
            if due > time.monotonic():
                await asyncio.sleep(due - time.monotonic())
            if not data:
                w.close()
                return
            w.write(data)
            await w.drain()
    await asyncio.gather(read(), write())
async def handle(cr, cw):
    try:
        ur, uw = await asyncio.open_connection(host, port)
    except OSError:
        # The hub is not listening yet: close, and the agent dials again.
        cw.close()
        return
    await asyncio.gather(pump(cr, uw), pump(ur, cw), return_exceptions=True)
async def main():
    server = await asyncio.start_server(handle, "127.0.0.1", lport)
    print("ready", flush=True)
    async with server:
        await server.serve_forever()
asyncio.run(main())
"#;

#[test]
fn added_latency_on_the_link_loses_and_repeats_nothing() {
    let Some(net) = Net::new(12) else { return };
    if Command::new("python3")
        .arg("-c")
        .arg("import asyncio")
        .status()
        .map_or(true, |s| !s.success())
    {
        eprintln!("skipped: no python3 for the delay proxy");
        return;
    }
    let dir = scratch("latency");
    let key = write_key(&dir);
    let port = 17_458;
    let out = dir.join("pg1.mcap");
    // On the actor host: 127.0.0.1:port+1 → the hub, 5 ms each way (10 ms
    // round trip, ten times the issue's 1 ms).
    let mut proxy = Command::new("ip")
        .args(["netns", "exec", &net.b, "python3", "-c", DELAY_PROXY])
        .args([
            &(port + 1).to_string(),
            &net.ip_a,
            &port.to_string(),
            "0.005",
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let mut ready = String::new();
    std::io::BufRead::read_line(
        &mut std::io::BufReader::new(proxy.stdout.take().unwrap()),
        &mut ready,
    )
    .unwrap();
    assert_eq!(ready.trim(), "ready");
    let learner = collect_on_a(&net, port, &key, 2, 8, None, &out);
    let agent = spawn(
        net.on_b(&[
            "agent",
            "--connect",
            &format!("tcp/127.0.0.1:{}", port + 1),
            "--host-index",
            "0",
            "--key-file",
            key.to_str().unwrap(),
        ]),
        &[],
    );
    let (ok, stdout, stderr) = finish(learner, Duration::from_secs(300), "the learner host");
    let agent_result = finish(agent, Duration::from_secs(90), "the agent");
    let _ = proxy.kill();
    let _ = proxy.wait();
    assert!(ok, "{stderr}");
    let (agent_ok, _, agent_err) = agent_result;
    assert!(agent_ok, "{agent_err}");
    let summary = last_json(&stdout);
    let frames = &summary["frames"];
    let remote = &frames["remote"];
    assert_eq!(remote["hosts_joined"], 1, "{remote}");
    assert_eq!(remote["hosts_done"], 1, "{remote}");
    assert_eq!(remote["lost_on_link"], 0, "{remote}");
    assert_eq!(remote["duplicates"], 0, "{remote}");
    assert!(remote["republished"].as_u64().unwrap() > 0, "{remote}");
    assert!(remote["weights_sent"].as_u64().unwrap() >= 1, "{remote}");
    assert_eq!(frames["balanced"], true, "{frames}\n{agent_err}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// An OpenSSH server for actor host `ns`: its own mount namespace with
/// private `/dev/shm` and `/tmp` (as the other simulated hosts), a host key
/// and an authorized client key made here, listening on `addr:2222`; the
/// client's config (`ssh -F`) names it `nodeb`. `None` (and why) where
/// `sshd` is not installed and the test may skip.
struct Sshd {
    child: std::process::Child,
    config: PathBuf,
}

impl Sshd {
    fn start(ns: &str, addr: &str, dir: &Path) -> Option<Sshd> {
        let sshd = Path::new("/usr/sbin/sshd");
        if !sshd.exists() {
            assert!(
                std::env::var("SAFEPIX_SSH_TEST").as_deref() != Ok("required"),
                "SAFEPIX_SSH_TEST=required but /usr/sbin/sshd is missing (Debian's openssh-server)"
            );
            eprintln!(
                "skipped: no /usr/sbin/sshd (Debian's openssh-server) for the real-ssh launch"
            );
            return None;
        }
        let keygen = |name: &str| {
            let out = Command::new("ssh-keygen")
                .args(["-q", "-t", "ed25519", "-N", "", "-f"])
                .arg(dir.join(name))
                .output()
                .unwrap();
            assert!(out.status.success(), "ssh-keygen: {out:?}");
            std::fs::read_to_string(dir.join(format!("{name}.pub"))).unwrap()
        };
        let host_pub = keygen("host_key");
        let client_pub = keygen("client_key");
        std::fs::write(dir.join("authorized_keys"), client_pub).unwrap();
        std::fs::write(dir.join("known_hosts"), format!("[{addr}]:2222 {host_pub}")).unwrap();
        let server = dir.join("sshd_config");
        std::fs::write(
            &server,
            format!(
                "Port 2222\nListenAddress {addr}\nHostKey {d}/host_key\nAuthorizedKeysFile {d}/authorized_keys\n\
                 PasswordAuthentication no\nKbdInteractiveAuthentication no\nPermitRootLogin prohibit-password\n\
                 StrictModes no\nUsePAM no\nPidFile {d}/sshd.pid\nLogLevel ERROR\n",
                d = dir.display()
            ),
        )
        .unwrap();
        let config = dir.join("ssh_config");
        std::fs::write(
            &config,
            format!(
                "Host nodeb\n  HostName {addr}\n  Port 2222\n  User root\n  IdentityFile {d}/client_key\n  \
                 IdentitiesOnly yes\n  UserKnownHostsFile {d}/known_hosts\n  StrictHostKeyChecking yes\n  BatchMode yes\n",
                d = dir.display()
            ),
        )
        .unwrap();
        let _ = std::fs::create_dir_all("/run/sshd"); // its privilege-separation directory
        let child = Command::new("ip")
            .args(["netns", "exec", ns, "unshare", "-m", "--propagation", "private", "sh", "-c"])
            .arg(
                "mount -t tmpfs -o mode=1777 tmpfs /dev/shm && mount -t tmpfs -o mode=1777 tmpfs /tmp && exec \"$0\" -D -e -f \"$1\"",
            )
            .arg(sshd)
            .arg(&server)
            .stdout(Stdio::null())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap();
        // Up when a client gets in (bounded).
        let deadline = Instant::now() + Duration::from_secs(20);
        let probe = || {
            Command::new("ip")
                .args(["netns", "exec", ns, "ssh", "-F"])
                .arg(&config)
                .args(["nodeb", "true"])
                .stdin(Stdio::null())
                .stderr(Stdio::null())
                .status()
                .is_ok_and(|s| s.success())
        };
        while !probe() {
            assert!(
                Instant::now() < deadline,
                "sshd in {ns} did not accept the test's key"
            );
            std::thread::sleep(Duration::from_millis(200));
        }
        Some(Sshd { child, config })
    }
}

/// The copies in `/root/.safepix` of the keys `launch.sh` wrote into the
/// local `.safepix` folder (a remote root's home); removed on drop.
struct RemoteKeys(PathBuf);

impl RemoteKeys {
    fn copies(&self) -> Vec<PathBuf> {
        let stems: Vec<String> = std::fs::read_dir(&self.0)
            .map(|d| {
                d.flatten()
                    .filter_map(|e| {
                        e.path()
                            .file_stem()
                            .map(|s| s.to_string_lossy().into_owned())
                    })
                    .collect()
            })
            .unwrap_or_default();
        std::fs::read_dir("/root/.safepix")
            .map(|d| d.flatten().map(|e| e.path()).collect::<Vec<_>>())
            .unwrap_or_default()
            .into_iter()
            .filter(|p| {
                let name = p.file_name().unwrap().to_string_lossy().into_owned();
                name.ends_with(".remote.key") && stems.iter().any(|s| name.starts_with(s.as_str()))
            })
            .collect()
    }
}

impl Drop for RemoteKeys {
    fn drop(&mut self) {
        for p in self.copies() {
            let _ = std::fs::remove_file(p);
        }
    }
}

impl Sshd {
    /// `launch.sh --hosts` on the learner's namespace (`learner local`, the
    /// hub on `net.ip_a:port`) with this server's host as `actors nodeb 2`,
    /// reached by `ssh -F`: a Safe SLAC smoke training (and `extra` flags)
    /// into `dir/run`.
    fn launch(&self, net: &Net, port: u16, dir: &Path, extra: &[&str]) -> Command {
        let hosts = dir.join("hosts");
        std::fs::write(
            &hosts,
            format!("learner local {}:{port}\nactors nodeb 2\n", net.ip_a),
        )
        .unwrap();
        let mut cmd = Command::new("ip");
        cmd.args(["netns", "exec", &net.a, "bash"])
            .arg(concat!(env!("CARGO_MANIFEST_DIR"), "/scripts/launch.sh"))
            .args(["--bin", BIN, "--hosts"])
            .arg(&hosts)
            .args(["--", "train", "--algo", "safe-slac", "--env", "point-goal1"])
            .args(["--preset", "smoke", "--actors", "1"])
            .args(extra)
            .arg("--run-dir")
            .arg(dir.join("run"))
            .env(
                "SAFEPIX_REMOTE_EXEC",
                format!("ssh -F {}", self.config.display()),
            )
            .env("HOME", dir);
        cmd
    }
}

impl Drop for Sshd {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Issue 42's bug: over real ssh, a remote command passed as separate words
/// ran a bare `exec` and a `umask` in the wrong shell. Here `launch.sh
/// --hosts` reaches the actor host through OpenSSH itself (a server in the
/// actor host's namespace, the client with `-F`), copies the key there 0600
/// and starts its agent, and a Safe SLAC smoke training runs to its summary
/// with the remote actors.
#[test]
fn safe_slac_trains_through_launch_sh_over_real_ssh() {
    let Some(net) = Net::new(14) else { return };
    let dir = scratch("real-ssh");
    let ip_b = "10.88.14.2";
    let Some(sshd) = Sshd::start(&net.b, ip_b, &dir) else {
        return;
    };
    let cmd = sshd.launch(&net, 17_452, &dir, &[]);
    // The key launch.sh copies goes to the remote user's own home (sshd
    // sets HOME from the password file): removed however the test ends.
    let remote_keys = RemoteKeys(dir.join(".safepix"));
    let (ok, stdout, stderr) = finish(
        spawn(cmd, &[]),
        Duration::from_secs(600),
        "launch.sh over ssh",
    );
    use std::os::unix::fs::PermissionsExt;
    let modes: Vec<u32> = remote_keys
        .copies()
        .iter()
        .map(|p| std::fs::metadata(p).unwrap().permissions().mode() & 0o777)
        .collect();
    assert!(ok, "{stderr}");
    assert_eq!(modes, [0o600], "one remote key, owner-only");
    // The learner's summary (the agent's report is on the same stdout).
    let summary: serde_json::Value = stdout
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .find(|v| v.get("algo").is_some())
        .unwrap_or_else(|| panic!("no summary in {stdout}\n{stderr}"));
    assert_eq!(summary["algo"], "safe-slac", "{summary}");
    let remote = &summary["frames"]["remote"];
    assert_eq!(remote["hosts_joined"], 1, "{remote}\n{stderr}");
    assert!(remote["republished"].as_u64().unwrap_or(0) > 0, "{remote}");
    assert!(
        stderr.contains("safepix agent: host 0 done with run"),
        "the agent served the run over ssh:\n{stderr}"
    );
    drop(sshd);
    drop(remote_keys);
    let _ = std::fs::remove_dir_all(&dir);
}

/// Ctrl-C on `launch.sh --hosts` over real ssh (SIGINT to its process
/// group, as a terminal sends it) mid-run: the launcher exits, and on the
/// actor host no agent or actor process and no shared memory of the run
/// is left (bounded wait: the agent sees its hub go).
#[test]
fn ctrl_c_on_launch_sh_over_real_ssh_leaves_nothing_on_the_actor_host() {
    let Some(net) = Net::new(15) else { return };
    let dir = scratch("real-ssh-ctrl-c");
    let Some(sshd) = Sshd::start(&net.b, "10.88.15.2", &dir) else {
        return;
    };
    let mut cmd = sshd.launch(&net, 17_453, &dir, &["--set", "slac.env_steps=10000000"]);
    std::os::unix::process::CommandExt::process_group(&mut cmd, 0);
    let remote_keys = RemoteKeys(dir.join(".safepix"));
    let mut launcher = spawn(cmd, &[]);
    let deadline = Instant::now() + Duration::from_secs(120);
    while !launcher.printed().1.contains("safe-slac [") {
        assert!(
            Instant::now() < deadline,
            "the run never trained: {:?}",
            launcher.printed()
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    std::thread::sleep(Duration::from_secs(3));
    let on_b = |what: &str| -> Vec<String> {
        // Every process in the actor host's namespace but the ssh server itself.
        let out = Command::new("ip")
            .args(["netns", "pids", &net.b])
            .output()
            .unwrap();
        String::from_utf8_lossy(&out.stdout)
            .split_whitespace()
            .filter(|p| *p != sshd.child.id().to_string())
            .filter_map(|p| std::fs::read_to_string(format!("/proc/{p}/cmdline")).ok())
            .map(|c| c.replace('\0', " "))
            .filter(|c| c.contains(what))
            .collect()
    };
    assert!(
        !on_b("agent").is_empty(),
        "an agent runs on the actor host before Ctrl-C"
    );
    // SAFETY: kill has no memory preconditions; the group is the launcher's.
    unsafe { libc::kill(-(launcher.child.id() as i32), libc::SIGINT) };
    let status = launcher.wait().unwrap();
    assert!(!status.success(), "Ctrl-C is not a success: {status:?}");
    let deadline = Instant::now() + Duration::from_secs(90);
    let mut left = on_b("safepix");
    while !left.is_empty() && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(500));
        left = on_b("safepix");
    }
    assert!(
        left.is_empty(),
        "left on the actor host after Ctrl-C: {left:?}\n{:?}",
        launcher.printed()
    );
    // The actor host's own /dev/shm and iceoryx2 files (its ssh server's
    // mount namespace).
    let out = Command::new("nsenter")
        .args(["-t", &sshd.child.id().to_string(), "-m", "sh", "-c"])
        .arg("ls -A /dev/shm /tmp/safepix-iox2 2>/dev/null | grep -c spx || true")
        .output()
        .unwrap();
    assert_eq!(
        String::from_utf8_lossy(&out.stdout).trim(),
        "0",
        "shared memory left on the actor host"
    );
    drop(sshd);
    drop(remote_keys);
    let _ = std::fs::remove_dir_all(&dir);
}
