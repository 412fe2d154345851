//! `--metrics-listen`: a learner and an actor serve `/metrics`, scraped while they train and
//! parsed by Prometheus' own parser (Python's `prometheus_client.parser`).
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::*;
use serde_json::Value;

/// Scrapes `url` with tests/python/scrape_metrics.py; panics if the text does not parse.
fn scrape(url: &str) -> Value {
    let script =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/scrape_metrics.py");
    let out = std::process::Command::new(tool("python"))
        .arg(&script)
        .arg(url)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "prometheus_client could not read {url}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

/// The family's type and samples; prometheus_client names a counter family without `_total`.
fn family<'a>(m: &'a Value, name: &str) -> (&'a str, &'a Vec<Value>) {
    let fams = &m["families"];
    let key = name.strip_suffix("_total").unwrap_or(name);
    let f = fams.get(key).unwrap_or_else(|| {
        let names: Vec<&String> = fams.as_object().unwrap().keys().collect();
        panic!("no family {name} in /metrics; have {names:?}")
    });
    (
        f["type"].as_str().unwrap(),
        f["samples"].as_array().unwrap(),
    )
}

/// The value of the sample named `name` whose labels include `labels`.
fn sample(m: &Value, family_name: &str, name: &str, labels: &[(&str, &str)]) -> f64 {
    let (_, samples) = family(m, family_name);
    samples
        .iter()
        .find(|s| {
            s[0] == name
                && labels
                    .iter()
                    .all(|(k, v)| s[1].get(*k).and_then(Value::as_str) == Some(*v))
        })
        .unwrap_or_else(|| panic!("no sample {name}{labels:?} in {family_name}: {samples:?}"))[2]
        .as_f64()
        .unwrap()
}

