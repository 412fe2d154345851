//! `boxpush bench grpc`: learner ingest from 1/2/4 pushing clients and `Act` latency with
//! 1/8/32 concurrent clients (unary `Act`, and `ActStream` with one stream per client), with
//! and without server-side batching, beside the gRPC stack's
//! own latency at 32 clients (`act_floor_32`: `GetPolicyInfo`, no forward pass). Servers are
//! real child processes on 127.0.0.1; clients are real gRPC clients in this process.

use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use boxpush_actor::client::Connect;
use boxpush_learner::config::TrainConfig;
use boxpush_learner::ppo::Learner;
use boxpush_learner::train::{LocalLink, Worker, scenario_for};
use boxpush_proto::convert::chunk_from_trajectory;
use boxpush_proto::{PROTOCOL_VERSION, pb};
use prost::Message;
use serde_json::json;

struct Server(Child);

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn spawn(args: &[String]) -> Result<Server> {
    Ok(Server(
        Command::new(std::env::current_exe()?)
            .args(args)
            .env("RAYON_NUM_THREADS", "1")
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()?,
    ))
}

fn port() -> Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port())
}

async fn connect(url: &str) -> Result<Connect> {
    let c = Connect {
        url: url.into(),
        ..Connect::default()
    };
    for _ in 0..100 {
        if c.learner().await.is_ok() {
            return Ok(c);
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    anyhow::bail!("server at {url} did not come up")
}

/// Runs the benchmark and returns its JSON report.
pub async fn run(scenario: &str, seconds: f64) -> Result<serde_json::Value> {
    let cfg = TrainConfig::resolve(Some(scenario), None, None, &[])?;
    // One real chunk, collected once, reused by every pushing client.
    let (sc, spec) = scenario_for(&cfg)?;
    let learner = Learner::new(cfg.clone(), spec)?;
    let mut worker = Worker::new(&cfg.rollout(), sc, 0, "bench")?;
    let mut link = LocalLink::default();
    link.publish(0, learner.actor_weights()?);
    worker.sync(&mut link)?;
    worker.collect_into(&mut link)?;
    let traj = link.take().remove(0);
    let chunk_steps = traj.env_steps() as u64;
    let chunk_bytes = chunk_from_trajectory(&traj, "", 0).encoded_len() as u64;

    let control = control_latency(scenario).await?;

    let mut ingest = Vec::new();
    for clients in [1usize, 2, 4] {
        let (_srv, p) = spawn_learner(scenario, &["--max-policy-lag", "1000000"])?;
        let c = connect(&format!("http://127.0.0.1:{p}")).await?;
        let accepted = Arc::new(AtomicU64::new(0));
        let deadline = Instant::now() + Duration::from_secs_f64(seconds);
        let mut tasks = Vec::new();
        for k in 0..clients {
            let (c, accepted, traj) = (c.clone(), accepted.clone(), traj.clone());
            tasks.push(tokio::spawn(async move {
                let mut client = c.learner().await?;
                let reg = client
                    .register(pb::RegisterRequest {
                        protocol_version: PROTOCOL_VERSION,
                        actor_id: format!("bench-{k}"),
                        run_id: format!("bench-{k}"),
                        capabilities: vec![],
                    })
                    .await?
                    .into_inner();
                let mut weights = client
                    .watch_weights(pb::WatchWeightsRequest {
                        session: reg.session.clone(),
                        after_version: 0,
                    })
                    .await?
                    .into_inner();
                let version = Arc::new(AtomicU64::new(0));
                let v2 = version.clone();
                tokio::spawn(async move {
                    while let Ok(Some(w)) = weights.message().await {
                        v2.store(w.version, Ordering::Relaxed);
                    }
                });
                let (tx, rx) = tokio::sync::mpsc::channel(1);
                let mut acks = client
                    .push_trajectories(tokio_stream::wrappers::ReceiverStream::new(rx))
                    .await?
                    .into_inner();
                let mut id = 0u64;
                // At least one chunk per client, however late a loaded machine starts it.
                loop {
                    let mut t = traj.clone();
                    t.policy_version = version.load(Ordering::Relaxed);
                    tx.send(chunk_from_trajectory(&t, &reg.session, id)).await?;
                    id += 1;
                    match acks.message().await? {
                        Some(a) if a.accepted => {
                            accepted.fetch_add(1, Ordering::Relaxed);
                        }
                        _ => {}
                    }
                    if Instant::now() >= deadline {
                        break;
                    }
                }
                Ok::<(), anyhow::Error>(())
            }));
        }
        let start = Instant::now();
        for t in tasks {
            t.await??;
        }
        let secs = start.elapsed().as_secs_f64();
        let n = accepted.load(Ordering::Relaxed);
        ingest.push(json!({
            "clients": clients,
            "chunks_per_s": n as f64 / secs,
            "env_steps_per_s": (n * chunk_steps) as f64 / secs,
            "mb_per_s": (n * chunk_bytes) as f64 / secs / 1e6,
        }));
    }

    // Act latency: a checkpoint of a fresh model, served with and without batching.
    let dir = std::env::temp_dir().join(format!("boxpush-bench-grpc-{}", std::process::id()));
    let ckpt = boxpush_learner::checkpoint::save(&dir, &learner, 0)?;
    // Policy.Act takes the scenario's observation (a hierarchical policy derives its
    // low-level view itself), not the low-level view the chunks carry; a real one from a reset.
    let obs = {
        let sc = boxpush_sim::scenarios::make::<&str>(scenario, &[])?;
        let env = boxpush_sim::VecEnv::new(
            sc,
            boxpush_sim::VecEnvConfig {
                num_envs: 1,
                seed: 0,
                group_size: 1,
                threads: 1,
            },
        )?;
        env.obs.clone()
    };
    let mut act = Vec::new();
    let mut act_stream = Vec::new();
    let mut open = Vec::new();
    let mut floor = None;
    for max_batch in [1usize, 256] {
        let p = port()?;
        let _srv = spawn(&[
            "serve".into(),
            "--checkpoint".into(),
            ckpt.display().to_string(),
            "--listen".into(),
            format!("127.0.0.1:{p}"),
            "--max-batch".into(),
            max_batch.to_string(),
        ])?;
        let c = connect(&format!("http://127.0.0.1:{p}")).await?;
        for (rows, rpc) in [
            (&mut act, Rpc::Act(obs.clone())),
            (&mut act_stream, Rpc::ActStream(obs.clone())),
        ] {
            for clients in [1usize, 8, 32] {
                let mut row = measure(&c, clients, seconds / 2.0, rpc.clone()).await?;
                row["server_batching"] = json!(max_batch > 1);
                rows.push(row);
            }
            // The same 32 clients below saturation: a quarter and a half of the closed loop's
            // QPS just measured, offered on a fixed schedule.
            let saturated = rows.last().and_then(|r| r["qps"].as_f64()).unwrap_or(0.0);
            for load in [0.25, 0.5] {
                let mut row =
                    measure_open(&c, 32, load * saturated, seconds / 2.0, rpc.clone()).await?;
                row["rpc"] = json!(rpc.name());
                row["server_batching"] = json!(max_batch > 1);
                row["load"] = json!(load);
                open.push(row);
            }
        }
        if max_batch == 1 {
            floor = Some(stack_floor(&c, seconds / 2.0).await?);
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
    Ok::<serde_json::Value, anyhow::Error>(json!({
        "scenario": scenario,
        "chunk_env_steps": chunk_steps,
        "chunk_bytes": chunk_bytes,
        "control": control,
        "ingest": ingest,
        "act": act,
        "act_stream": act_stream,
        "open_loop": open,
        "act_floor_32": floor,
    }))
    .context("bench grpc")
}

/// A call the latency clients repeat.
#[derive(Clone)]
enum Rpc {
    /// `Act` on one env's observation.
    Act(Vec<f32>),
    /// `ActStream`: one stream per client, one request in flight on it.
    ActStream(Vec<f32>),
    /// `GetPolicyInfo`.
    Info,
}

impl Rpc {
    /// The RPC's name, as the rows report it.
    fn name(&self) -> &'static str {
        match self {
            Rpc::Act(_) => "Act",
            Rpc::ActStream(_) => "ActStream",
            Rpc::Info => "GetPolicyInfo",
        }
    }
}

/// The request every latency client sends for `obs`.
fn act_request(obs: &[f32]) -> pb::ActRequest {
    pb::ActRequest {
        obs: obs.to_vec(),
        num_envs: 1,
        deterministic: true,
        seed: 0,
        plans: vec![],
    }
}

/// `clients` closed-loop clients, each on its own connection, calling `rpc` back to back for
/// `seconds` (one call in flight each); every call's latency in µs.
async fn closed_loop(c: &Connect, clients: usize, seconds: f64, rpc: Rpc) -> Result<Vec<f64>> {
    let deadline = Instant::now() + Duration::from_secs_f64(seconds);
    let one = move |c: Connect, rpc: Rpc| async move {
        let mut caller = Caller::open(&c, rpc).await?;
        let mut lat = Vec::new();
        // At least one call per client, however late a loaded machine starts it.
        loop {
            let t = Instant::now();
            caller.call().await?;
            lat.push(t.elapsed().as_secs_f64() * 1e6);
            if Instant::now() >= deadline {
                break;
            }
        }
        Ok::<Vec<f64>, anyhow::Error>(lat)
    };
    let tasks: Vec<_> = (0..clients)
        .map(|_| tokio::spawn(one(c.clone(), rpc.clone())))
        .collect();
    let mut all = Vec::new();
    for t in tasks {
        all.extend(t.await??);
    }
    Ok(all)
}

/// One call of `rpc` on a client's connection (and its stream, for `ActStream`).
struct Caller {
    client: boxpush_actor::client::Policy,
    stream: Option<(
        tokio::sync::mpsc::Sender<pb::ActRequest>,
        tonic::Streaming<pb::ActResponse>,
    )>,
    rpc: Rpc,
}

impl Caller {
    async fn open(c: &Connect, rpc: Rpc) -> Result<Self> {
        let mut client = c.policy().await?;
        // ActStream: one stream for the client's life, one request in flight on it.
        let stream = match &rpc {
            Rpc::ActStream(_) => {
                let (tx, rx) = tokio::sync::mpsc::channel(1);
                let answers = client
                    .act_stream(tokio_stream::wrappers::ReceiverStream::new(rx))
                    .await?
                    .into_inner();
                Some((tx, answers))
            }
            _ => None,
        };
        Ok(Self {
            client,
            stream,
            rpc,
        })
    }

    async fn call(&mut self) -> Result<()> {
        match &self.rpc {
            Rpc::Act(obs) => {
                self.client.act(act_request(obs)).await?;
            }
            Rpc::ActStream(obs) => {
                let (tx, answers) = self.stream.as_mut().context("no ActStream open")?;
                tx.send(act_request(obs)).await?;
                answers
                    .message()
                    .await?
                    .context("the server ended an ActStream early")?;
            }
            Rpc::Info => {
                self.client
                    .get_policy_info(pb::PolicyInfoRequest {})
                    .await?;
            }
        }
        Ok(())
    }
}

/// `clients` open-loop clients offering `qps` calls per second in all for `seconds`: client
/// `i` calls at `t0 + (k + i / clients) · clients / qps`, one call in flight each. A call is
/// timed from its send, or from its scheduled time when the client's previous call ran past it
/// (so a slow server's queueing is counted, not hidden by the schedule slipping, while the
/// timer's millisecond granularity is not counted against the server). Returns the latencies
/// (µs) and the seconds from the schedule's start to the last answer.
async fn open_loop(
    c: &Connect,
    clients: usize,
    qps: f64,
    seconds: f64,
    rpc: Rpc,
) -> Result<(Vec<f64>, f64)> {
    let period = Duration::from_secs_f64(clients as f64 / qps.max(1.0));
    let mut callers = Vec::with_capacity(clients);
    for _ in 0..clients {
        callers.push(Caller::open(c, rpc.clone()).await?);
    }
    let t0 = tokio::time::Instant::now() + Duration::from_millis(20);
    let end = t0 + Duration::from_secs_f64(seconds);
    let tasks: Vec<_> = callers
        .into_iter()
        .enumerate()
        .map(|(i, mut caller)| {
            tokio::spawn(async move {
                let mut lat = Vec::new();
                let mut due = t0 + period.mul_f64(i as f64 / clients as f64);
                while due < end {
                    let late = tokio::time::Instant::now() > due;
                    tokio::time::sleep_until(due).await;
                    let start = if late {
                        due
                    } else {
                        tokio::time::Instant::now()
                    };
                    caller.call().await?;
                    lat.push(start.elapsed().as_secs_f64() * 1e6);
                    due += period;
                }
                Ok::<Vec<f64>, anyhow::Error>(lat)
            })
        })
        .collect();
    let mut all = Vec::new();
    for t in tasks {
        all.extend(t.await??);
    }
    Ok((all, t0.elapsed().as_secs_f64()))
}

/// One row of [`open_loop`]: p50/p99 with the offered and the achieved QPS.
async fn measure_open(
    c: &Connect,
    clients: usize,
    qps: f64,
    seconds: f64,
    rpc: Rpc,
) -> Result<serde_json::Value> {
    let (all, secs) = open_loop(c, clients, qps, seconds, rpc).await?;
    // Over the phase as it ran: below `qps` when the server fell behind the schedule.
    let achieved = all.len() as f64 / secs.max(1e-3);
    let mut row = percentiles(all);
    row["clients"] = json!(clients);
    row["offered_qps"] = json!(qps);
    row["qps"] = json!(achieved);
    Ok(row)
}

/// The gRPC stack's own latency at 32 concurrent clients on this machine: `GetPolicyInfo`,
/// which runs no forward pass, timed exactly as `Act` is. `Act`'s p99 cannot go below it.
async fn stack_floor(c: &Connect, seconds: f64) -> Result<serde_json::Value> {
    let mut row = measure(c, 32, seconds, Rpc::Info).await?;
    row["rpc"] = json!("GetPolicyInfo");
    Ok(row)
}

/// One row: [`closed_loop`]'s p50/p99, with the client count and the QPS over the phase.
async fn measure(c: &Connect, clients: usize, seconds: f64, rpc: Rpc) -> Result<serde_json::Value> {
    let start = Instant::now();
    let all = closed_loop(c, clients, seconds, rpc).await?;
    let qps = all.len() as f64 / start.elapsed().as_secs_f64();
    let mut row = percentiles(all);
    row["clients"] = json!(clients);
    row["qps"] = json!(qps);
    Ok(row)
}

/// A learner on a free loopback port with an endless budget (plus `extra` flags), and its port.
fn spawn_learner(scenario: &str, extra: &[&str]) -> Result<(Server, u16)> {
    let p = port()?;
    let mut args: Vec<String> = vec![
        "learner".into(),
        "--listen".into(),
        format!("127.0.0.1:{p}"),
        "--scenario".into(),
        scenario.into(),
        "--set".into(),
        "run.total_timesteps=1000000000000".into(),
        "--quiet".into(),
    ];
    args.extend(extra.iter().map(|a| a.to_string()));
    Ok((spawn(&args)?, p))
}

/// p50/p99 (µs) of a sample.
fn percentiles(mut lat: Vec<f64>) -> serde_json::Value {
    lat.sort_by(f64::total_cmp);
    let pct = |q: f64| {
        lat.get(((lat.len() as f64 - 1.0) * q) as usize)
            .copied()
            .unwrap_or(0.0)
    };
    json!({"n": lat.len(), "p50_us": pct(0.5), "p99_us": pct(0.99)})
}

/// Control-plane latency on an idle loopback learner: `Register` (its response carries the
/// config JSON, several TCP segments) and a weights message (the whole actor model, as every
/// broadcast sends it), timed from the `WatchWeights` call to the arrival of the learner's
/// current weights. Both are where Nagle's algorithm meeting delayed ACKs would add ~40 ms.
async fn control_latency(scenario: &str) -> Result<serde_json::Value> {
    const ROUNDS: usize = 200;
    let (_srv, p) = spawn_learner(scenario, &[])?;
    let c = connect(&format!("http://127.0.0.1:{p}")).await?;
    let mut client = c.learner().await?;
    let mut register = Vec::with_capacity(ROUNDS);
    let mut session = String::new();
    let mut response_bytes = 0;
    for _ in 0..ROUNDS {
        let t = Instant::now();
        let reg = client
            .register(pb::RegisterRequest {
                protocol_version: PROTOCOL_VERSION,
                actor_id: "bench-control".into(),
                run_id: "bench-control".into(),
                capabilities: vec![],
            })
            .await?
            .into_inner();
        register.push(t.elapsed().as_secs_f64() * 1e6);
        response_bytes = reg.encoded_len();
        session = reg.session;
    }
    let mut weights = Vec::with_capacity(ROUNDS);
    let mut weights_bytes = 0;
    for _ in 0..ROUNDS {
        let t = Instant::now();
        let mut stream = client
            .watch_weights(pb::WatchWeightsRequest {
                session: session.clone(),
                after_version: 0,
            })
            .await?
            .into_inner();
        let w = stream
            .message()
            .await?
            .context("the learner closed the weights stream without sending weights")?;
        weights.push(t.elapsed().as_secs_f64() * 1e6);
        weights_bytes = w.encoded_len();
    }
    Ok(json!({
        "register": percentiles(register),
        "register_response_bytes": response_bytes,
        "weights": percentiles(weights),
        "weights_message_bytes": weights_bytes,
    }))
}
