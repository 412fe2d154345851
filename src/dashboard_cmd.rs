//! `boxpush dashboard`: a live web page over a folder of runs (axum). Everything the page needs
//! is served by this binary (no CDN): the page polls small JSON endpoints that return only the
//! rows appended since its last poll, so curves grow while a run trains.
//!
//! - `GET /`: the page;
//! - `GET /api/runs`: every run folder under `--runs` (a folder holding `config.json`, up to
//!   three levels deep, so study cells are found too) with its config and the keys it overrides
//!   against its scenario's and algorithm's preset;
//! - `GET /api/metrics?run=R&from=B`, `GET /api/timings?run=R&from=B`: the rows of
//!   metrics.jsonl / timings.jsonl after byte offset B (the previous answer's `next`);
//! - `GET /api/replay?run=R&seed=S`: an animated SVG of one deterministic episode of the run's
//!   latest checkpoint, drawn by the simulator's renderer.

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::path::{Component, Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, Result};
use axum::Router;
use axum::extract::{Query, State};
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use clap::Args;
use serde::Deserialize;
use serde_json::{Value, json};

/// `boxpush dashboard`.
#[derive(Args, Debug)]
pub struct DashboardArgs {
    /// Folder of run folders (for example runs/).
    #[arg(long, default_value = "runs")]
    pub runs: PathBuf,
    /// Address to serve on.
    #[arg(long, default_value = "127.0.0.1:8080")]
    pub listen: SocketAddr,
}

const PAGE: &str = include_str!("dashboard.html");

struct App {
    root: PathBuf,
}

/// Runs `boxpush dashboard` until interrupted.
pub fn dashboard(a: DashboardArgs) -> Result<()> {
    if !a.runs.is_dir() {
        anyhow::bail!("--runs {}: not a folder", a.runs.display());
    }
    let app = Arc::new(App { root: a.runs });
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    rt.block_on(async move {
        let listener = tokio::net::TcpListener::bind(a.listen)
            .await
            .with_context(|| format!("--listen {}", a.listen))?;
        let addr = listener.local_addr()?;
        println!(
            "dashboard: http://{addr}/ (runs under {})",
            app.root.display()
        );
        let router = Router::new()
            .route(
                "/",
                get(|| async { ([(header::CONTENT_TYPE, "text/html; charset=utf-8")], PAGE) }),
            )
            .route("/favicon.ico", get(|| async { StatusCode::NO_CONTENT }))
            .route("/api/runs", get(runs))
            .route("/api/metrics", get(metrics))
            .route("/api/timings", get(timings))
            .route("/api/replay", get(replay))
            .with_state(app);
        axum::serve(listener, router)
            .with_graceful_shutdown(async {
                let _ = tokio::signal::ctrl_c().await;
            })
            .await?;
        Ok(())
    })
}

fn bad(code: StatusCode, msg: impl Into<String>) -> Response {
    (code, axum::Json(json!({ "error": msg.into() }))).into_response()
}

/// A run name from the page, resolved under the root: relative, no `..`, holding config.json.
fn run_dir(app: &App, name: &str) -> std::result::Result<PathBuf, Response> {
    let rel = Path::new(name);
    if name.is_empty() || !rel.components().all(|c| matches!(c, Component::Normal(_))) {
        return Err(bad(
            StatusCode::BAD_REQUEST,
            format!("bad run name {name:?}"),
        ));
    }
    let dir = app.root.join(rel);
    if !dir.join("config.json").is_file() {
        return Err(bad(StatusCode::NOT_FOUND, format!("no run {name:?}")));
    }
    Ok(dir)
}

fn find_runs(dir: &Path, depth: usize, out: &mut Vec<PathBuf>) {
    if dir.join("config.json").is_file() {
        out.push(dir.to_path_buf());
        return;
    }
    if depth == 0 {
        return;
    }
    let Ok(rd) = std::fs::read_dir(dir) else {
        return;
    };
    let mut subs: Vec<PathBuf> = rd
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.is_dir())
        .collect();
    subs.sort();
    for s in subs {
        find_runs(&s, depth - 1, out);
    }
}

/// `a.b.c` → value for every leaf of a JSON tree.
fn flatten(prefix: &str, v: &Value, out: &mut BTreeMap<String, Value>) {
    match v {
        Value::Object(m) => {
            for (k, x) in m {
                let key = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                flatten(&key, x, out);
            }
        }
        _ => {
            out.insert(prefix.to_string(), v.clone());
        }
    }
}

