//! The learner process's Prometheus series, and the `/metrics` exporter that every boxpush
//! process (learner, actor) serves with `--metrics-listen`.
//!
//! The crates record through the `metrics` facade (no-ops unless the process installed an
//! exporter). Names follow Prometheus conventions: a `boxpush_` prefix, `_total` on counters,
//! base units (seconds). The actor's own series are in `boxpush_actor::metrics`; this module
//! differs in holding the learner's series and the one exporter both use.

use std::net::SocketAddr;
use std::time::Duration;

use axum::Router;
use axum::http::header;
use axum::routing::get;
use boxpush_learner::train::UpdateReport;
use metrics_exporter_prometheus::{Matcher, PrometheusBuilder};

use crate::admission::RejectReason;
use crate::error::{Result, ServerError};

/// Env steps trained on (counter).
pub const ENV_STEPS: &str = "boxpush_env_steps_total";
/// Updates applied or refused (counter).
pub const UPDATES: &str = "boxpush_updates_total";
/// Updates refused for non-finite values (counter).
pub const UPDATES_REFUSED: &str = "boxpush_updates_refused_total";
/// Env steps per second of this process (gauge).
pub const SPS: &str = "boxpush_env_steps_per_second";
/// Weights version last published (gauge).
pub const POLICY_VERSION: &str = "boxpush_policy_version";
/// Policy lag of trained chunks, in versions (histogram).
pub const POLICY_LAG: &str = "boxpush_policy_lag_versions";
/// Chunks admitted and waiting in the training queue (gauge).
pub const QUEUE_DEPTH: &str = "boxpush_train_queue_depth";
/// Chunks admitted (counter).
pub const CHUNKS_ACCEPTED: &str = "boxpush_chunks_accepted_total";
/// Chunks refused, labelled by `reason` (counter).
pub const CHUNKS_REJECTED: &str = "boxpush_chunks_rejected_total";
/// Connections closed at once because the connection cap was reached (counter).
pub const CONNECTIONS_REFUSED: &str = "boxpush_connections_refused_total";
/// Messages refused because they would overdraw an in-flight memory budget (counter).
pub const INFLIGHT_REFUSED: &str = "boxpush_inflight_refused_total";
/// Live actor sessions (gauge).
pub const SESSIONS: &str = "boxpush_sessions";
/// The phases of one update, labelled by `phase` (histogram, seconds).
pub const PHASE: &str = "boxpush_update_phase_seconds";
/// Mean episode return over the stats window (gauge).
pub const EPISODE_RETURN: &str = "boxpush_episode_return";
/// Success rate over the stats window (gauge, 0..1).
pub const SUCCESS: &str = "boxpush_episode_success_ratio";
/// Fraction of boxes delivered over the stats window (gauge, 0..1).
pub const BOXES: &str = "boxpush_boxes_delivered_ratio";
/// Episodes finished (counter).
pub const EPISODES: &str = "boxpush_episodes_total";

/// The `phase` labels of [`PHASE`].
pub const PHASES: &[&str] = &[
    "rollout",
    "advantages",
    "forward",
    "backward",
    "optimizer_step",
    "ref_forward",
    "update_total",
];

/// Buckets for [`PHASE`] (seconds).
pub const PHASE_BUCKETS: &[f64] = &[
    0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0,
];
/// Buckets for [`POLICY_LAG`] (versions).
pub const LAG_BUCKETS: &[f64] = &[0.0, 1.0, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0, 32.0, 64.0];

/// Registers help texts and creates every series (each label value included) at zero, so a
/// scrape lists them all from the first second.
pub fn describe() {
    use metrics::{Unit, describe_counter, describe_gauge, describe_histogram};
    describe_counter!(ENV_STEPS, Unit::Count, "Env steps trained on");
    describe_counter!(UPDATES, Unit::Count, "PPO updates (applied or refused)");
    describe_counter!(
        UPDATES_REFUSED,
        Unit::Count,
        "Updates refused for non-finite values"
    );
    describe_gauge!(SPS, "Env steps per second of this process");
    describe_gauge!(POLICY_VERSION, "Weights version last published");
    describe_histogram!(
        POLICY_LAG,
        "Policy lag of trained chunks, in weight versions"
    );
    describe_gauge!(
        QUEUE_DEPTH,
        "Chunks admitted and waiting in the training queue"
    );
    describe_counter!(CHUNKS_ACCEPTED, Unit::Count, "Trajectory chunks admitted");
    describe_counter!(
        CHUNKS_REJECTED,
        Unit::Count,
        "Trajectory chunks refused, by reason"
    );
    describe_gauge!(SESSIONS, "Live actor sessions");
    describe_counter!(
        CONNECTIONS_REFUSED,
        Unit::Count,
        "Connections closed at once at the connection cap"
    );
    describe_counter!(
        INFLIGHT_REFUSED,
        Unit::Count,
        "Messages refused: they would overdraw the in-flight memory budget of their connection or of the server"
    );
    describe_histogram!(PHASE, Unit::Seconds, "Time of each phase of an update");
    describe_gauge!(EPISODE_RETURN, "Mean episode return over the stats window");
    describe_gauge!(SUCCESS, "Success rate over the stats window");
    describe_gauge!(BOXES, "Fraction of boxes delivered over the stats window");
    describe_counter!(EPISODES, Unit::Count, "Episodes finished");
    for c in [
        ENV_STEPS,
        UPDATES,
        UPDATES_REFUSED,
        CHUNKS_ACCEPTED,
        EPISODES,
        CONNECTIONS_REFUSED,
        INFLIGHT_REFUSED,
    ] {
        metrics::counter!(c).absolute(0);
    }
    for r in RejectReason::ALL {
        metrics::counter!(CHUNKS_REJECTED, "reason" => r.label()).absolute(0);
    }
    for g in [
        SPS,
        POLICY_VERSION,
        QUEUE_DEPTH,
        SESSIONS,
        EPISODE_RETURN,
        SUCCESS,
        BOXES,
    ] {
        metrics::gauge!(g).set(0.0);
    }
}

