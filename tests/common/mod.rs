//! Spawning real boxpush processes on 127.0.0.1 for end-to-end tests.
#![allow(dead_code, clippy::unwrap_used)]

use std::path::{Path, PathBuf};

use boxpush_proto::pb;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// A child process whose stderr goes to a log file; killed (SIGKILL) on drop.
pub struct Proc {
    pub child: Child,
    pub log: PathBuf,
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Proc {
    pub fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// SIGKILL, as `kill -9` would.
    pub fn kill9(&mut self) {
        self.child.kill().unwrap();
        self.child.wait().unwrap();
    }

    pub fn alive(&mut self) -> bool {
        self.child.try_wait().unwrap().is_none()
    }
}

pub fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("boxpush-e2e-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A free loopback port, never one this test process handed out before: the kernel may give a
/// just-released port out again, and two servers of one test told the same port would leave
/// one of them failing to bind.
pub fn free_port() -> u16 {
    static GIVEN: std::sync::Mutex<Vec<u16>> = std::sync::Mutex::new(Vec::new());
    let mut given = GIVEN.lock().unwrap_or_else(|p| p.into_inner());
    loop {
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        if !given.contains(&port) {
            given.push(port);
            return port;
        }
    }
}

pub fn spawn(args: &[&str], log: &Path) -> Proc {
    spawn_with_stdout(args, log, None)
}

/// Like [`spawn`], with stdout (a command's JSON summary) written to `out`.
pub fn spawn_with_stdout(args: &[&str], log: &Path, out: Option<&Path>) -> Proc {
    let f = std::fs::File::create(log).unwrap();
    let stdout = match out {
        Some(p) => Stdio::from(std::fs::File::create(p).unwrap()),
        None => Stdio::null(),
    };
    let child = Command::new(env!("CARGO_BIN_EXE_boxpush"))
        .args(args)
        .env("NO_COLOR", "1")
        .env("RUST_LOG", "info,boxpush_actor=debug")
        .env("RAYON_NUM_THREADS", "1")
        .env_remove("BOXPUSH_TOKEN")
        .env_remove("BOXPUSH_LOG_FORMAT")
        .stdout(stdout)
        .stderr(f)
        .spawn()
        .unwrap();
    Proc {
        child,
        log: log.to_path_buf(),
    }
}

/// Waits up to `secs` for the process to exit; its exit status.
pub fn wait_exit(p: &mut Proc, secs: u64) -> Option<std::process::ExitStatus> {
    let start = Instant::now();
    while start.elapsed() < Duration::from_secs(secs) {
        if let Some(st) = p.child.try_wait().unwrap() {
            return Some(st);
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    None
}

/// Runs `cmd` to its end, as `Command::output` does, but kills it (SIGKILL; a `train`'s
/// children then get SIGTERM) and fails the test with what it printed if it runs past `secs`:
/// a hung cluster fails its test instead of stalling the suite.
pub fn output_within(cmd: &mut Command, secs: u64) -> std::process::Output {
    use std::io::Read;
    let mut child = cmd
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let drain = |mut r: Box<dyn Read + Send>| {
        std::thread::spawn(move || {
            let mut buf = Vec::new();
            let _ = r.read_to_end(&mut buf);
            buf
        })
    };
    let out = drain(Box::new(child.stdout.take().unwrap()));
    let err = drain(Box::new(child.stderr.take().unwrap()));
    let start = Instant::now();
    let status = loop {
        if let Some(st) = child.try_wait().unwrap() {
            break st;
        }
        if start.elapsed() > Duration::from_secs(secs) {
            let _ = child.kill();
            let _ = child.wait();
            panic!(
                "still running after {secs} s; killed. stderr:\n{}",
                String::from_utf8_lossy(&err.join().unwrap())
            );
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    std::process::Output {
        status,
        stdout: out.join().unwrap(),
        stderr: err.join().unwrap(),
    }
}

/// Resident set size of a process, in kB (Linux).
pub fn rss_kb(pid: u32) -> u64 {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .unwrap_or_default()
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .unwrap_or(0)
}

/// A tool the end-to-end tests drive (grpcurl, Python with grpcio and prometheus_client):
/// `.ci/test` installs them under `target/test-tools` (or `$BOXPUSH_TEST_TOOLS`).
pub fn tool(name: &str) -> PathBuf {
    let root = std::env::var_os("BOXPUSH_TEST_TOOLS")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("target/test-tools"));
    let p = root.join("venv/bin").join(name);
    assert!(
        p.exists(),
        "{} is missing: run the tests with `bash .ci/test`, which installs grpcurl, grpcio and prometheus_client into {}",
        p.display(),
        root.display()
    );
    p
}

/// Small, fast training settings: updates every 128 env steps.
pub const FAST: &[&str] = &[
    "--scenario",
    "push-one",
    "--set",
    "rollout.num_envs=4",
    "--set",
    "rollout.num_steps=32",
    "--set",
    "run.total_timesteps=100000000",
    "--quiet",
];

/// `learner --listen 127.0.0.1:PORT --run-dir DIR/run`, then [`FAST`] and `extra`.
pub fn learner_args(port: u16, dir: &Path, extra: &[&str]) -> Vec<String> {
    let mut args: Vec<String> = vec![
        "learner".into(),
        "--listen".into(),
        format!("127.0.0.1:{port}"),
        "--run-dir".into(),
        dir.join("run").display().to_string(),
    ];
    args.extend(FAST.iter().chain(extra).map(|s| s.to_string()));
    args
}

pub fn learner(port: u16, dir: &Path, extra: &[&str]) -> Proc {
    let args = learner_args(port, dir, extra);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let n = std::fs::read_dir(dir).map(|d| d.count()).unwrap_or(0);
    spawn(&args, &dir.join(format!("learner-{n}.log")))
}

/// A learner whose stdout (its JSON summary) goes to DIR/learner.json; log in DIR/learner.log.
pub fn learner_with_summary(port: u16, dir: &Path, extra: &[&str]) -> Proc {
    let args = learner_args(port, dir, extra);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    spawn_with_stdout(
        &args,
        &dir.join("learner.log"),
        Some(&dir.join("learner.json")),
    )
}

pub fn actor(port: u16, dir: &Path, id: &str) -> Proc {
    let url = format!("http://127.0.0.1:{port}");
    spawn(
        &["actor", "--learner", &url, "--id", id],
        &dir.join(format!("{id}.log")),
    )
}

/// Rows of metrics.jsonl.
pub fn metrics(dir: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(dir.join("run/metrics.jsonl"))
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect()
}

/// Polls `f` until it returns true or `secs` pass.
pub fn wait_until(secs: u64, what: &str, mut f: impl FnMut() -> bool) {
    let start = Instant::now();
    while !f() {
        assert!(
            start.elapsed() < Duration::from_secs(secs),
            "timed out waiting for {what}"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// Highest `version=N` an actor log says it applied.
pub fn applied_version(log: &str) -> u64 {
    log.lines()
        .filter(|l| l.contains("applied new weights"))
        .filter_map(|l| l.rsplit("version=").next()?.trim().parse().ok())
        .max()
        .unwrap_or(0)
}

pub async fn channel(port: u16) -> tonic::transport::Channel {
    let url = format!("http://127.0.0.1:{port}");
    let start = Instant::now();
    loop {
        match tonic::transport::Endpoint::from_shared(url.clone())
            .unwrap()
            .connect()
            .await
        {
            Ok(c) => return c,
            Err(e) => {
                assert!(
                    start.elapsed() < Duration::from_secs(30),
                    "cannot connect: {e}"
                );
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        }
    }
}

/// Runs `boxpush ARGS` to completion; panics with its stderr unless it succeeds.
pub fn boxpush_ok<S: AsRef<std::ffi::OsStr>>(args: &[S]) -> std::process::Output {
    let out = Command::new(env!("CARGO_BIN_EXE_boxpush"))
        .args(args)
        .env("RAYON_NUM_THREADS", "1")
        .env_remove("BOXPUSH_TOKEN")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "boxpush {:?}: {}",
        args.iter().map(|a| a.as_ref()).collect::<Vec<_>>(),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// `train --inline` on push-one into `run` (4 envs of 32 steps): `steps` env steps, a
/// checkpoint every `every` updates, then `extra` flags.
pub fn train_push_one(run: &Path, steps: u64, every: u64, extra: &[&str]) {
    let total = format!("run.total_timesteps={steps}");
    let interval = format!("run.checkpoint_interval={every}");
    let mut args = vec![
        "train",
        "--inline",
        "--quiet",
        "--scenario",
        "push-one",
        "--set",
        "rollout.num_envs=4",
        "--set",
        "rollout.num_steps=32",
        "--set",
        &total,
        "--set",
        &interval,
    ];
    args.extend_from_slice(extra);
    let run = run.display().to_string();
    args.extend(["--run-dir", &run]);
    boxpush_ok(&args);
}

/// A RegisterRequest of this build's protocol for actor `id`.
pub fn register_req(id: &str) -> pb::RegisterRequest {
    pb::RegisterRequest {
        protocol_version: boxpush_proto::PROTOCOL_VERSION,
        actor_id: id.into(),
        run_id: "r".into(),
        capabilities: vec![],
    }
}

/// A valid one-step push-one chunk (obs 25, state 18, action 2) of `session`.
pub fn push_one_chunk(session: &str, id: u64, version: u64) -> pb::TrajectoryChunk {
    pb::TrajectoryChunk {
        session: session.into(),
        actor_id: "hostile".into(),
        chunk_id: id,
        policy_version: version,
        steps: 1,
        envs: 1,
        agents: 1,
        obs_dim: 25,
        state_dim: 18,
        action_dim: 2,
        group_size: 1,
        obs: vec![0.1; 25],
        state: vec![0.0; 18],
        actions: vec![0.0, 0.5],
        logp: vec![-1.0],
        rewards: vec![0.1],
        agent_rewards: vec![0.1],
        terminated: vec![false],
        truncated: vec![false],
        valid: vec![true],
        bootstrap: vec![],
        last_obs: vec![0.2; 25],
        last_state: vec![0.0; 18],
        episodes: vec![],
        stage: 0,
        high: None,
    }
}
