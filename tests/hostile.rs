//! The learner against traffic meant to exhaust it, over real processes on loopback, from
//! clients that know only the .proto (messages are written byte by byte here, not built with
//! boxpush's types):
//! - amplification: repeated fields of empty entries (episodes, bootstrap, capabilities, Act
//!   plans) and messages of every repeated field at the size limit, with the learner's peak
//!   RSS (VmHWM) read from /proc;
//! - messages announced large and sent slowly, against the in-flight budgets;
//! - 10 000 streams on one connection and squatting sessions while an honest actor trains;
//! - a Register flood at the session cap;
//! - streams of rejected chunks (closed, their actor cooled down);
//! - an Act queue flood, a huge `num_envs`, huge observations;
//! - forged episode summaries, which must not move the curriculum;
//! - the file modes of `certs` and of a training run.
//!
//! Every test ends with the learner alive and, where an honest actor runs, still training.
#![allow(clippy::unwrap_used)]

mod common;

use std::os::unix::fs::PermissionsExt;
use std::time::{Duration, Instant};

use boxpush_proto::pb;
use boxpush_proto::pb::learner_client::LearnerClient;
use bytes::{Buf, BufMut};
use common::*;
use tonic::codec::{Codec, DecodeBuf, Decoder, EncodeBuf, Encoder};
use tonic::{Code, Status};

// --- a client that sends bytes as they are ---------------------------------------------------

/// A codec that writes and reads message bytes unchanged.
#[derive(Clone, Default)]
struct Raw;
struct RawEnc;
struct RawDec;

impl Codec for Raw {
    type Encode = Vec<u8>;
    type Decode = Vec<u8>;
    type Encoder = RawEnc;
    type Decoder = RawDec;
    fn encoder(&mut self) -> RawEnc {
        RawEnc
    }
    fn decoder(&mut self) -> RawDec {
        RawDec
    }
}

impl Encoder for RawEnc {
    type Item = Vec<u8>;
    type Error = Status;
    fn encode(&mut self, item: Vec<u8>, buf: &mut EncodeBuf<'_>) -> Result<(), Status> {
        buf.put_slice(&item);
        Ok(())
    }
}

impl Decoder for RawDec {
    type Item = Vec<u8>;
    type Error = Status;
    fn decode(&mut self, buf: &mut DecodeBuf<'_>) -> Result<Option<Vec<u8>>, Status> {
        let mut v = vec![0; buf.remaining()];
        buf.copy_to_slice(&mut v);
        Ok(Some(v))
    }
}

async fn raw_unary(
    ch: &tonic::transport::Channel,
    path: &'static str,
    body: Vec<u8>,
) -> Result<Vec<u8>, Status> {
    let mut g = tonic::client::Grpc::new(ch.clone());
    g.ready()
        .await
        .map_err(|e| Status::unknown(e.to_string()))?;
    g.unary(
        tonic::Request::new(body),
        http::uri::PathAndQuery::from_static(path),
        Raw,
    )
    .await
    .map(tonic::Response::into_inner)
}

/// Sends one message on a PushTrajectories stream; the first ack, or the stream's error.
async fn raw_push(ch: &tonic::transport::Channel, body: Vec<u8>) -> Result<Vec<u8>, Status> {
    let mut g = tonic::client::Grpc::new(ch.clone());
    g.ready()
        .await
        .map_err(|e| Status::unknown(e.to_string()))?;
    let (tx, rx) = tokio::sync::mpsc::channel(1);
    tx.send(body).await.unwrap();
    let mut acks = g
        .streaming(
            tonic::Request::new(tokio_stream::wrappers::ReceiverStream::new(rx)),
            http::uri::PathAndQuery::from_static("/boxpush.v1.Learner/PushTrajectories"),
            Raw,
        )
        .await?
        .into_inner();
    let first = acks.message().await?;
    drop(tx);
    first.ok_or_else(|| Status::unknown("the stream ended without an ack"))
}

// Protobuf by hand.
fn varint(mut v: u64, out: &mut Vec<u8>) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