/// Records one update.
pub fn record_update(r: &UpdateReport<'_>) {
    metrics::counter!(ENV_STEPS).absolute(r.env_steps);
    metrics::counter!(UPDATES).absolute(r.updates);
    metrics::counter!(EPISODES).absolute(r.episodes);
    if r.refused {
        metrics::counter!(UPDATES_REFUSED).increment(1);
    }
    metrics::gauge!(SPS).set(r.sps);
    metrics::gauge!(POLICY_VERSION).set(r.version as f64);
    metrics::gauge!(EPISODE_RETURN).set(r.window.mean_return as f64);
    metrics::gauge!(SUCCESS).set(r.window.success_rate as f64);
    metrics::gauge!(BOXES).set(r.window.boxes_delivered_frac as f64);
    let t = r.times;
    for (phase, ms) in [
        ("rollout", r.rollout_ms),
        ("advantages", t.advantages),
        ("forward", t.forward),
        ("backward", t.backward),
        ("optimizer_step", t.optimizer_step),
        ("ref_forward", t.ref_forward),
        ("update_total", r.update_ms),
    ] {
        metrics::histogram!(PHASE, "phase" => phase).record(ms / 1e3);
    }
    let lag = metrics::histogram!(POLICY_LAG);
    for &l in r.lags {
        lag.record(l as f64);
    }
}

/// The learner's histograms and their buckets, for [`serve`].
pub const LEARNER_HISTOGRAMS: &[(&str, &[f64])] =
    &[(PHASE, PHASE_BUCKETS), (POLICY_LAG, LAG_BUCKETS)];

/// Installs the Prometheus recorder (with `histograms`' buckets), calls `describe` to create
/// the process's series, and serves `GET /metrics` on `addr` in the current tokio runtime.
/// Returns the bound address (port 0 picks one). Call once per process.
pub async fn serve(
    addr: SocketAddr,
    histograms: &[(&str, &[f64])],
    describe: fn(),
) -> Result<SocketAddr> {
    let mut b = PrometheusBuilder::new();
    for (name, bounds) in histograms {
        b = b
            .set_buckets_for_metric(Matcher::Full((*name).to_string()), bounds)
            .map_err(|e| ServerError::Metrics {
                what: format!("buckets of {name}"),
                reason: e.to_string(),
            })?;
    }
    let handle = b.install_recorder().map_err(|e| ServerError::Metrics {
        what: "installing the recorder".into(),
        reason: e.to_string(),
    })?;
    describe();
    let listener = tokio::net::TcpListener::bind(addr)
        .await
        .map_err(|source| ServerError::Listen {
            addr: addr.to_string(),
            source,
        })?;
    let bound = listener
        .local_addr()
        .map_err(|source| ServerError::Listen {
            addr: addr.to_string(),
            source,
        })?;
    let upkeep = handle.clone();
    tokio::spawn(async move {
        // Histogram samples wait in the recorder until a scrape; upkeep folds them in so an
        // unscraped process does not grow.
        let mut tick = tokio::time::interval(Duration::from_secs(5));
        loop {
            tick.tick().await;
            upkeep.run_upkeep();
        }
    });
    let app = Router::new().route(
        "/metrics",
        get(move || {
            let h = handle.clone();
            async move {
                (
                    [(
                        header::CONTENT_TYPE,
                        "text/plain; version=0.0.4; charset=utf-8",
                    )],
                    h.render(),
                )
            }
        }),
    );
    tokio::spawn(async move {
        if let Err(e) = axum::serve(listener, app).await {
            tracing::error!(error = %e, "metrics server stopped");
        }
    });
    tracing::info!(addr = %bound, "metrics on http://{bound}/metrics");
    Ok(bound)
}
