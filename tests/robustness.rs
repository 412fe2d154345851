//! The learner against hostile and careless peers, and the life of a run, over real processes:
//! hostile chunks cannot stop or corrupt training, a Register flood and idle streams keep
//! memory flat, a finished run ends every process with exit code 0, SIGTERM trains everything
//! that was acked, a resume needs no flags and never reuses a weight version, reflection works
//! for grpcurl 1.8, logs can be JSON, and actor ids are unique.
#![allow(clippy::unwrap_used)]

mod common;

use boxpush_proto::pb;
use boxpush_proto::pb::learner_client::LearnerClient;
use common::*;
use safetensors::SafeTensors;

/// Every float of a safetensors blob is finite.
fn all_finite(bytes: &[u8]) -> bool {
    let st = SafeTensors::deserialize(bytes).unwrap();
    st.tensors().iter().all(|(_, t)| {
        t.data()
            .chunks_exact(4)
            .all(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]).is_finite())
    })
}

/// The learner's current weights, as a registered watcher (`WatchWeights` needs a session).
async fn weights(port: u16) -> pb::Weights {
    let mut c = LearnerClient::new(channel(port).await).max_decoding_message_size(64 * 1024 * 1024);
    let session = c
        .register(register_req("weights-reader"))
        .await
        .unwrap()
        .into_inner()
        .session;
    c.watch_weights(pb::WatchWeightsRequest {
        session,
        after_version: 0,
    })
    .await
    .unwrap()
    .into_inner()
    .message()
    .await
    .unwrap()
    .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_thousand_hostile_chunks_cannot_stop_or_corrupt_training() {
    let dir = tmp("hostile");
    let port = free_port();
    // Every one of the 1000 chunks is answered: the stream is not closed for its rejections
    // (tests/hostile.rs covers that).
    let mut l = learner(port, &dir, &["--max-rejected-in-a-row", "100000"]);
    let _honest = actor(port, &dir, "honest");
    wait_until(60, "training to start", || metrics(&dir).len() >= 3);
    let ch = channel(port).await;
    let mut client = LearnerClient::new(ch.clone());
    let reg = client
        .register(register_req("hostile"))
        .await
        .unwrap()
        .into_inner();
    let version = weights(port).await.version;
    // 1000 chunks: absurd but finite values, malformed shapes, NaN, duplicates, and some
    // in-bounds but extreme ones that are accepted and must not break the update either.
    let mut chunks = Vec::new();
    for i in 0..1000u64 {
        let mut c = push_one_chunk(&reg.session, i, version);
        match i % 10 {
            0 => c.rewards[0] = 1e30,
            1 => c.obs[3] = -1e30,
            2 => c.logp[0] = 1e6,
            3 => c.actions[1] = 1e6,
            4 => c.agent_rewards[0] = -1e20,
            5 => {
                c.obs.truncate(10);
            }
            6 => c.state[0] = f32::NAN,
            7 => c.chunk_id = i.saturating_sub(1), // a duplicate of the previous id
            8 => {
                // In bounds (|r| ≤ 1000, logp ≥ −1000·A): accepted.
                c.rewards[0] = 999.0;
                c.agent_rewards[0] = -999.0;
                c.logp[0] = -1999.0;
            }
            // A learned high level's choice that is no box (push-one has 1 box: choices 0, 1).
            _ if i % 20 == 9 => {
                c.high = Some(pb::HighLevelSteps {
                    dim: 1,
                    rows: vec![0],
                    obs: vec![0.0],
                    actions: vec![99.0],
                    logp: vec![-0.5],
                    last_obs: vec![0.0],
                    forced: vec![],
                    rewards: vec![],
                    robot_rewards: vec![],
                    teacher: vec![],
                })
            }
            _ => c.last_obs[0] = 999.0,
        }
        chunks.push(c);
    }
    let mut acks = client
        .push_trajectories(tokio_stream::iter(chunks))
        .await
        .unwrap()
        .into_inner();
    let mut n = 0;
    let mut rejected = 0;
    let mut high_refused = 0;
    while let Some(a) = acks.message().await.unwrap() {
        n += 1;
        if !a.accepted {
            rejected += 1;
            assert!(!a.reason.is_empty());
            high_refused += usize::from(a.reason.contains("high.actions"));
        }
        // The out-of-range high-level choices are never trained (once the session has its
        // strikes, they are refused with the rest of its chunks).
        assert!(
            !(a.chunk_id % 20 == 9 && a.accepted),
            "chunk {} with a high-level choice of 99 was accepted",
            a.chunk_id
        );
        if n == 1000 {
            break;
        }
    }
    assert_eq!(n, 1000);
    eprintln!("{rejected} of 1000 hostile chunks rejected");
    assert!(rejected >= 850, "{rejected} rejected");
    assert!(
        high_refused > 0,
        "no chunk was refused for its high-level choice"
    );
    // Training goes on with the honest actor, the weights stay finite, health still serves.
    let rows = metrics(&dir).len();
    wait_until(60, "training to continue", || {
        metrics(&dir).len() >= rows + 5
    });
    let w = weights(port).await;
    assert!(w.version > version);
    assert!(all_finite(&w.safetensors), "weights went non-finite");
    let mut health = tonic_health::pb::health_client::HealthClient::new(ch);
    assert!(
        health
            .check(tonic_health::pb::HealthCheckRequest {
                service: "boxpush.v1.Learner".into()
            })
            .await
            .is_ok()
    );
    assert!(l.alive(), "the learner exited:\n{}", l.log_text());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_register_flood_and_idle_streams_keep_memory_flat() {
    let dir = tmp("flood");
    let port = free_port();
    let mut l = learner(port, &dir, &["--max-streams-per-peer", "100"]);
    let ch = channel(port).await;
    let flood = |n: usize, offset: usize| {
        let ch = ch.clone();
        async move {
            let mut tasks = Vec::new();
            for t in 0..8 {
                let ch = ch.clone();
                tasks.push(tokio::spawn(async move {
                    let mut c = LearnerClient::new(ch);
                    for i in (t..n).step_by(8) {
                        c.register(register_req(&format!("flood-{}", offset + i)))
                            .await
                            .unwrap();
                    }
                }));
            }
            for t in tasks {
                t.await.unwrap();
            }
        }
    };
    // Warm up the allocator and the connection, then measure 50 000 more.
    flood(2_000, 0).await;
    let pid = l.child.id();
    let before = rss_kb(pid);
    flood(50_000, 10_000).await;
    let after = rss_kb(pid);
    assert!(
        after < before + 20 * 1024,
        "RSS grew from {before} kB to {after} kB over 50 000 registers"
    );
    // Idle trajectory streams, 50 per connection: bounded by the learner's per-peer stream
    // cap (100 here), not by the peer.
    let mut held = Vec::new();
    let mut refused = 0;
    let mut conns = Vec::new();
    for _ in 0..6 {
        conns.push(channel(port).await);
    }
    for i in 0..300 {
        let (tx, rx) = tokio::sync::mpsc::channel::<pb::TrajectoryChunk>(1);
        let mut c = LearnerClient::new(conns[i / 50].clone());
        match c
            .push_trajectories(tokio_stream::wrappers::ReceiverStream::new(rx))
            .await
        {
            Ok(s) => held.push((tx, s)),
            Err(s) => {
                assert_eq!(s.code(), tonic::Code::ResourceExhausted, "{s}");
                refused += 1;
            }
        }
    }
    assert!(refused > 0, "300 idle streams were all accepted");
    let with_streams = rss_kb(pid);
    assert!(
        with_streams < after + 20 * 1024,
        "RSS grew from {after} kB to {with_streams} kB with idle streams"
    );
    assert!(l.alive());
}

#[test]
fn a_finished_run_ends_every_process_with_exit_code_zero() {
    let dir = tmp("finish");
    let port = free_port();
    let out = dir.join("learner.json");
    let mut l = learner_with_summary(port, &dir, &["--set", "run.total_timesteps=200000"]);
    let mut a0 = actor(port, &dir, "a0");
    let mut a1 = actor(port, &dir, "a1");
    let st = wait_exit(&mut l, 300).expect("the learner did not finish its budget");
    assert!(st.success(), "learner: {st}\n{}", l.log_text());
    for a in [&mut a0, &mut a1] {
        let st = wait_exit(a, 30).expect("an actor kept running after the run completed");
        assert!(st.success(), "actor: {st}\n{}", a.log_text());
        assert!(a.log_text().contains("the run is complete"));
    }
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert_eq!(summary["complete"], true);
    // Every acked step was trained.
    assert_eq!(
        summary["steps_accepted"].as_u64().unwrap(),
        summary["env_steps"].as_u64().unwrap(),
        "{summary}"
    );
    assert!(summary["env_steps"].as_u64().unwrap() >= 200_000);
}

#[test]
fn sigterm_trains_every_acked_step_before_the_final_checkpoint() {
    let dir = tmp("drain");
    let port = free_port();
    let out = dir.join("learner.json");
    let mut l = learner_with_summary(port, &dir, &[]);
    let _a0 = actor(port, &dir, "a0");
    let _a1 = actor(port, &dir, "a1");
    wait_until(60, "some updates", || metrics(&dir).len() >= 10);
    nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(l.child.id() as i32),
        nix::sys::signal::Signal::SIGTERM,
    )
    .unwrap();
    let st = wait_exit(&mut l, 30).expect("the learner did not stop on SIGTERM");
    assert!(st.success(), "{st}\n{}", l.log_text());
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert_eq!(summary["complete"], false);
    assert_eq!(
        summary["steps_accepted"].as_u64().unwrap(),
        summary["env_steps"].as_u64().unwrap(),
        "acked steps were lost: {summary}"
    );
    assert!(summary["checkpoint"].as_str().is_some());
}

/// `version=N` of every "applied new weights" line, in order.
fn versions(log: &str) -> Vec<u64> {
    log.lines()
        .filter(|l| l.contains("applied new weights"))
        .filter_map(|l| l.rsplit("version=").next()?.trim().parse().ok())
        .collect()
}

#[test]
fn a_resume_needs_no_flags_and_never_reuses_a_weight_version() {
    let dir = tmp("resume-flags");
    let port = free_port();
    let mut l = learner(port, &dir, &["--set", "run.checkpoint_interval=5"]);
    let a = actor(port, &dir, "a0");
    wait_until(60, "a checkpoint and more", || metrics(&dir).len() >= 12);
    l.kill9();
    let before = versions(&a.log_text());
    let last_before = *before.iter().max().unwrap();
    // Only the address and the run folder: scenario, sizes and the rest come from the run.
    let listen = format!("127.0.0.1:{port}");
    let run = dir.join("run");
    let l2 = spawn(
        &[
            "learner",
            "--listen",
            &listen,
            "--run-dir",
            run.to_str().unwrap(),
            "--resume",
            "--quiet",
        ],
        &dir.join("learner-resumed.log"),
    );
    wait_until(
        60,
        "the actor to get weights from the resumed learner",
        || versions(&a.log_text()).len() > before.len() + 3,
    );
    let all = versions(&a.log_text());
    // Versions only ever grow: the resumed learner starts past every version it published.
    assert!(
        all.windows(2).all(|w| w[1] > w[0]),
        "versions went back or repeated: {all:?}"
    );
    assert!(all[before.len()] > last_before);
    let rows = metrics(&dir);
    let updates: Vec<u64> = rows.iter().map(|r| r["update"].as_u64().unwrap()).collect();
    assert!(updates.windows(2).all(|w| w[1] == w[0] + 1), "{updates:?}");
    drop(l2);
    // A flag that changes the network's shapes is refused clearly.
    let bad = std::process::Command::new(env!("CARGO_BIN_EXE_boxpush"))
        .args([
            "learner",
            "--listen",
            &listen,
            "--run-dir",
            run.to_str().unwrap(),
            "--resume",
            "--scenario",
            "warehouse",
        ])
        .output()
        .unwrap();
    assert!(!bad.status.success());
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(err.contains("--scenario warehouse conflicts"), "{err}");
    // A safe override applies and is recorded.
    let ok = std::process::Command::new(env!("CARGO_BIN_EXE_boxpush"))
        .args([
            "config",
            "show",
            "--scenario",
            "push-one",
            "--set",
            "ppo.learning_rate=0.001",
            "--seed",
            "7",
        ])
        .output()
        .unwrap();
    assert!(ok.status.success());
    // `--seed K` is `--set seed=K`.
    let shown = String::from_utf8_lossy(&ok.stdout);
    assert!(shown.lines().any(|l| l == "seed = 7"), "{shown}");
}

#[test]
fn grpcurl_1_8_lists_and_describes_both_services() {
    let grpcurl = tool("grpcurl");
    let dir = tmp("reflection");
    let port = free_port();
    let _l = learner(port, &dir, &[]);
    let addr = format!("127.0.0.1:{port}");
    let mut listed = String::new();
    wait_until(30, "grpcurl list", || {
        let out = std::process::Command::new(&grpcurl)
            .args(["-plaintext", &addr, "list"])
            .output()
            .unwrap();
        listed = String::from_utf8_lossy(&out.stdout).to_string();
        out.status.success()
    });
    for s in [
        "boxpush.v1.Learner",
        "boxpush.v1.Policy",
        "grpc.health.v1.Health",
    ] {
        assert!(listed.contains(s), "{listed}");
    }
    for s in ["boxpush.v1.Learner", "boxpush.v1.Policy"] {
        let out = std::process::Command::new(&grpcurl)
            .args(["-plaintext", &addr, "describe", s])
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(out.status.success() && text.contains("rpc "), "{text}");
    }
}

#[test]
fn json_logs_and_unique_default_actor_ids() {
    let dir = tmp("logs");
    let port = free_port();
    let listen = format!("127.0.0.1:{port}");
    let run = dir.join("run");
    let mut args = vec![
        "--log-format",
        "json",
        "learner",
        "--listen",
        &listen,
        "--run-dir",
        run.to_str().unwrap(),
    ];
    args.extend_from_slice(FAST);
    let l = spawn(&args, &dir.join("learner.log"));
    let url = format!("http://127.0.0.1:{port}");
    // No --id: the default must differ between two actors on the same host.
    let _a = spawn(&["actor", "--learner", &url], &dir.join("a.log"));
    let _b = spawn(&["actor", "--learner", &url], &dir.join("b.log"));
    wait_until(60, "two registrations", || {
        l.log_text().matches("actor registered").count() >= 2
    });
    let log = l.log_text();
    let mut ids = Vec::new();
    for line in log.lines().filter(|l| l.starts_with('{')) {
        let v: serde_json::Value =
            serde_json::from_str(line).unwrap_or_else(|e| panic!("not JSON ({e}): {line}"));
        if v["fields"]["message"] == "actor registered" {
            ids.push(v["fields"]["actor"].as_str().unwrap().to_string());
        }
    }
    assert!(ids.len() >= 2 && ids[0] != ids[1], "{ids:?}");
    assert!(!ids[0].starts_with("actor-1"), "{ids:?}");
}