fn key(tag: u64, wire: u64, out: &mut Vec<u8>) {
    varint((tag << 3) | wire, out);
}

fn uint(tag: u64, v: u64, out: &mut Vec<u8>) {
    key(tag, 0, out);
    varint(v, out);
}

fn bytes_field(tag: u64, data: &[u8], out: &mut Vec<u8>) {
    key(tag, 2, out);
    varint(data.len() as u64, out);
    out.extend_from_slice(data);
}

/// `n` empty entries of repeated message or string field `tag` (a key and a zero length each).
fn empty_entries(tag: u64, n: usize, out: &mut Vec<u8>) {
    let mut one = Vec::new();
    key(tag, 2, &mut one);
    one.push(0);
    out.reserve(one.len() * n);
    for _ in 0..n {
        out.extend_from_slice(&one);
    }
}

/// A packed float field of `n` zeros.
fn packed_floats(tag: u64, n: usize, out: &mut Vec<u8>) {
    key(tag, 2, out);
    varint(4 * n as u64, out);
    out.resize(out.len() + 4 * n, 0);
}

/// The start of a one-step, one-env push-one TrajectoryChunk of `session`.
fn chunk_head(session: &str) -> Vec<u8> {
    let mut m = Vec::new();
    bytes_field(1, session.as_bytes(), &mut m);
    bytes_field(2, b"hostile", &mut m);
    uint(3, 1, &mut m);
    for (tag, v) in [(5, 1), (6, 1), (7, 1), (8, 25), (9, 18), (10, 2), (11, 1)] {
        uint(tag, v, &mut m);
    }
    m
}

fn register_bytes(id: &str) -> Vec<u8> {
    let mut m = Vec::new();
    uint(1, u64::from(boxpush_proto::PROTOCOL_VERSION), &mut m);
    bytes_field(2, id.as_bytes(), &mut m);
    bytes_field(3, b"r", &mut m);
    m
}

async fn session(ch: &tonic::transport::Channel, id: &str) -> String {
    LearnerClient::new(ch.clone())
        .register(register_req(id))
        .await
        .unwrap()
        .into_inner()
        .session
}

/// Peak resident set size of a process, in kB (Linux).
fn hwm_kb(pid: u32) -> u64 {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .unwrap_or_default()
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .unwrap_or(0)
}

/// Rows of metrics.jsonl keep coming: `n` more within a minute.
fn still_training(dir: &std::path::Path, n: usize) {
    let rows = metrics(dir).len();
    wait_until(90, "training to continue", || {
        metrics(dir).len() >= rows + n
    });
}

/// The current weights are finite (read as a registered watcher).
async fn weights_finite(ch: &tonic::transport::Channel) -> bool {
    let mut c = LearnerClient::new(ch.clone()).max_decoding_message_size(64 << 20);
    let s = session(ch, "weights-reader").await;
    let w = c
        .watch_weights(pb::WatchWeightsRequest {
            session: s,
            after_version: 0,
        })
        .await
        .unwrap()
        .into_inner()
        .message()
        .await
        .unwrap()
        .unwrap();
    let st = safetensors::SafeTensors::deserialize(&w.safetensors).unwrap();
    st.tensors().iter().all(|(_, t)| {
        t.data()
            .chunks_exact(4)
            .all(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]).is_finite())
    })
}