#[test]
fn learner_and_actor_serve_every_series_in_the_prometheus_text_format() {
    let dir = tmp("metrics");
    let port = free_port();
    let lm = free_port();
    let am = free_port();
    let lm_addr = format!("127.0.0.1:{lm}");
    let am_addr = format!("127.0.0.1:{am}");
    let _l = learner(port, &dir, &["--metrics-listen", &lm_addr]);
    let url = format!("http://127.0.0.1:{port}");
    let _a = spawn(
        &[
            "actor",
            "--learner",
            &url,
            "--id",
            "m1",
            "--metrics-listen",
            &am_addr,
        ],
        &dir.join("m1.log"),
    );
    wait_until(120, "a few updates", || metrics(&dir).len() >= 4);
    // Give the actor time to get an ack and a weights broadcast after those updates.
    std::thread::sleep(std::time::Duration::from_secs(2));

    let m = scrape(&format!("http://{lm_addr}/metrics"));
    assert!(
        m["_content_type"]
            .as_str()
            .unwrap()
            .starts_with("text/plain"),
        "{m}"
    );
    for (name, ty) in [
        ("boxpush_env_steps_total", "counter"),
        ("boxpush_updates_total", "counter"),
        ("boxpush_updates_refused_total", "counter"),
        ("boxpush_env_steps_per_second", "gauge"),
        ("boxpush_policy_version", "gauge"),
        ("boxpush_policy_lag_versions", "histogram"),
        ("boxpush_train_queue_depth", "gauge"),
        ("boxpush_chunks_accepted_total", "counter"),
        ("boxpush_chunks_rejected_total", "counter"),
        ("boxpush_sessions", "gauge"),
        ("boxpush_update_phase_seconds", "histogram"),
        ("boxpush_episode_return", "gauge"),
        ("boxpush_episode_success_ratio", "gauge"),
        ("boxpush_boxes_delivered_ratio", "gauge"),
        ("boxpush_episodes_total", "counter"),
    ] {
        assert_eq!(family(&m, name).0, ty, "type of {name}");
    }
    let steps = sample(
        &m,
        "boxpush_env_steps_total",
        "boxpush_env_steps_total",
        &[],
    );
    assert!(steps >= 4.0 * 128.0, "env steps {steps}");
    assert!(sample(&m, "boxpush_updates_total", "boxpush_updates_total", &[]) >= 4.0);
    assert!(sample(&m, "boxpush_policy_version", "boxpush_policy_version", &[]) >= 4.0);
    assert!(
        sample(
            &m,
            "boxpush_env_steps_per_second",
            "boxpush_env_steps_per_second",
            &[]
        ) > 0.0
    );
    assert_eq!(sample(&m, "boxpush_sessions", "boxpush_sessions", &[]), 1.0);
    assert!(
        sample(
            &m,
            "boxpush_chunks_accepted_total",
            "boxpush_chunks_accepted_total",
            &[]
        ) >= 4.0
    );
    for reason in ["stale", "malformed", "unknown_session", "struck", "bounds"] {
        // Every reason is exported from the start, so a rate() over it never has a gap.
        sample(
            &m,
            "boxpush_chunks_rejected_total",
            "boxpush_chunks_rejected_total",
            &[("reason", reason)],
        );
    }
    let lag_count = sample(
        &m,
        "boxpush_policy_lag_versions",
        "boxpush_policy_lag_versions_count",
        &[],
    );
    assert!(lag_count >= 4.0, "lag histogram count {lag_count}");
    sample(
        &m,
        "boxpush_policy_lag_versions",
        "boxpush_policy_lag_versions_bucket",
        &[("le", "+Inf")],
    );
    for phase in [
        "rollout",
        "advantages",
        "forward",
        "backward",
        "optimizer_step",
        "update_total",
    ] {
        let n = sample(
            &m,
            "boxpush_update_phase_seconds",
            "boxpush_update_phase_seconds_count",
            &[("phase", phase)],
        );
        assert!(n >= 4.0, "phase {phase}: {n} samples");
    }

    let a = scrape(&format!("http://{am_addr}/metrics"));
    for (name, ty) in [
        ("boxpush_actor_env_steps_total", "counter"),
        ("boxpush_actor_chunks_sent_total", "counter"),
        ("boxpush_actor_chunks_rejected_total", "counter"),
        ("boxpush_actor_ack_latency_seconds", "histogram"),
        ("boxpush_actor_reconnects_total", "counter"),
        ("boxpush_actor_policy_version", "gauge"),
    ] {
        assert_eq!(family(&a, name).0, ty, "type of {name}");
    }
    let sent = sample(
        &a,
        "boxpush_actor_chunks_sent_total",
        "boxpush_actor_chunks_sent_total",
        &[],
    );
    assert!(sent >= 4.0, "chunks sent {sent}");
    assert!(
        sample(
            &a,
            "boxpush_actor_env_steps_total",
            "boxpush_actor_env_steps_total",
            &[]
        ) >= 4.0 * 128.0
    );
    assert!(
        sample(
            &a,
            "boxpush_actor_policy_version",
            "boxpush_actor_policy_version",
            &[]
        ) >= 1.0
    );
    let acks = sample(
        &a,
        "boxpush_actor_ack_latency_seconds",
        "boxpush_actor_ack_latency_seconds_count",
        &[],
    );
    assert!(acks >= 1.0, "ack latency samples {acks}");
}

#[test]
fn train_with_actors_prints_where_metrics_are_served() {
    let dir = tmp("metrics-train");
    let run = dir.join("run");
    let out = output_within(
        std::process::Command::new(env!("CARGO_BIN_EXE_boxpush")).args([
            "train",
            "--actors",
            "1",
            "--metrics-listen",
            "127.0.0.1:0",
            "--run-dir",
            run.to_str().unwrap(),
            "--scenario",
            "push-one",
            "--set",
            "rollout.num_envs=4",
            "--set",
            "rollout.num_steps=32",
            "--set",
            "run.total_timesteps=1024",
        ]),
        300,
    );
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "{text}");
    let line = text
        .lines()
        .find(|l| l.starts_with("metrics:"))
        .unwrap_or_else(|| panic!("no metrics line in: {text}"));
    assert!(
        line.contains("learner http://127.0.0.1:") && line.contains("/metrics"),
        "{line}"
    );
    assert!(line.contains("actors"), "{line}");
}
