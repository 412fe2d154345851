//! `boxpush dashboard` in a real headless Chromium, driven over the DevTools protocol: the page
//! loads with no console errors, lists the runs of a fixture folder, draws a curve with one
//! point per metrics row, shows a new point after the run writes another row, stacks the update
//! phases and plays a replay of a checkpoint.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::io::Write;
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::*;
use serde_json::{Value, json};
use tungstenite::stream::MaybeTlsStream;
use tungstenite::{Message, WebSocket};

fn chromium() -> PathBuf {
    if let Some(p) = std::env::var_os("BOXPUSH_CHROMIUM") {
        return PathBuf::from(p);
    }
    for p in [
        "/usr/bin/chromium",
        "/usr/bin/chromium-browser",
        "/usr/bin/google-chrome",
    ] {
        if Path::new(p).exists() {
            return PathBuf::from(p);
        }
    }
    panic!("no chromium: run the tests with `bash .ci/test`, which installs Debian's chromium");
}

/// A DevTools protocol session with one page.
struct Cdp {
    ws: WebSocket<MaybeTlsStream<TcpStream>>,
    next: u64,
    events: Vec<Value>,
}

impl Cdp {
    fn connect(url: &str) -> Self {
        let (ws, _) = tungstenite::connect(url).unwrap();
        if let MaybeTlsStream::Plain(s) = ws.get_ref() {
            s.set_read_timeout(Some(Duration::from_millis(100)))
                .unwrap();
        }
        Self {
            ws,
            next: 1,
            events: Vec::new(),
        }
    }

    fn read(&mut self) -> Option<Value> {
        match self.ws.read() {
            Ok(Message::Text(t)) => serde_json::from_str(t.as_str()).ok(),
            Ok(_) => None,
            Err(tungstenite::Error::Io(e))
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                None
            }
            Err(e) => panic!("devtools connection: {e}"),
        }
    }

    fn call(&mut self, method: &str, params: Value) -> Value {
        let id = self.next;
        self.next += 1;
        let msg = json!({ "id": id, "method": method, "params": params });
        self.ws.send(Message::text(msg.to_string())).unwrap();
        let start = Instant::now();
        loop {
            assert!(
                start.elapsed() < Duration::from_secs(30),
                "{method}: no reply"
            );
            if let Some(v) = self.read() {
                if v["id"] == id {
                    assert!(v.get("error").is_none(), "{method}: {v}");
                    return v["result"].clone();
                }
                self.events.push(v);
            }
        }
    }

    fn eval(&mut self, expr: &str) -> Value {
        let r = self.call(
            "Runtime.evaluate",
            json!({ "expression": expr, "returnByValue": true, "awaitPromise": true }),
        );
        assert!(r.get("exceptionDetails").is_none(), "{expr}: {r}");
        r["result"]["value"].clone()
    }

    fn wait_for(&mut self, secs: u64, what: &str, expr: &str, want: &Value) {
        let start = Instant::now();
        loop {
            let got = self.eval(expr);
            if &got == want {
                return;
            }
            assert!(
                start.elapsed() < Duration::from_secs(secs),
                "timed out waiting for {what}: `{expr}` is {got}, want {want}"
            );
            std::thread::sleep(Duration::from_millis(200));
        }
    }

    /// Console errors, uncaught exceptions and failed loads the page reported.
    fn errors(&self) -> Vec<&Value> {
        self.events
            .iter()
            .filter(|e| match e["method"].as_str() {
                Some("Runtime.exceptionThrown") => true,
                Some("Runtime.consoleAPICalled") => {
                    matches!(e["params"]["type"].as_str(), Some("error" | "assert"))
                }
                Some("Log.entryAdded") => e["params"]["entry"]["level"] == "error",
                _ => false,
            })
            .collect()
    }
}

fn train_fixture(run: &Path, algo: &str) {
    train_push_one(run, 2048, 4, &["--algo", algo]);
}