// --- amplification ----------------------------------------------------------------------------

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn no_message_decodes_to_more_than_four_times_its_size() {
    let dir = tmp("amplify");
    let port = free_port();
    let mut l = learner(port, &dir, &[]);
    let _honest = actor(port, &dir, "honest");
    wait_until(60, "training to start", || metrics(&dir).len() >= 3);
    let pid = l.child.id();
    let ch = channel(port).await;
    let s = session(&ch, "hostile").await;

    // The 15 MB messages of the issue: 5 000 000 empty entries each. The learner stays under
    // 100 MB at its peak (it was at 564 to 836 MB).
    let mut episodes = chunk_head(&s);
    empty_entries(23, 5_000_000, &mut episodes);
    let mut bootstrap = chunk_head(&s);
    empty_entries(20, 5_000_000, &mut bootstrap);
    let mut caps = register_bytes("caps");
    empty_entries(4, 5_000_000, &mut caps);
    for (what, e) in [
        ("episodes", raw_push(&ch, episodes).await.unwrap_err()),
        ("bootstrap", raw_push(&ch, bootstrap).await.unwrap_err()),
        (
            "capabilities",
            raw_unary(&ch, "/boxpush.v1.Learner/Register", caps)
                .await
                .unwrap_err(),
        ),
    ] {
        assert_eq!(e.code(), Code::ResourceExhausted, "{what}: {e}");
        let hwm = hwm_kb(pid);
        assert!(
            hwm < 100 * 1024,
            "5 000 000 empty {what}: peak RSS {hwm} kB"
        );
    }

    // Each repeated field at the size limit (48 MB of it; the limit is 64 MiB): the peak grows
    // by at most 4x the message.
    const WIRE: usize = 48 << 20;
    let base = hwm_kb(pid);
    let within = |what: &str| {
        let hwm = hwm_kb(pid);
        eprintln!("{what}: peak RSS {base} -> {hwm} kB");
        assert!(
            hwm <= base + 4 * (WIRE as u64) / 1024,
            "{what}: peak RSS {base} -> {hwm} kB for a {WIRE}-byte message"
        );
    };
    let ep = || {
        let mut m = chunk_head(&s);
        empty_entries(23, WIRE / 3, &mut m);
        m
    };
    let e = raw_push(&ch, ep()).await.unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted, "{e}");
    within("TrajectoryChunk.episodes");
    let mut m = chunk_head(&s);
    empty_entries(20, WIRE / 3, &mut m);
    let e = raw_push(&ch, m).await.unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted, "{e}");
    within("TrajectoryChunk.bootstrap");
    // Packed floats decode 1:1; the chunk's shape is wrong, so it is rejected after decoding.
    let mut m = chunk_head(&s);
    packed_floats(12, WIRE / 4, &mut m);
    let _ = raw_push(&ch, m).await;
    within("TrajectoryChunk.obs");
    // Nested: one episode whose `components` is 48 MB of floats, past the chunk's one slot
    // for an episode but a single entry.
    let mut ep1 = Vec::new();
    packed_floats(7, WIRE / 4, &mut ep1);
    let mut m = chunk_head(&s);
    bytes_field(23, &ep1, &mut m);
    let _ = raw_push(&ch, m).await;
    within("EpisodeSummary.components");
    let mut m = register_bytes("caps2");
    empty_entries(4, WIRE / 2, &mut m);
    let e = raw_unary(&ch, "/boxpush.v1.Learner/Register", m)
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted, "{e}");
    within("RegisterRequest.capabilities");
    // Act: one env and 24 million empty plans; then 48 MB of observations.
    let mut m = Vec::new();
    uint(2, 1, &mut m);
    empty_entries(5, WIRE / 2, &mut m);
    let e = raw_unary(&ch, "/boxpush.v1.Policy/Act", m)
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted, "{e}");
    within("ActRequest.plans");
    let mut m = Vec::new();
    packed_floats(1, WIRE / 4, &mut m);
    uint(2, 1, &mut m);
    let e = raw_unary(&ch, "/boxpush.v1.Policy/Act", m)
        .await
        .unwrap_err();
    assert_ne!(e.code(), Code::Ok);
    within("ActRequest.obs");

    // Alive, finite, training.
    assert!(l.alive(), "{}", l.log_text());
    still_training(&dir, 3);
    assert!(weights_finite(&ch).await);
}

// --- in-flight budgets ------------------------------------------------------------------------

