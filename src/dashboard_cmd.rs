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
//!   latest checkpoint, drawn by the simulator's renderer (one at a time, size-capped).
//!
//! It binds 127.0.0.1 by default and answers only requests whose `Host` names the address it
//! listens on (or an `--allow-host` name), so a page elsewhere cannot reach it through DNS
//! rebinding. With `--token`, every API call needs the token: open `/?token=T` once (a
//! same-site cookie carries it afterwards) or send `Authorization: Bearer T`. Nothing outside
//! `--runs` is served, symbolic links included, and error bodies name runs, never paths.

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
    /// Address to serve on (loopback by default: the dashboard has no TLS).
    #[arg(long, default_value = "127.0.0.1:8080")]
    pub listen: SocketAddr,
    /// Also accept requests whose Host header is this name (a reverse proxy's); repeatable.
    #[arg(long = "allow-host", value_name = "NAME")]
    pub allow_hosts: Vec<String>,
    /// Require this token on every API call (open /?token=T once, or send a Bearer header).
    #[arg(long, env = "BOXPUSH_DASHBOARD_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
}

/// The largest replay the dashboard draws: steps × (robots + boxes) of one episode.
const MAX_REPLAY_CELLS: usize = 200_000;
/// The largest replay SVG it sends.
const MAX_REPLAY_BYTES: usize = 32 << 20;
/// The cookie that carries `--token` after `/?token=T`.
const COOKIE: &str = "boxpush_dashboard";

const PAGE: &str = include_str!("dashboard.html");

struct App {
    /// The runs folder, canonical (symbolic links resolved).
    root: PathBuf,
    /// Host header values that are accepted.
    hosts: Vec<String>,
    token: Option<String>,
    replaying: tokio::sync::Semaphore,
}

impl App {
    /// `e` as text for a response body: the runs folder's path is replaced by `--runs`.
    fn scrub(&self, e: impl std::fmt::Display) -> String {
        e.to_string()
            .replace(&self.root.display().to_string(), "<runs>")
    }

    /// Whether `path`, symbolic links resolved, lies inside the runs folder.
    fn inside(&self, path: &Path) -> bool {
        path.canonicalize().is_ok_and(|p| p.starts_with(&self.root))
    }
}

/// The Host header values a dashboard on `listen` answers: the address itself, and
/// `localhost` when it is loopback, plus `extra` names (with or without the port).
fn allowed_hosts(listen: SocketAddr, extra: &[String]) -> Vec<String> {
    let port = listen.port();
    let mut out = vec![listen.to_string()];
    if listen.ip().is_loopback() {
        out.extend([
            format!("localhost:{port}"),
            format!("127.0.0.1:{port}"),
            format!("[::1]:{port}"),
        ]);
    }
    for h in extra {
        out.push(h.clone());
        if !h.contains(':') {
            out.push(format!("{h}:{port}"));
        }
    }
    out
}

/// Refuses a request for another Host (DNS rebinding) or, with a token, without the token.
async fn guard(
    State(app): State<Arc<App>>,
    req: axum::extract::Request,
    next: axum::middleware::Next,
) -> Response {
    let host = req
        .headers()
        .get(header::HOST)
        .and_then(|h| h.to_str().ok())
        .unwrap_or_default()
        .to_ascii_lowercase();
    if !app.hosts.iter().any(|h| h.eq_ignore_ascii_case(&host)) {
        return bad(
            StatusCode::MISDIRECTED_REQUEST,
            "this dashboard does not answer for that host (start it with --allow-host NAME)",
        );
    }
    let Some(token) = &app.token else {
        return next.run(req).await;
    };
    let path = req.uri().path().to_string();
    let query_token = req.uri().query().and_then(|q| {
        q.split('&')
            .find_map(|kv| kv.strip_prefix("token="))
            .map(str::to_string)
    });
    let cookie_ok = req
        .headers()
        .get_all(header::COOKIE)
        .iter()
        .filter_map(|c| c.to_str().ok())
        .flat_map(|c| c.split(';'))
        .any(|c| c.trim().strip_prefix(&format!("{COOKIE}=")) == Some(token.as_str()));
    let bearer_ok = req
        .headers()
        .get(header::AUTHORIZATION)
        .and_then(|h| h.to_str().ok())
        .and_then(|h| h.strip_prefix("Bearer "))
        == Some(token.as_str());
    if path == "/" && query_token.as_deref() == Some(token.as_str()) {
        let mut res = next.run(req).await;
        if let Ok(v) = format!("{COOKIE}={token}; HttpOnly; SameSite=Strict; Path=/").parse() {
            res.headers_mut().insert(header::SET_COOKIE, v);
        }
        return res;
    }
    if cookie_ok || bearer_ok {
        return next.run(req).await;
    }
    bad(
        StatusCode::UNAUTHORIZED,
        "this dashboard needs its token: open /?token=TOKEN",
    )
}