#[test]
fn the_dashboard_lists_runs_draws_curves_and_updates_live_in_headless_chromium() {
    let dir = tmp("dashboard");
    let runs = dir.join("runs");
    train_fixture(&runs.join("alpha"), "ippo");
    train_fixture(&runs.join("beta"), "mappo");
    let alpha_rows = std::fs::read_to_string(runs.join("alpha/metrics.jsonl"))
        .unwrap()
        .lines()
        .count();
    assert_eq!(alpha_rows, 16);

    let port = free_port();
    let listen = format!("127.0.0.1:{port}");
    let _dash = spawn(
        &[
            "dashboard",
            "--runs",
            runs.to_str().unwrap(),
            "--listen",
            &listen,
        ],
        &dir.join("dashboard.log"),
    );
    wait_until(20, "the dashboard to listen", || {
        TcpStream::connect(&listen).is_ok()
    });

    let dbg = free_port();
    let profile = dir.join("chromium-profile");
    let mut chrome = Command::new(chromium())
        .args([
            "--headless=new",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-dev-shm-usage",
            "--no-first-run",
            &format!("--remote-debugging-port={dbg}"),
            &format!("--user-data-dir={}", profile.display()),
            "about:blank",
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut page_ws = None;
    wait_until(30, "chromium's DevTools endpoint", || {
        let Ok(mut s) = TcpStream::connect(("127.0.0.1", dbg)) else {
            return false;
        };
        let _ = write!(
            s,
            "GET /json/list HTTP/1.1\r\nHost: 127.0.0.1:{dbg}\r\nConnection: close\r\n\r\n"
        );
        let _ = s.set_read_timeout(Some(Duration::from_secs(2)));
        // DevTools keeps the connection open: read until Content-Length bytes of body arrived.
        let mut buf = Vec::new();
        let mut chunk = [0u8; 8192];
        let body = loop {
            match std::io::Read::read(&mut s, &mut chunk) {
                Ok(0) | Err(_) => return false,
                Ok(n) => buf.extend_from_slice(&chunk[..n]),
            }
            let text = String::from_utf8_lossy(&buf).to_string();
            let Some((head, body)) = text.split_once("\r\n\r\n") else {
                continue;
            };
            let len = head
                .lines()
                .find_map(|l| {
                    let (k, v) = l.split_once(':')?;
                    k.eq_ignore_ascii_case("content-length")
                        .then(|| v.trim().parse::<usize>().ok())?
                })
                .unwrap_or(usize::MAX);
            if body.len() >= len {
                break body.to_string();
            }
        };
        let list: Vec<Value> = serde_json::from_str(&body).unwrap_or_default();
        page_ws = list
            .iter()
            .find(|t| t["type"] == "page" && t["url"] == "about:blank")
            .and_then(|t| t["webSocketDebuggerUrl"].as_str().map(str::to_string));
        page_ws.is_some()
    });
    let mut cdp = Cdp::connect(&page_ws.unwrap());
    cdp.call("Runtime.enable", json!({}));
    cdp.call("Log.enable", json!({}));
    cdp.call("Page.enable", json!({}));
    cdp.call(
        "Page.navigate",
        json!({ "url": format!("http://{listen}/") }),
    );

    cdp.wait_for(
        20,
        "the run list",
        "document.querySelectorAll('#runs li').length",
        &json!(2),
    );
    let names =
        cdp.eval("[...document.querySelectorAll('#runs li')].map(li => li.dataset.run).join(',')");
    assert_eq!(names, json!("alpha,beta"));
    let cfg = cdp.eval("document.querySelector('#runs li[data-run=beta] .cfg').textContent");
    let cfg = cfg.as_str().unwrap();
    assert!(
        cfg.contains("push-one") && cfg.contains("mappo") && cfg.contains("normal"),
        "{cfg}"
    );
    let ov = cdp.eval("document.querySelectorAll('#runs li[data-run=alpha] .cfg')[1].textContent");
    assert!(
        ov.as_str().unwrap().contains("run.total_timesteps=2048"),
        "{ov}"
    );

    let points = |run: &str| {
        format!(
            "(document.querySelector('#chart-boxes_delivered polyline[data-run={run}]') || {{dataset: {{}}}}).dataset.points || null"
        )
    };
    cdp.wait_for(20, "alpha's curve", &points("alpha"), &json!("16"));
    cdp.wait_for(20, "beta's curve", &points("beta"), &json!("16"));
    let comps = cdp.eval("document.querySelectorAll('#rewards polyline').length");
    assert_eq!(comps, json!(12), "six reward components for two runs");
    cdp.wait_for(
        20,
        "the stacked phases",
        "document.getElementById('timing-chart').dataset.updates",
        &json!("16"),
    );
    let bars = cdp.eval("document.querySelectorAll('#timing-chart rect').length");
    assert!(bars.as_u64().unwrap() >= 16 * 5, "{bars}");

    // The run writes another row: the page shows it without a reload.
    let text = std::fs::read_to_string(runs.join("alpha/metrics.jsonl")).unwrap();
    let mut last: Value = serde_json::from_str(text.lines().last().unwrap()).unwrap();
    last["global_step"] = json!(last["global_step"].as_u64().unwrap() + 128);
    last["update"] = json!(last["update"].as_u64().unwrap() + 1);
    last["time/wall_s"] = json!(last["time/wall_s"].as_f64().unwrap() + 0.1);
    last["charts/boxes_delivered"] = json!(1.0);
    let mut f = std::fs::OpenOptions::new()
        .append(true)
        .open(runs.join("alpha/metrics.jsonl"))
        .unwrap();
    writeln!(f, "{last}").unwrap();
    drop(f);
    cdp.wait_for(20, "the new point", &points("alpha"), &json!("17"));

    // Against wall time, the same points.
    cdp.eval("document.querySelector('input[value=\"time/wall_s\"]').click(); true");
    cdp.wait_for(10, "wall-time axis", &points("alpha"), &json!("17"));

    // A replay of alpha's latest checkpoint, animated by the renderer's SVG.
    cdp.eval("document.getElementById('replay-run').value = 'alpha'; document.getElementById('replay-go').click(); true");
    cdp.wait_for(
        60,
        "the replay",
        "(() => { const i = document.querySelector('#replay-out img'); return !!(i && i.complete && i.naturalWidth > 0); })()",
        &json!(true),
    );

    // Drain late events, then no console errors.
    let until = Instant::now() + Duration::from_millis(500);
    while Instant::now() < until {
        if let Some(v) = cdp.read() {
            cdp.events.push(v);
        }
    }
    let errors = cdp.errors();
    assert!(errors.is_empty(), "console errors: {errors:?}");
    let _ = chrome.kill();
    let _ = chrome.wait();
}

/// One HTTP/1.1 GET with a Host header and extra header lines; the status and the body.
fn http_get(addr: &str, path: &str, host: &str, extra: &str) -> (u16, String) {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: {host}\r\n{extra}Connection: close\r\n\r\n"
    )
    .unwrap();
    let mut buf = Vec::new();
    let _ = std::io::Read::read_to_end(&mut s, &mut buf);
    let text = String::from_utf8_lossy(&buf).to_string();
    let status = text
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0);
    let body = text
        .split_once("\r\n\r\n")
        .map(|(_, b)| b.to_string())
        .unwrap_or_default();
    let head = text
        .split_once("\r\n\r\n")
        .map_or("", |(h, _)| h)
        .to_ascii_lowercase();
    (status, format!("{head}\n\n{body}"))
}