/// The keys where a run's config differs from its preset (seed and budget included).
pub fn overrides(cfg: &Value) -> BTreeMap<String, Value> {
    let scenario = cfg["scenario"].as_str().unwrap_or_default();
    let algo = cfg["algo"]
        .as_str()
        .and_then(|a| a.parse::<boxpush_learner::algo::Algo>().ok());
    let preset = algo
        .and_then(|a| boxpush_learner::config::TrainConfig::preset(scenario, a).ok())
        .and_then(|p| serde_json::to_value(p).ok())
        .unwrap_or(Value::Null);
    let (mut a, mut b) = (BTreeMap::new(), BTreeMap::new());
    flatten("", cfg, &mut a);
    flatten("", &preset, &mut b);
    a.into_iter()
        .filter(|(k, v)| match (b.get(k), v) {
            (Some(Value::Number(x)), Value::Number(y)) => {
                // f32 fields round-trip through f64 with noise; compare at f32 precision.
                (x.as_f64().unwrap_or(0.0) as f32) != (y.as_f64().unwrap_or(0.0) as f32)
            }
            (Some(p), v) => p != v,
            (None, _) => true,
        })
        .collect()
}

async fn runs(State(app): State<Arc<App>>) -> Response {
    let mut dirs = Vec::new();
    find_runs(&app.root, 3, &mut dirs);
    let list: Vec<Value> = dirs
        .iter()
        .filter_map(|d| {
            let name = d.strip_prefix(&app.root).ok()?.to_str()?.to_string();
            let text = std::fs::read_to_string(d.join("config.json")).ok()?;
            let v: Value = serde_json::from_str(&text).ok()?;
            // Through the typed config, so a run recorded with the old flat keys reads as
            // a new one.
            let cfg = boxpush_learner::config::TrainConfig::from_saved(v)
                .ok()
                .and_then(|c| serde_json::to_value(c).ok())?;
            let checkpoints = std::fs::read_dir(d.join("checkpoints")).map_or(0, |r| {
                r.flatten()
                    .filter(|e| e.path().extension().is_some_and(|x| x == "safetensors"))
                    .count()
            });
            Some(json!({
                "name": name,
                "scenario": cfg["scenario"],
                "algo": cfg["algo"],
                "dist": cfg["model"]["dist"],
                "seed": cfg["seed"],
                "hierarchy": cfg["hierarchy"]["kind"],
                "overrides": overrides(&cfg),
                "checkpoints": checkpoints,
            }))
        })
        .collect();
    axum::Json(json!({ "runs": list })).into_response()
}

#[derive(Deserialize)]
struct RowsQuery {
    run: String,
    /// Byte offset: the `next` of the previous answer.
    #[serde(default)]
    from: u64,
}

/// The complete rows of a JSONL file after byte offset `from`, and the offset to ask for next
/// (a half-written last line waits for the next poll). Each poll reads only what was appended.
/// A file shorter than `from` was rewritten (a resumed run trims its rows): it is read from the
/// start and the answer says `reset`, so the page drops what it had.
fn rows_from(path: &Path, from: u64) -> Value {
    use std::io::{Read, Seek, SeekFrom};
    let Ok(mut f) = std::fs::File::open(path) else {
        return json!({ "next": 0, "reset": from > 0, "rows": [] });
    };
    let len = f.metadata().map_or(0, |m| m.len());
    let reset = from > len;
    let start = if reset { 0 } else { from };
    let mut buf = Vec::new();
    if f.seek(SeekFrom::Start(start)).is_err() || f.read_to_end(&mut buf).is_err() {
        return json!({ "next": from, "reset": false, "rows": [] });
    }
    let complete = buf.iter().rposition(|&b| b == b'\n').map_or(0, |i| i + 1);
    let rows: Vec<Value> = String::from_utf8_lossy(&buf[..complete])
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| serde_json::from_str(l).unwrap_or(Value::Null))
        .collect();
    json!({ "next": start + complete as u64, "reset": reset, "rows": rows })
}

async fn metrics(State(app): State<Arc<App>>, Query(q): Query<RowsQuery>) -> Response {
    match run_dir(&app, &q.run) {
        Ok(d) => axum::Json(rows_from(&d.join("metrics.jsonl"), q.from)).into_response(),
        Err(r) => r,
    }
}

async fn timings(State(app): State<Arc<App>>, Query(q): Query<RowsQuery>) -> Response {
    match run_dir(&app, &q.run) {
        Ok(d) => axum::Json(rows_from(&d.join("timings.jsonl"), q.from)).into_response(),
        Err(r) => r,
    }
}

#[derive(Deserialize)]
struct ReplayQuery {
    run: String,
    #[serde(default)]
    seed: u64,
}

async fn replay(State(app): State<Arc<App>>, Query(q): Query<ReplayQuery>) -> Response {
    let dir = match run_dir(&app, &q.run) {
        Ok(d) => d,
        Err(r) => return r,
    };
    let seed = q.seed;
    let made = tokio::task::spawn_blocking(move || -> Result<String> {
        let (scenario, mut p) =
            boxpush_learner::eval::load_policy(&dir, &[] as &[String], seed, true)?;
        let rec = boxpush_sim::render::record(scenario, &mut p, seed)?;
        Ok(boxpush_sim::render::to_svg(&rec))
    })
    .await;
    match made {
        Ok(Ok(svg)) => ([(header::CONTENT_TYPE, "image/svg+xml")], svg).into_response(),
        Ok(Err(e)) => bad(StatusCode::UNPROCESSABLE_ENTITY, format!("{e:#}")),
        Err(e) => bad(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()),
    }
}
