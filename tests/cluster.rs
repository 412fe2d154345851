//! End-to-end tests of the distributed system: real learner and actor processes on 127.0.0.1,
//! real gRPC, real faults (kill -9). TLS is in `tls.rs`, hostile peers and the life of a run in
//! `robustness.rs`.
#![allow(clippy::unwrap_used)]

mod common;

use boxpush_proto::pb;
use boxpush_proto::pb::learner_client::LearnerClient;
use boxpush_proto::pb::policy_client::PolicyClient;
use common::*;
use tonic::Code;

fn register_req(version: u32) -> pb::RegisterRequest {
    pb::RegisterRequest {
        protocol_version: version,
        actor_id: "test".into(),
        run_id: "r".into(),
        capabilities: vec![],
    }
}

/// A one-step chunk of push-one (obs 25, state 18, action 2) with the given session.
fn tiny_chunk(session: &str, id: u64, version: u64) -> pb::TrajectoryChunk {
    pb::TrajectoryChunk {
        session: session.into(),
        actor_id: "test".into(),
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
        agent_rewards: vec![],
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

async fn push(
    client: &mut LearnerClient<tonic::transport::Channel>,
    chunks: Vec<pb::TrajectoryChunk>,
) -> Result<Vec<pb::PushAck>, tonic::Status> {
    let n = chunks.len();
    let mut acks = client
        .push_trajectories(tokio_stream::iter(chunks))
        .await?
        .into_inner();
    let mut out = Vec::new();
    while out.len() < n {
        match acks.message().await? {
            Some(a) => out.push(a),
            None => break,
        }
    }
    Ok(out)
}

/// The learner's current weights, as a registered watcher (`WatchWeights` needs a session).
async fn first_weights(client: &mut LearnerClient<tonic::transport::Channel>) -> pb::Weights {
    let session = client
        .register(pb::RegisterRequest {
            protocol_version: boxpush_proto::PROTOCOL_VERSION,
            actor_id: "weights-reader".into(),
            run_id: "r".into(),
            capabilities: vec![],
        })
        .await
        .unwrap()
        .into_inner()
        .session;
    let mut s = client
        .watch_weights(pb::WatchWeightsRequest {
            session,
            after_version: 0,
        })
        .await
        .unwrap()
        .into_inner();
    s.message().await.unwrap().unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn happy_path_two_actors_policy_and_health() {
    let dir = tmp("happy");
    let port = free_port();
    let _l = learner(port, &dir, &[]);
    let a0 = actor(port, &dir, "a0");
    let a1 = actor(port, &dir, "a1");
    wait_until(90, "both actors to run version >= 3", || {
        applied_version(&a0.log_text()) >= 3 && applied_version(&a1.log_text()) >= 3
    });
    let ch = channel(port).await;
    // Health reports SERVING for the whole server and for both services.
    let mut health = tonic_health::pb::health_client::HealthClient::new(ch.clone());
    for service in ["", "boxpush.v1.Learner", "boxpush.v1.Policy"] {
        let r = health
            .check(tonic_health::pb::HealthCheckRequest {
                service: service.into(),
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(
            r.status,
            tonic_health::pb::health_check_response::ServingStatus::Serving as i32,
            "{service}"
        );
    }
    let mut policy = PolicyClient::new(ch.clone());
    let info = policy
        .get_policy_info(pb::PolicyInfoRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        (
            info.scenario.as_str(),
            info.agents,
            info.obs_dim,
            info.action_dim
        ),
        ("push-one", 1, 25, 2)
    );
    let r = policy
        .act(pb::ActRequest {
            obs: vec![0.1; 3 * 25],
            num_envs: 3,
            deterministic: true,
            seed: 0,
            plans: vec![],
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r.actions.len(), 3 * 2);
    assert!(r.actions.iter().all(|a| a.is_finite()));
    assert!(r.policy_version >= 3, "{}", r.policy_version);
    let err = policy
        .act(pb::ActRequest {
            obs: vec![0.1; 20],
            num_envs: 1,
            deterministic: true,
            seed: 0,
            plans: vec![],
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert!(
        err.message().contains("obs_dim=25") && err.message().contains("self.pos"),
        "{}",
        err.message()
    );
    // Weights are published before their update's metrics row is written (actors get them
    // sooner), so an actor can run version 3 a moment before the third row lands.
    wait_until(30, "three metrics rows", || metrics(&dir).len() >= 3);
    // Data from a policy more than max_policy_lag (4) versions old is rejected as stale.
    wait_until(60, "version 6", || applied_version(&a0.log_text()) >= 6);
    let mut client = LearnerClient::new(ch.clone());
    let reg = client
        .register(register_req(boxpush_proto::PROTOCOL_VERSION))
        .await
        .unwrap()
        .into_inner();
    let acks = push(&mut client, vec![tiny_chunk(&reg.session, 0, 0)])
        .await
        .unwrap();
    assert!(
        !acks[0].accepted && acks[0].reason.contains("stale"),
        "{:?}",
        acks[0]
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_input_is_rejected_and_the_model_untouched() {
    let dir = tmp("bad");
    let port = free_port();
    let mut l = learner(port, &dir, &[]);
    let ch = channel(port).await;
    let mut client = LearnerClient::new(ch.clone())
        .max_encoding_message_size(200 * 1024 * 1024)
        .max_decoding_message_size(64 * 1024 * 1024);
    let err = client.register(register_req(99)).await.unwrap_err();
    assert_eq!(err.code(), Code::FailedPrecondition);
    assert!(
        err.message().contains("99") && err.message().contains('1'),
        "{}",
        err.message()
    );
    let reg = client
        .register(register_req(boxpush_proto::PROTOCOL_VERSION))
        .await
        .unwrap()
        .into_inner();
    let before = first_weights(&mut client).await;

    let mut wrong_shape = tiny_chunk(&reg.session, 1, 0);
    wrong_shape.obs_dim = 20;
    wrong_shape.obs.truncate(20);
    wrong_shape.last_obs.truncate(20);
    let mut nan = tiny_chunk(&reg.session, 2, 0);
    nan.obs[4] = f32::NAN;
    let mut inf = tiny_chunk(&reg.session, 3, 0);
    inf.rewards[0] = f32::INFINITY;
    let unknown = tiny_chunk("no-such-session", 4, 0);
    let future = tiny_chunk(&reg.session, 5, 7);
    let mut short = tiny_chunk(&reg.session, 6, 0);
    short.actions.pop();
    let good = tiny_chunk(&reg.session, 7, 0);
    let dup = tiny_chunk(&reg.session, 7, 0);
    let acks = push(
        &mut client,
        vec![wrong_shape, nan, inf, unknown, future, short, good, dup],
    )
    .await
    .unwrap();
    let verdicts: Vec<(bool, &str)> = acks
        .iter()
        .map(|a| (a.accepted, a.reason.as_str()))
        .collect();
    assert_eq!(acks.len(), 8, "{verdicts:?}");
    assert!(verdicts[0].1.contains("shape mismatch"), "{verdicts:?}");
    assert!(verdicts[1].1.contains("not finite"), "{verdicts:?}");
    assert!(verdicts[2].1.contains("not finite"), "{verdicts:?}");
    assert!(
        verdicts[3].1.contains("unknown actor session"),
        "{verdicts:?}"
    );
    assert!(verdicts[4].1.contains("newer"), "{verdicts:?}");
    assert!(verdicts[5].1.contains("actions has"), "{verdicts:?}");
    assert!(verdicts[6].0, "{verdicts:?}");
    assert!(verdicts[7].1.contains("duplicate"), "{verdicts:?}");
    assert_eq!((acks[7].accepted_total, acks[7].rejected_total), (1, 7));

    // An oversized message: RESOURCE_EXHAUSTED, and the learner keeps serving.
    let mut huge = tiny_chunk(&reg.session, 8, 0);
    huge.obs = vec![0.5; 20 * 1024 * 1024];
    let err = push(&mut client, vec![huge]).await.unwrap_err();
    assert_eq!(err.code(), Code::ResourceExhausted, "{err}");
    let mut policy = PolicyClient::new(ch.clone()).max_encoding_message_size(200 * 1024 * 1024);
    let err = policy
        .act(pb::ActRequest {
            obs: vec![0.1; 25 * 1024 * 1024],
            num_envs: 1024 * 1024,
            deterministic: true,
            seed: 0,
            plans: vec![],
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::ResourceExhausted, "{err}");

    // ActStream answers each request exactly as Act does (sampled, so the seed is honoured),
    // in order; a bad request ends the stream with Act's status.
    let req = |obs: Vec<f32>, num_envs: u32, seed: u64| pb::ActRequest {
        obs,
        num_envs,
        deterministic: false,
        seed,
        plans: vec![],
    };
    let good: Vec<_> = (0..3u64)
        .map(|k| req(vec![0.1 * k as f32; 2 * 25], 2, k))
        .collect();
    let mut want = Vec::new();
    for r in &good {
        want.push(policy.act(r.clone()).await.unwrap().into_inner());
    }
    assert_ne!(want[1].actions, want[2].actions);
    let mut sent = good.clone();
    sent.push(req(vec![0.1; 20], 1, 0));
    sent.push(good[0].clone());
    let mut answers = policy
        .act_stream(tokio_stream::iter(sent))
        .await
        .unwrap()
        .into_inner();
    for w in &want {
        assert_eq!(answers.message().await.unwrap().as_ref(), Some(w));
    }
    let err = answers.message().await.unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert!(err.message().contains("obs_dim=25"), "{}", err.message());

    // Nothing reached the optimiser: same version, same bytes.
    let after = first_weights(&mut client).await;
    assert_eq!(
        (after.version, after.safetensors == before.safetensors),
        (before.version, true)
    );
    assert!(l.alive());
    assert!(
        client
            .register(register_req(boxpush_proto::PROTOCOL_VERSION))
            .await
            .is_ok()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_token_guards_every_rpc_but_health() {
    let dir = tmp("token");
    let port = free_port();
    let _l = learner(port, &dir, &["--token", "s3cret"]);
    let ch = channel(port).await;
    let err = LearnerClient::new(ch.clone())
        .register(register_req(1))
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::Unauthenticated);
    let err = PolicyClient::new(ch.clone())
        .get_policy_info(pb::PolicyInfoRequest {})
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::Unauthenticated);
    let err = PolicyClient::new(ch.clone())
        .act_stream(tokio_stream::iter(Vec::<pb::ActRequest>::new()))
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::Unauthenticated);
    let mut wrong = tonic::Request::new(register_req(1));
    wrong
        .metadata_mut()
        .insert("authorization", "Bearer nope".parse().unwrap());
    assert_eq!(
        LearnerClient::new(ch.clone())
            .register(wrong)
            .await
            .unwrap_err()
            .code(),
        Code::Unauthenticated
    );
    let mut ok = tonic::Request::new(register_req(1));
    ok.metadata_mut()
        .insert("authorization", "Bearer s3cret".parse().unwrap());
    assert!(LearnerClient::new(ch.clone()).register(ok).await.is_ok());
    // Reflection is behind the token too.
    let addr = format!("127.0.0.1:{port}");
    let list = |header: &[&str]| {
        std::process::Command::new(tool("grpcurl"))
            .arg("-plaintext")
            .args(header)
            .args([&addr, "list"])
            .output()
            .unwrap()
    };
    assert!(
        !list(&[]).status.success(),
        "reflection answered without the token"
    );
    let out = list(&["-H", "authorization: Bearer s3cret"]);
    assert!(
        String::from_utf8_lossy(&out.stdout).contains("boxpush.v1.Learner"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let mut health = tonic_health::pb::health_client::HealthClient::new(ch);
    assert!(
        health
            .check(tonic_health::pb::HealthCheckRequest {
                service: String::new()
            })
            .await
            .is_ok()
    );
}

#[test]
fn an_actor_killed_mid_stream_does_not_stop_training() {
    let dir = tmp("kill-actor");
    let port = free_port();
    let _l = learner(port, &dir, &[]);
    let mut a0 = actor(port, &dir, "a0");
    wait_until(60, "a few updates", || metrics(&dir).len() >= 3);
    a0.kill9();
    let at_kill = metrics(&dir).len();
    let a1 = actor(port, &dir, "a1");
    wait_until(60, "training to continue with the new actor", || {
        metrics(&dir).len() >= at_kill + 3
    });
    let log = a1.log_text();
    // The new actor got the then-current weights on registering.
    let registered: u64 = log
        .lines()
        .find(|l| l.contains("registered with learner"))
        .and_then(|l| l.rsplit("version=").next()?.trim().parse().ok())
        .unwrap();
    assert!(registered >= 2, "{log}");
}

#[test]
fn the_learner_killed_and_resumed_keeps_its_counter_and_actors_reconnect() {
    let dir = tmp("kill-learner");
    let port = free_port();
    let mut l = learner(port, &dir, &["--set", "run.checkpoint_interval=2"]);
    let mut a = actor(port, &dir, "a0");
    wait_until(60, "a checkpoint", || metrics(&dir).len() >= 5);
    l.kill9();
    let ckpts: Vec<u64> = std::fs::read_dir(dir.join("run/checkpoints"))
        .unwrap()
        .filter_map(|e| {
            let n = e.ok()?.file_name().into_string().ok()?;
            n.strip_suffix(".json")?
                .strip_prefix("update_")?
                .parse()
                .ok()
        })
        .collect();
    let last = *ckpts.iter().max().unwrap();
    let before_restart = metrics(&dir).len() as u64;
    assert!(before_restart >= last);
    std::thread::sleep(std::time::Duration::from_millis(500));
    assert!(a.alive(), "the actor must survive the learner's death");
    let _l2 = learner(
        port,
        &dir,
        &["--set", "run.checkpoint_interval=2", "--resume"],
    );
    wait_until(60, "training to resume", || {
        metrics(&dir).len() as u64 >= last + 4
    });
    assert!(a.alive());
    let rows = metrics(&dir);
    let updates: Vec<u64> = rows.iter().map(|r| r["update"].as_u64().unwrap()).collect();
    // One row per update, strictly increasing: updates lost with the old process were dropped
    // from the records and redone once, never counted twice.
    assert!(updates.windows(2).all(|w| w[1] == w[0] + 1), "{updates:?}");
    assert_eq!(updates[0], 1);
    let log = a.log_text();
    assert!(
        log.matches("registered with learner").count() >= 2,
        "actor did not reconnect:\n{log}"
    );
}

/// `train --actors 2` splits the envs between the actors and runs them in lockstep: every
/// update trains on chunks of the current policy (lag 0), as inline training does.
#[test]
fn a_local_cluster_trains_on_current_policy_data() {
    let lags = cluster_lags("lockstep", &[]);
    let mean = lags.iter().sum::<f64>() / lags.len() as f64;
    assert!(mean <= 0.25, "mean policy lag {mean} (lags {lags:?})");
}

/// GRPO's chunks hold whole episodes, and an episode that ends early leaves invalid slots: a
/// batch is still one chunk from each actor (counted in rollout slots, not valid steps), so
/// lockstep keeps the lag at 0. Counting valid steps made every such update wait for a third
/// chunk, which the actors sent only after their lockstep timeout, a version late.
#[test]
fn a_grouped_cluster_with_episodes_that_end_early_stays_in_lockstep() {
    let rows = cluster_metrics(
        "lockstep-grpo",
        &[
            "--algo",
            "grpo",
            "--set",
            "rollout.group_size=4",
            "--set",
            "env.max_steps=50",
            // Boxes start within reach of their goals: a random policy delivers some, and
            // those episodes end early.
            "--set",
            "env.goal_tolerance=1.5",
            "--set",
            "run.total_timesteps=18000",
        ],
    );
    // One rollout of the 8 envs is 8 × 50 = 400 slots: an update trains at most 400 valid
    // env steps (fewer when an episode ended early). A third chunk in a batch would push it
    // past 400.
    let steps: Vec<u64> = rows
        .iter()
        .map(|r| r["global_step"].as_u64().unwrap())
        .collect();
    let per_update: Vec<u64> = std::iter::once(steps[0])
        .chain(steps.windows(2).map(|w| w[1] - w[0]))
        .collect();
    assert!(
        per_update.iter().all(|s| *s <= 400),
        "an update trained more than one rollout: {per_update:?}"
    );
    assert!(
        per_update.iter().filter(|s| **s < 400).count() >= 5,
        "too few episodes ended early for the test to mean anything: {per_update:?}"
    );
    let lags: Vec<f64> = rows
        .iter()
        .skip(1)
        .map(|r| r["charts/policy_lag_mean"].as_f64().unwrap())
        .collect();
    let mean = lags.iter().sum::<f64>() / lags.len() as f64;
    assert!(mean <= 0.25, "mean policy lag {mean} (lags {lags:?})");
}

#[test]
fn a_local_cluster_replays_its_seed() {
    // Two runs of the same command train the same model: each actor's envs are seeded by the
    // run seed and its actor id, and a lockstep batch is in actor order, whichever chunk
    // arrived first. Everything but timing must match, row by row, up to the end of the
    // budget: there the learner trains whatever its queue still holds, which is timing (one
    // run in four under the other cluster tests' load had one update more).
    let timing = |k: &str| k.contains("SPS") || k.starts_with("time/") || k.contains("lag");
    let strip = |rows: Vec<serde_json::Value>| -> Vec<Vec<(String, serde_json::Value)>> {
        rows.into_iter()
            .map(|r| {
                r.as_object()
                    .unwrap()
                    .iter()
                    .filter(|(k, _)| !timing(k))
                    .map(|(k, v)| (k.clone(), v.clone()))
                    .collect()
            })
            .collect()
    };
    let a = strip(cluster_metrics("replay-a", &[]));
    let b = strip(cluster_metrics("replay-b", &[]));
    assert!(a.len() >= 40, "{} updates", a.len());
    assert!(
        a.len().abs_diff(b.len()) <= 1,
        "{} against {} updates",
        a.len(),
        b.len()
    );
    let replayed = a.len().min(b.len()) - 1;
    for (i, (x, y)) in a.iter().zip(&b).take(replayed).enumerate() {
        assert_eq!(x, y, "update {i} differs between two runs of one seed");
    }
}

#[test]
fn pipelined_lockstep_trains_on_data_one_version_old() {
    // `cluster.lockstep_lag=1`: actors collect the next chunk while the learner trains on the last, so
    // data is one version old, never more. The run's last update is the exception: at the end
    // of the budget the learner trains whatever its queue still holds (a chunk that arrived
    // behind the final batch is two versions old; seen once in CI as a closing 1.5).
    // The count is per actor, so when one actor's chunk overtakes the other's, one update
    // trains lags 0 and 1 and the next 1 and 2 (a 0.5 then a 1.5): seen in 2–3 of 10 runs, of
    // this build and the one before it. Under CI's load one run also settled with one actor at
    // lag 0 and the other at 1 (0.5 throughout). What must hold is that the lag does not
    // drift (the first version of this mode drifted to 3–4) and that collection overlaps
    // training for at least one actor.
    let lags = cluster_lags("lockstep-lag1", &["--set", "cluster.lockstep_lag=1"]);
    let mean = lags.iter().sum::<f64>() / lags.len() as f64;
    let steady = &lags[2.min(lags.len())..lags.len().saturating_sub(1)];
    let steady_mean = steady.iter().sum::<f64>() / steady.len().max(1) as f64;
    assert!(
        steady.iter().all(|l| *l <= 1.5) && steady_mean <= 1.05,
        "policy lag drifted above 1 (lags {lags:?})"
    );
    assert!(
        mean >= 0.4,
        "collection did not overlap training: lags {lags:?}"
    );
}

/// `charts/policy_lag_mean` of every update but the first of a small local push-one cluster.
fn cluster_lags(name: &str, extra: &[&str]) -> Vec<f64> {
    cluster_metrics(name, extra)
        .iter()
        .skip(1)
        .map(|r| r["charts/policy_lag_mean"].as_f64().unwrap())
        .collect()
}

/// metrics.jsonl rows of a small local push-one cluster (`extra` flags appended).
fn cluster_metrics(name: &str, extra: &[&str]) -> Vec<serde_json::Value> {
    let dir = tmp(name);
    let run = dir.join("run");
    let out = output_within(
        std::process::Command::new(env!("CARGO_BIN_EXE_boxpush"))
            .args([
                "train",
                "--actors",
                "2",
                "--quiet",
                "--run-dir",
                run.to_str().unwrap(),
                "--scenario",
                "push-one",
                "--set",
                "rollout.num_envs=8",
                "--set",
                "rollout.num_steps=32",
                "--set",
                "run.total_timesteps=12800",
            ])
            .args(extra)
            .env("RAYON_NUM_THREADS", "1"),
        300,
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let rows = metrics(&dir);
    assert!(rows.len() >= 40, "{} updates", rows.len());
    // Each update's batch is one 4-env chunk from each actor.
    rows
}

/// `bench grpc` reports every row it names, each one measured: `act` and `act_stream` at
/// 1/8/32 clients with and without batching, both at a quarter and a half of that load (open
/// loop), the stack's floor, the control plane and ingest
/// (a row without calls would be a broken client loop, not a figure).
#[test]
fn bench_grpc_measures_every_row_it_reports() {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_boxpush"))
        .args([
            "bench",
            "grpc",
            "--scenario",
            "push-one",
            "--seconds",
            "0.4",
        ])
        .arg("--json")
        .env_remove("BOXPUSH_TOKEN")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let measured = |r: &serde_json::Value| {
        r["n"].as_u64().unwrap() > 0
            && r["p99_us"].as_f64().unwrap() >= r["p50_us"].as_f64().unwrap()
            && r["p50_us"].as_f64().unwrap() > 0.0
    };
    for key in ["act", "act_stream"] {
        let rows = v[key].as_array().unwrap();
        let got: Vec<(u64, bool)> = rows
            .iter()
            .map(|r| {
                assert!(
                    measured(r) && r["qps"].as_f64().unwrap() > 0.0,
                    "{key}: {r}"
                );
                (
                    r["clients"].as_u64().unwrap(),
                    r["server_batching"].as_bool().unwrap(),
                )
            })
            .collect();
        let want = [1, 8, 32].map(|c| (c, false)).into_iter();
        let want: Vec<_> = want.chain([1, 8, 32].map(|c| (c, true))).collect();
        assert_eq!(got, want, "{key}");
    }
    // Below saturation: each RPC, with and without batching, at a quarter and a half of its
    // closed-loop QPS at 32 clients, offered on a schedule the clients kept.
    let open = v["open_loop"].as_array().unwrap();
    let got: Vec<(&str, bool, f64)> = open
        .iter()
        .map(|r| {
            assert!(measured(r) && r["clients"] == 32, "{r}");
            let (offered, qps) = (
                r["offered_qps"].as_f64().unwrap(),
                r["qps"].as_f64().unwrap(),
            );
            assert!(offered > 0.0 && qps > 0.25 * offered, "{r}");
            (
                r["rpc"].as_str().unwrap(),
                r["server_batching"].as_bool().unwrap(),
                r["load"].as_f64().unwrap(),
            )
        })
        .collect();
    let mut want = Vec::new();
    for batching in [false, true] {
        for rpc in ["Act", "ActStream"] {
            want.extend([(rpc, batching, 0.25), (rpc, batching, 0.5)]);
        }
    }
    assert_eq!(got, want);
    assert!(measured(&v["act_floor_32"]), "{}", v["act_floor_32"]);
    for k in ["register", "weights"] {
        assert_eq!(v["control"][k]["n"], 200, "{}", v["control"]);
        assert!(measured(&v["control"][k]), "{}", v["control"]);
    }
    let ingest = v["ingest"].as_array().unwrap();
    assert_eq!(ingest.len(), 3);
    assert!(
        ingest
            .iter()
            .all(|r| r["env_steps_per_s"].as_f64().unwrap() > 0.0),
        "{ingest:?}"
    );
}

/// The pids of a process's children (Linux).
fn children_of(pid: u32) -> Vec<u32> {
    std::fs::read_dir(format!("/proc/{pid}/task"))
        .unwrap()
        .filter_map(|t| std::fs::read_to_string(t.ok()?.path().join("children")).ok())
        .flat_map(|s| {
            s.split_whitespace()
                .filter_map(|p| p.parse().ok())
                .collect::<Vec<u32>>()
        })
        .collect()
}

/// True once a process has exited (gone, or a zombie nobody has reaped yet).
fn exited(pid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .map(|s| {
            s.rsplit(')')
                .next()
                .unwrap_or("")
                .trim_start()
                .starts_with('Z')
        })
        .unwrap_or(true)
}

/// `kill -9` of `train --actors` leaves nothing running: its learner and actors get SIGTERM
/// from the kernel, and the learner checkpoints on its way out, as it does on Ctrl-C.
#[test]
fn train_killed_with_sigkill_takes_its_learner_and_actors_with_it() {
    let dir = tmp("kill-train");
    let run = dir.join("run");
    let mut args = vec!["train", "--actors", "2", "--run-dir", run.to_str().unwrap()];
    args.extend_from_slice(FAST);
    let mut train = spawn(&args, &dir.join("train.log"));
    wait_until(60, "a few updates", || metrics(&dir).len() >= 3);
    let kids = children_of(train.child.id());
    assert_eq!(kids.len(), 3, "a learner and two actors: {kids:?}");
    train.kill9();
    wait_until(60, "the learner and actors to exit", || {
        kids.iter().all(|&k| exited(k))
    });
    let ckpts = std::fs::read_dir(run.join("checkpoints"))
        .map(|d| d.count())
        .unwrap_or(0);
    assert!(
        ckpts > 0,
        "the learner checkpoints on SIGTERM: {}",
        train.log_text()
    );
}