#[test]
fn the_dashboard_answers_only_its_host_its_token_and_its_runs_folder() {
    let dir = tmp("dashboard-guard");
    let runs = dir.join("runs");
    train_fixture(&runs.join("alpha"), "ippo");
    // A run outside the runs folder, reachable through a symbolic link inside it.
    let outside = dir.join("outside");
    std::fs::create_dir_all(&outside).unwrap();
    std::fs::copy(runs.join("alpha/config.json"), outside.join("config.json")).unwrap();
    std::fs::copy(
        runs.join("alpha/metrics.jsonl"),
        outside.join("metrics.jsonl"),
    )
    .unwrap();
    std::os::unix::fs::symlink(&outside, runs.join("linked")).unwrap();

    let port = free_port();
    let listen = format!("127.0.0.1:{port}");
    let _dash = spawn(
        &[
            "dashboard",
            "--runs",
            runs.to_str().unwrap(),
            "--listen",
            &listen,
            "--allow-host",
            "boxpush.internal",
            "--token",
            "s3cret",
        ],
        &dir.join("dashboard.log"),
    );
    wait_until(20, "the dashboard to listen", || {
        TcpStream::connect(&listen).is_ok()
    });
    let auth = "Authorization: Bearer s3cret\r\n";
    // DNS rebinding: a page of evil.example that resolves to 127.0.0.1 sends its own Host.
    let (code, _) = http_get(&listen, "/api/runs", "evil.example", auth);
    assert_eq!(code, 421);
    let (code, _) = http_get(&listen, "/", "evil.example:8080", "");
    assert_eq!(code, 421);
    // The listen address, localhost and --allow-host names are answered.
    for host in [
        listen.as_str(),
        &format!("localhost:{port}"),
        "boxpush.internal",
    ] {
        let (code, body) = http_get(&listen, "/api/runs", host, auth);
        assert_eq!(code, 200, "{host}: {body}");
    }
    // The token: none or a wrong one is refused; /?token=T sets a cookie that then works.
    let (code, _) = http_get(&listen, "/api/runs", &listen, "");
    assert_eq!(code, 401);
    let (code, _) = http_get(
        &listen,
        "/api/runs",
        &listen,
        "Authorization: Bearer nope\r\n",
    );
    assert_eq!(code, 401);
    let (code, page) = http_get(&listen, "/?token=s3cret", &listen, "");
    assert_eq!(code, 200);
    let cookie = page
        .lines()
        .find_map(|l| l.strip_prefix("set-cookie: "))
        .and_then(|c| c.split(';').next())
        .expect("no cookie set")
        .to_string();
    let (code, runs_json) = http_get(
        &listen,
        "/api/runs",
        &listen,
        &format!("Cookie: {cookie}\r\n"),
    );
    assert_eq!(code, 200);
    // Only the run inside the folder is listed; the link leads out of it and is not served.
    assert!(runs_json.contains("alpha"), "{runs_json}");
    assert!(!runs_json.contains("linked"), "{runs_json}");
    let (code, body) = http_get(&listen, "/api/metrics?run=linked", &listen, auth);
    assert_eq!(code, 404, "{body}");
    let (code, body) = http_get(&listen, "/api/metrics?run=..%2Foutside", &listen, auth);
    assert_eq!(code, 400, "{body}");
    // Error bodies name no absolute path.
    for path in [
        "/api/metrics?run=nope",
        "/api/metrics?run=linked",
        "/api/replay?run=nope&seed=0",
    ] {
        let (_, body) = http_get(&listen, path, &listen, auth);
        let body = body.split_once("\n\n").map_or(body.as_str(), |(_, b)| b);
        assert!(
            !body.contains(dir.to_str().unwrap()) && !body.contains("/tmp"),
            "{path}: {body}"
        );
    }
    let (code, body) = http_get(&listen, "/api/metrics?run=alpha", &listen, auth);
    assert_eq!(code, 200, "{body}");
}