/// Runs `boxpush dashboard` until interrupted.
pub fn dashboard(a: DashboardArgs) -> Result<()> {
    if !a.runs.is_dir() {
        anyhow::bail!("--runs {}: not a folder", a.runs.display());
    }
    let root = a
        .runs
        .canonicalize()
        .with_context(|| format!("--runs {}", a.runs.display()))?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    rt.block_on(async move {
        let listener = tokio::net::TcpListener::bind(a.listen)
            .await
            .with_context(|| format!("--listen {}", a.listen))?;
        let addr = listener.local_addr()?;
        // The bound address: port 0 picks one, and the Host headers name it.
        let app = Arc::new(App {
            root,
            hosts: allowed_hosts(addr, &a.allow_hosts),
            token: a.token.clone().filter(|t| !t.is_empty()),
            replaying: tokio::sync::Semaphore::new(1),
        });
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
            .layer(axum::middleware::from_fn_with_state(app.clone(), guard))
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
    // A symbolic link that leads out of the runs folder is not a run of it.
    if !dir.join("config.json").is_file() || !app.inside(&dir) {
        return Err(bad(StatusCode::NOT_FOUND, format!("no run {name:?}")));
    }
    Ok(dir)
}

fn find_runs(app: &App, dir: &Path, depth: usize, out: &mut Vec<PathBuf>) {
    if !app.inside(dir) {
        return;
    }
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
        find_runs(app, &s, depth - 1, out);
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
    find_runs(&app, &app.root, 3, &mut dirs);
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
    // One replay at a time: each is a whole episode of physics and a forward per step.
    let Ok(_turn) = app.replaying.try_acquire() else {
        return bad(
            StatusCode::TOO_MANY_REQUESTS,
            "a replay is being drawn; try again in a moment",
        );
    };
    let seed = q.seed;
    let made = tokio::task::spawn_blocking(move || -> Result<String> {
        let (scenario, mut p) =
            boxpush_learner::eval::load_policy(&dir, &[] as &[String], seed, true)?;
        let spec = scenario.spec();
        let cells = spec.max_steps as usize * (spec.agents + spec.boxes);
        if cells > MAX_REPLAY_CELLS {
            anyhow::bail!(
                "an episode of {} steps with {} robots and {} boxes is too large to replay here",
                spec.max_steps,
                spec.agents,
                spec.boxes
            );
        }
        let rec = boxpush_sim::render::record(scenario, &mut p, seed)?;
        let svg = boxpush_sim::render::to_svg(&rec);
        if svg.len() > MAX_REPLAY_BYTES {
            anyhow::bail!("the replay is {} bytes, over the limit", svg.len());
        }
        Ok(svg)
    })
    .await;
    match made {
        Ok(Ok(svg)) => ([(header::CONTENT_TYPE, "image/svg+xml")], svg).into_response(),
        Ok(Err(e)) => bad(
            StatusCode::UNPROCESSABLE_ENTITY,
            format!("no replay of {:?}: {}", q.run, app.scrub(format!("{e:#}"))),
        ),
        Err(_) => bad(StatusCode::INTERNAL_SERVER_ERROR, "the replay failed"),
    }
}
