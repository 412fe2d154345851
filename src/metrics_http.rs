//! `--metrics-listen`: the Prometheus text format on `GET /metrics`, from the
//! `metrics-exporter-prometheus` recorder behind the `metrics` facade the crates record to.

use std::net::SocketAddr;
use std::time::Duration;

use anyhow::{Context, Result};
use axum::Router;
use axum::http::header;
use axum::routing::get;
use metrics_exporter_prometheus::{Matcher, PrometheusBuilder};

/// Which process's series to describe.
#[derive(Clone, Copy, Debug)]
pub enum Role {
    Learner,
    Actor,
}

/// Installs the recorder and serves `/metrics` on `addr` in the current tokio runtime; returns
/// the bound address (port 0 picks one). Call once per process.
pub async fn serve(addr: SocketAddr, role: Role) -> Result<SocketAddr> {
    let mut b = PrometheusBuilder::new();
    let buckets: &[(&str, &[f64])] = match role {
        Role::Learner => &[
            (
                boxpush_learner::telemetry::PHASE,
                boxpush_learner::telemetry::PHASE_BUCKETS,
            ),
            (
                boxpush_learner::telemetry::POLICY_LAG,
                boxpush_learner::telemetry::LAG_BUCKETS,
            ),
        ],
        Role::Actor => &[(
            boxpush_actor::telemetry::ACK_LATENCY,
            boxpush_actor::telemetry::ACK_BUCKETS,
        )],
    };
    for (name, bounds) in buckets {
        b = b
            .set_buckets_for_metric(Matcher::Full((*name).to_string()), bounds)
            .context("histogram buckets")?;
    }
    let handle = b
        .install_recorder()
        .context("installing the metrics recorder")?;
    match role {
        Role::Learner => boxpush_learner::telemetry::describe(),
        Role::Actor => boxpush_actor::telemetry::describe(),
    }
    let listener = tokio::net::TcpListener::bind(addr)
        .await
        .with_context(|| format!("--metrics-listen {addr}"))?;
    let bound = listener.local_addr()?;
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