/// Opens a gRPC call over raw HTTP/2 and sends a message header announcing `len` bytes and
/// `sent` of them; returns the call's grpc-status once the server answers (or `None` while it
/// waits), and the open stream to keep it alive.
async fn slow_message(
    h2: &mut h2::client::SendRequest<bytes::Bytes>,
    port: u16,
    path: &str,
    len: u32,
    sent: usize,
) -> (h2::client::ResponseFuture, h2::SendStream<bytes::Bytes>) {
    let req = http::Request::post(format!("http://127.0.0.1:{port}{path}"))
        .header("content-type", "application/grpc")
        .header("te", "trailers")
        .body(())
        .unwrap();
    let mut ready = h2.clone().ready().await.unwrap();
    let (resp, mut body) = ready.send_request(req, false).unwrap();
    let mut head = vec![0u8];
    head.extend_from_slice(&len.to_be_bytes());
    head.resize(5 + sent, 0);
    body.reserve_capacity(head.len());
    body.send_data(bytes::Bytes::from(head), false).unwrap();
    // Time for the server to read the header (and reserve), so that the order of the calls
    // is the order of their reservations.
    tokio::time::sleep(Duration::from_millis(500)).await;
    (resp, body)
}

/// The grpc-status of a response (headers of a trailers-only answer, or its trailers), or
/// `None` when none comes within `secs`.
async fn grpc_status(resp: h2::client::ResponseFuture, secs: u64) -> Option<i32> {
    let t = Duration::from_secs(secs);
    let r = tokio::time::timeout(t, resp).await.ok()?.ok()?;
    if let Some(v) = r.headers().get("grpc-status") {
        return v.to_str().ok()?.parse().ok();
    }
    let mut body = r.into_body();
    while let Some(d) = tokio::time::timeout(t, body.data()).await.ok()? {
        let _ = d;
    }
    let trailers = tokio::time::timeout(t, body.trailers())
        .await
        .ok()?
        .ok()??;
    trailers.get("grpc-status")?.to_str().ok()?.parse().ok()
}

async fn h2_connect(port: u16) -> h2::client::SendRequest<bytes::Bytes> {
    let tcp = tokio::net::TcpStream::connect(("127.0.0.1", port))
        .await
        .unwrap();
    let (send, conn) = h2::client::handshake(tcp).await.unwrap();
    tokio::spawn(async move {
        let _ = conn.await;
    });
    send
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn messages_still_arriving_are_bounded_per_connection_and_in_total() {
    let dir = tmp("inflight");
    let port = free_port();
    let mut l = learner(
        port,
        &dir,
        &[
            "--max-inflight-per-connection",
            "8000000",
            "--max-inflight",
            "12000000",
        ],
    );
    let _honest = actor(port, &dir, "honest");
    wait_until(60, "training to start", || metrics(&dir).len() >= 3);
    // Trajectory streams: a stream waits for its message as long as the session idle period
    // allows (a unary call would end at the unary timeout and give its bytes back).
    const PUSH: &str = "/boxpush.v1.Learner/PushTrajectories";
    let exhausted = Some(Code::ResourceExhausted as i32);
    // Connection A announces 5 MB and sends 1 kB of it: held.
    let mut a = h2_connect(port).await;
    let (ra1, ka1) = slow_message(&mut a, port, PUSH, 5_000_000, 1024).await;
    // A second 5 MB message on A would make A hold 10 MB: refused at once.
    let (ra2, _ka2) = slow_message(&mut a, port, PUSH, 5_000_000, 1024).await;
    assert_eq!(grpc_status(ra2, 20).await, exhausted);
    // Connection B holds 5 MB more (10 MB in all) ...
    let mut b = h2_connect(port).await;
    let (rb, kb) = slow_message(&mut b, port, PUSH, 5_000_000, 1024).await;
    // ... and connection C's 5 MB would pass the 12 MB total: refused.
    let mut c = h2_connect(port).await;
    let (rc, _kc) = slow_message(&mut c, port, PUSH, 5_000_000, 1024).await;
    assert_eq!(grpc_status(rc, 20).await, exhausted);
    // The held ones are still waiting for their bytes, and the honest actor trains.
    still_training(&dir, 3);
    drop((ra1, ka1, rb, kb, a, b));
    // Once they are gone, their bytes are free again: a 5 MB announcement on C is not refused
    // for the budget (it waits for its bytes).
    tokio::time::sleep(Duration::from_millis(500)).await;
    let (rc2, _kc2) = slow_message(&mut c, port, PUSH, 5_000_000, 1024).await;
    assert_eq!(
        grpc_status(rc2, 3).await,
        None,
        "a message within the budgets was answered before its bytes arrived"
    );
    assert!(l.alive(), "{}", l.log_text());
}

// --- streams and sessions ---------------------------------------------------------------------

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ten_thousand_streams_and_squatters_do_not_stop_an_honest_actor() {
    let dir = tmp("streams");
    let port = free_port();
    let mut l = learner(port, &dir, &[]);
    let honest = actor(port, &dir, "honest");
    wait_until(90, "the honest actor to run version 3", || {
        applied_version(&honest.log_text()) >= 3
    });
    let pid = l.child.id();
    let before = rss_kb(pid);
    // 10 000 PushTrajectories streams on one connection, each idle.
    let one = channel(port).await;
    let mut held = Vec::new();
    for _ in 0..10_000 {
        let (tx, rx) = tokio::sync::mpsc::channel::<pb::TrajectoryChunk>(1);
        let mut c = LearnerClient::new(one.clone());
        held.push((
            tx,
            tokio::spawn(async move {
                let r = c
                    .push_trajectories(tokio_stream::wrappers::ReceiverStream::new(rx))
                    .await;
                // Keep the stream open until the test ends.
                if let Ok(s) = r {
                    let mut s = s.into_inner();
                    while let Ok(Some(_)) = s.message().await {}
                }
            }),
        ));
    }
    // 1 000 squatting sessions: each registers and holds a weights stream it never reads
    // (50 per connection). Registers go over a connection of their own: the unread weights
    // fill a watching connection's flow-control window, which would hold back a Register's
    // answer on it.
    let mut squat = Vec::new();
    let (mut refused, mut ok) = (0, 0);
    let registers = channel(port).await;
    for k in 0..20 {
        let ch = channel(port).await;
        for i in 0..50 {
            let mut c = LearnerClient::new(ch.clone());
            let reg = LearnerClient::new(registers.clone())
                .register(register_req(&format!("squat-{k}-{i}")))
                .await;
            match reg {
                Ok(r) => {
                    ok += 1;
                    if let Ok(w) = c
                        .watch_weights(pb::WatchWeightsRequest {
                            session: r.into_inner().session,
                            after_version: 0,
                        })
                        .await
                    {
                        squat.push(w.into_inner());
                    }
                }
                Err(s) => {
                    assert_eq!(s.code(), Code::ResourceExhausted, "{s}");
                    refused += 1;
                }
            }
        }
    }
    assert!(
        refused > 0,
        "1 000 active sessions from one address were all let in ({ok})"
    );
    // The honest actor's policy keeps advancing, and memory stays flat.
    let v = applied_version(&honest.log_text());
    wait_until(90, "the honest actor to advance 3 more versions", || {
        applied_version(&honest.log_text()) >= v + 3
    });
    let after = rss_kb(pid);
    eprintln!(
        "10 000 streams and {ok} squatting sessions ({refused} refused): RSS {before} -> {after} kB, honest actor at version {}",
        applied_version(&honest.log_text())
    );
    assert!(
        after < before + 50 * 1024,
        "RSS grew from {before} kB to {after} kB"
    );
    let log = l.log_text();
    assert_eq!(
        log.lines()
            .filter(|x| x.contains("actor registered") && x.contains("honest"))
            .count(),
        1,
        "the honest actor lost its session"
    );
    assert!(l.alive(), "{}", l.log_text());
    drop(held);
    drop(squat);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_register_flood_at_the_session_cap_leaves_the_honest_actor_training() {
    let dir = tmp("flood-cap");
    let port = free_port();
    let mut l = learner(port, &dir, &["--max-sessions", "32"]);
    let honest = actor(port, &dir, "honest");
    wait_until(90, "the honest actor to run version 2", || {
        applied_version(&honest.log_text()) >= 2
    });
    let ch = channel(port).await;
    // 3 000 Registers that never send a chunk: they cycle through the idle slots.
    let mut tasks = Vec::new();
    for t in 0..8 {
        let ch = ch.clone();
        tasks.push(tokio::spawn(async move {
            let mut c = LearnerClient::new(ch);
            for i in (t..3000).step_by(8) {
                c.register(register_req(&format!("flood-{i}")))
                    .await
                    .unwrap();
            }
        }));
    }
    for t in tasks {
        t.await.unwrap();
    }
    // Fill the cap with active sessions (each watching weights): then a Register is refused
    // rather than evicting one.
    let mut watching = Vec::new();
    let mut refused = 0;
    for k in 0..40 {
        let mut c = LearnerClient::new(channel(port).await);
        match c.register(register_req(&format!("active-{k}"))).await {
            Ok(r) => {
                let w = c
                    .watch_weights(pb::WatchWeightsRequest {
                        session: r.into_inner().session,
                        after_version: 0,
                    })
                    .await
                    .unwrap();
                watching.push(w.into_inner());
            }
            Err(s) => {
                assert_eq!(s.code(), Code::ResourceExhausted, "{s}");
                refused += 1;
            }
        }
    }
    assert!(
        refused >= 8,
        "only {refused} of 40 Registers refused at a cap of 32"
    );
    let v = applied_version(&honest.log_text());
    wait_until(90, "the honest actor to advance", || {
        applied_version(&honest.log_text()) >= v + 3
    });
    assert_eq!(
        l.log_text()
            .lines()
            .filter(|x| x.contains("actor registered") && x.contains("honest"))
            .count(),
        1,
        "the flood evicted the honest actor's session"
    );
    assert!(l.alive());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stream_of_rejected_chunks_is_closed_and_its_actor_cooled_down() {
    let dir = tmp("cooldown");
    let port = free_port();
    let mut l = learner(
        port,
        &dir,
        &[
            "--max-rejected-in-a-row",
            "5",
            "--cooldown",
            "30",
            "--session-idle",
            "3",
            "--max-policy-lag",
            "1000000",
        ],
    );
    let _honest = actor(port, &dir, "honest");
    wait_until(60, "training to start", || metrics(&dir).len() >= 3);
    let ch = channel(port).await;
    let s = session(&ch, "bad").await;
    // Ten malformed chunks (an obs array of the wrong length): five rejections, then the
    // stream is closed with RESOURCE_EXHAUSTED.
    let chunks: Vec<pb::TrajectoryChunk> = (0..10)
        .map(|i| pb::TrajectoryChunk {
            session: s.clone(),
            actor_id: "bad".into(),
            chunk_id: i,
            steps: 1,
            envs: 1,
            agents: 1,
            obs_dim: 25,
            state_dim: 18,
            action_dim: 2,
            group_size: 1,
            obs: vec![0.0; 3],
            ..Default::default()
        })
        .collect();
    let mut acks = LearnerClient::new(ch.clone())
        .push_trajectories(tokio_stream::iter(chunks))
        .await
        .unwrap()
        .into_inner();
    let mut rejected = 0;
    let end = loop {
        match acks.message().await {
            Ok(Some(a)) => {
                assert!(!a.accepted);
                rejected += 1;
            }
            Ok(None) => panic!("the stream ended without an error"),
            Err(e) => break e,
        }
    };
    assert_eq!(rejected, 5);
    assert_eq!(end.code(), Code::ResourceExhausted, "{end}");
    // The actor is refused for the cool-down, under a new Register too.
    let e = LearnerClient::new(ch.clone())
        .register(register_req("bad"))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted);
    assert!(e.message().contains("refused for another"), "{e}");
    // A squatter that sends one rejected chunk a second does not keep its stream open: a
    // stream lives on accepted chunks, and is closed after the idle period (3 s here).
    let s2 = session(&ch, "squatter").await;
    let (tx, rx) = tokio::sync::mpsc::channel(1);
    let mut acks = LearnerClient::new(ch.clone())
        .push_trajectories(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    let start = Instant::now();
    let feeder = tokio::spawn(async move {
        for i in 0..20u64 {
            let c = pb::TrajectoryChunk {
                session: s2.clone(),
                chunk_id: i,
                ..Default::default()
            };
            if tx.send(c).await.is_err() {
                break;
            }
            tokio::time::sleep(Duration::from_millis(1200)).await;
        }
    });
    let end = loop {
        match acks.message().await {
            Ok(Some(_)) => {}
            Ok(None) => panic!("the stream ended without an error"),
            Err(e) => break e,
        }
    };
    assert_eq!(end.code(), Code::DeadlineExceeded, "{end}");
    assert!(start.elapsed() < Duration::from_secs(10));
    feeder.abort();
    still_training(&dir, 3);
    assert!(l.alive());
}

// --- the policy service -----------------------------------------------------------------------

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn act_floods_huge_num_envs_and_huge_observations_are_refused() {
    use boxpush_proto::pb::policy_client::PolicyClient;
    let dir = tmp("act-flood");
    let port = free_port();
    let mut l = learner(port, &dir, &["--max-act-queue", "2"]);
    let _honest = actor(port, &dir, "honest");
    wait_until(60, "training to start", || metrics(&dir).len() >= 2);
    let ch = channel(port).await;
    let act = |n: u32, v: f32| pb::ActRequest {
        obs: vec![v; 25 * n as usize],
        num_envs: n,
        deterministic: true,
        seed: 0,
        plans: vec![],
    };
    // A huge num_envs with no observations: refused by the cap, nothing allocated for it.
    let e = PolicyClient::new(ch.clone())
        .act(pb::ActRequest {
            num_envs: 4_000_000_000,
            ..act(0, 0.0)
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted, "{e}");
    // Finite but huge observations.
    let e = PolicyClient::new(ch.clone())
        .act(act(1, 1e30))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument, "{e}");
    // 300 concurrent requests of 4096 envs against a queue of 2: some wait, the rest are told
    // RESOURCE_EXHAUSTED at once.
    let mut tasks = Vec::new();
    for k in 0..6 {
        let ch = channel(port).await;
        for _ in 0..50 {
            let mut c = PolicyClient::new(ch.clone());
            let req = act(4096, 0.1 * k as f32);
            tasks.push(tokio::spawn(async move { c.act(req).await.map(|_| ()) }));
        }
    }
    let (mut served, mut full) = (0, 0);
    for t in tasks {
        match t.await.unwrap() {
            Ok(()) => served += 1,
            Err(s) if s.code() == Code::ResourceExhausted => full += 1,
            Err(s) => panic!("{s}"),
        }
    }
    assert!(served > 0 && full > 0, "served {served}, refused {full}");
    // The service answers normally afterwards, and training went on.
    let r = PolicyClient::new(ch.clone())
        .act(act(2, 0.1))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r.actions.len(), 2 * 2);
    still_training(&dir, 2);
    assert!(l.alive());
}

// --- forged episode summaries -----------------------------------------------------------------

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn forged_episode_summaries_do_not_move_the_curriculum() {
    let dir = tmp("forged");
    let cur = dir.join("curriculum.toml");
    std::fs::write(
        &cur,
        "[[curriculum]]\nname = \"near\"\nset = [\"min_goal_distance=0.3\"]\nadvance_at = 0.9\n",
    )
    .unwrap();
    let port = free_port();
    let mut l = learner(
        port,
        &dir,
        &[
            "--config",
            cur.to_str().unwrap(),
            "--max-policy-lag",
            "1000000",
        ],
    );
    let ch = channel(port).await;
    let s = session(&ch, "forger").await;
    // Only the forger sends data: valid one-step chunks, each with an episode that claims
    // every box delivered.
    let (tx, rx) = tokio::sync::mpsc::channel(64);
    let mut acks = LearnerClient::new(ch.clone())
        .push_trajectories(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    let feeder = tokio::spawn(async move {
        for i in 0..100_000u64 {
            let c = pb::TrajectoryChunk {
                actor_id: "forger".into(),
                policy_version: 1,
                actions: vec![0.0, 0.0],
                rewards: vec![0.0],
                agent_rewards: vec![0.0],
                terminated: vec![true],
                last_obs: vec![0.1; 25],
                episodes: vec![pb::EpisodeSummary {
                    env: 0,
                    group: 0,
                    ret: 10.0,
                    length: 1,
                    success: true,
                    delivered_frac: 1.0,
                    components: vec![],
                    large_frac: 1.0,
                    small_frac: 1.0,
                }],
                ..push_one_chunk(&s, i, 1)
            };
            if tx.send(c).await.is_err() {
                break;
            }
        }
    });
    let mut accepted = 0;
    let acker = tokio::spawn(async move {
        while let Ok(Some(a)) = acks.message().await {
            accepted += usize::from(a.accepted);
        }
        accepted
    });
    // Past two curriculum evals (every 10 updates).
    wait_until(240, "25 updates of forged data", || {
        metrics(&dir).len() >= 25
    });
    feeder.abort();
    let rows = metrics(&dir);
    let last = rows.last().unwrap();
    // The forged statistics are what the learner reports of its actors' episodes ...
    assert_eq!(last["charts/boxes_delivered"].as_f64(), Some(1.0), "{last}");
    // ... but the curriculum advances on the learner's own eval, which delivers nothing.
    assert!(
        rows.iter().all(|r| r["curriculum/stage"] == 0),
        "forged summaries moved the curriculum"
    );
    acker.abort();
    // A chunk with more episodes than its steps x envs slots is refused before decoding.
    let s = session(&ch, "forger2").await;
    let mut m = chunk_head(&s);
    for _ in 0..3 {
        bytes_field(23, &[], &mut m);
    }
    let e = raw_push(&ch, m).await.unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted, "{e}");
    assert!(e.message().contains("episodes"), "{e}");
    assert!(l.alive(), "{}", l.log_text());
}

// --- files and keys ---------------------------------------------------------------------------

fn mode(p: &std::path::Path) -> u32 {
    std::fs::metadata(p).unwrap().permissions().mode() & 0o777
}

#[test]
fn keys_checkpoints_and_run_folders_are_private() {
    let dir = tmp("modes");
    let certs = dir.join("certs");
    for extra in [&[][..], &["--force"][..]] {
        let mut args = vec![
            "certs",
            "--hosts",
            "localhost",
            "--client",
            "actor-0",
            "--out",
        ];
        let out = certs.display().to_string();
        args.push(&out);
        args.extend_from_slice(extra);
        boxpush_ok(&args);
    }
    let mut keys = 0;
    for e in std::fs::read_dir(&certs).unwrap() {
        let p = e.unwrap().path();
        if p.to_string_lossy().ends_with("-key.pem") {
            keys += 1;
            assert_eq!(mode(&p), 0o600, "{}", p.display());
        }
    }
    assert!(keys >= 3, "{keys} keys");
    // The CA may sign leaf certificates only.
    let text = std::process::Command::new("openssl")
        .args(["x509", "-noout", "-text", "-in"])
        .arg(certs.join("ca.pem"))
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&text.stdout);
    assert!(
        text.contains("CA:TRUE, pathlen:0"),
        "no path-length constraint:\n{text}"
    );
    // A training run's folder and files.
    let run = dir.join("run");
    train_push_one(&run, 512, 2, &[]);
    assert_eq!(mode(&run), 0o700);
    let mut files = 0;
    let mut stack = vec![run.clone()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                assert_eq!(mode(&p), 0o700, "{}", p.display());
                stack.push(p);
            } else {
                assert_eq!(mode(&p), 0o600, "{}", p.display());
                files += 1;
            }
        }
    }
    assert!(files >= 4, "{files} files");
}
