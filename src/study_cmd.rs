//! `boxpush study`: a grid of training runs (scenarios × algorithms × distributions × override
//! sets × seeds), each trained in its own process, evaluated with the deterministic policy and
//! summarised as rliable-style statistics (mean, sd, 95 % bootstrap CI, interquartile mean) at
//! equal env steps and at equal wall time, with SVG plots.
//!
//! A study is resumable: a cell with an `eval.json` made for the current budget is skipped, and
//! a cell whose training was interrupted continues from its latest checkpoint (`train --resume`).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Mutex;

use anyhow::{Context, Result, bail};
use boxpush_learner::algo::Algo;
use boxpush_learner::eval::{EvalReport, evaluate};
use boxpush_policy::dist::DistKind;
use clap::Args;
use plotters::prelude::*;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

/// `boxpush study`.
#[derive(Args, Debug)]
pub struct StudyArgs {
    /// Study file (see studies/seed001.toml).
    #[arg(long)]
    pub config: PathBuf,
    /// Output folder (default: runs/study-<name>).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Cells trained at once (each is one process).
    #[arg(long, default_value_t = 1)]
    pub jobs: usize,
    /// Cap every cell's step budget (smoke tests of a whole study).
    #[arg(long)]
    pub max_steps: Option<u64>,
    /// `key=value` given to every cell after the file's `set` (as for `train --set`;
    /// repeatable). Recorded in the output's study.json.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
}

/// A study file.
#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Study {
    /// Name, used for the default output folder.
    pub name: String,
    /// Scenarios.
    pub scenarios: Vec<String>,
    /// Algorithms.
    pub algos: Vec<Algo>,
    /// Action distributions (default: each algorithm's preset).
    #[serde(default)]
    pub dists: Vec<DistKind>,
    /// Seeds.
    pub seeds: Vec<u64>,
    /// Overrides (`key=value` as for `train --set`) given to every cell, before its set's.
    #[serde(default)]
    pub set: Vec<String>,
    /// Named override sets (`key=value` as for `train --set`); default: one empty set "base".
    #[serde(default)]
    pub overrides: BTreeMap<String, Vec<String>>,
    /// The budget of every cell.
    pub budget: Budget,
    /// Per-scenario step budgets that replace `budget.steps`.
    #[serde(default)]
    pub steps_by_scenario: BTreeMap<String, u64>,
    /// Deterministic evaluation episodes per cell.
    #[serde(default = "default_episodes")]
    pub eval_episodes: usize,
}

fn default_episodes() -> usize {
    100
}

/// Steps, wall time, or both (whichever ends first).
#[derive(Clone, Debug, Default, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Budget {
    /// Env steps per cell.
    #[serde(default)]
    pub steps: Option<u64>,
    /// Wall seconds per cell.
    #[serde(default)]
    pub wall_secs: Option<f64>,
}

/// One cell of the grid.
#[derive(Clone, Debug, Serialize)]
struct Cell {
    scenario: String,
    algo: Algo,
    /// `None`: the preset's.
    dist: Option<DistKind>,
    overrides: String,
    seed: u64,
    steps: u64,
    wall_secs: f64,
}

impl Cell {
    fn dist_name(&self) -> String {
        self.dist.map_or_else(|| "preset".into(), |d| d.to_string())
    }

    fn name(&self) -> String {
        format!(
            "{}__{}__{}__{}__s{}",
            self.scenario,
            self.algo,
            self.dist_name(),
            self.overrides,
            self.seed
        )
    }

    fn group(&self) -> GroupKey {
        (
            self.scenario.clone(),
            self.algo.to_string(),
            self.dist_name(),
            self.overrides.clone(),
        )
    }
}

/// A cell and its result.
type Done = (Cell, CellResult);
/// A group of cells: scenario, algo, dist, override set.
type GroupKey = (String, String, String, String);

/// What `eval.json` holds for a cell.
#[derive(Clone, Debug, Deserialize, Serialize)]
struct CellResult {
    /// The budget the cell was trained for (a different budget retrains).
    steps: u64,
    wall_secs: f64,
    /// Env steps and wall seconds at the end of training.
    env_steps: u64,
    wall_s: f64,
    /// Deterministic eval of the final checkpoint.
    final_eval: EvalReport,
    /// Deterministic eval of the checkpoint at the scenario's common wall time, when it is not
    /// the final one: (wall time, checkpoint, eval).
    #[serde(default)]
    at_wall: Option<(f64, String, EvalReport)>,
}

impl Study {
    fn load(path: &Path) -> Result<Self> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let s: Study = toml::from_str(&text).with_context(|| format!("{}", path.display()))?;
        if s.scenarios.is_empty() || s.algos.is_empty() || s.seeds.is_empty() {
            bail!(
                "{}: scenarios, algos and seeds must each name at least one",
                path.display()
            );
        }
        if s.budget.steps.is_none() && s.budget.wall_secs.is_none() {
            bail!(
                "{}: [budget] needs steps or wall_secs (or both)",
                path.display()
            );
        }
        Ok(s)
    }

    fn cells(&self, max_steps: Option<u64>) -> Vec<Cell> {
        let dists: Vec<Option<DistKind>> = if self.dists.is_empty() {
            vec![None]
        } else {
            self.dists.iter().copied().map(Some).collect()
        };
        let overrides: Vec<String> = if self.overrides.is_empty() {
            vec!["base".into()]
        } else {
            self.overrides.keys().cloned().collect()
        };
        let mut out = Vec::new();
        for sc in &self.scenarios {
            let steps = self
                .steps_by_scenario
                .get(sc)
                .copied()
                .or(self.budget.steps)
                .unwrap_or(u64::MAX / 4);
            let steps = max_steps.map_or(steps, |m| steps.min(m));
            for algo in &self.algos {
                for dist in &dists {
                    for o in &overrides {
                        for &seed in &self.seeds {
                            out.push(Cell {
                                scenario: sc.clone(),
                                algo: *algo,
                                dist: *dist,
                                overrides: o.clone(),
                                seed,
                                steps,
                                wall_secs: self.budget.wall_secs.unwrap_or(0.0),
                            });
                        }
                    }
                }
            }
        }
        out
    }
}

/// Checks every cell's config before anything trains, so a typo fails in a second.
fn check_configs(study: &Study, cells: &[Cell]) -> Result<()> {
    for c in cells {
        cell_config(study, c).with_context(|| format!("cell {}: bad config", c.name()))?;
    }
    Ok(())
}

fn cell_sets(study: &Study, c: &Cell) -> Vec<String> {
    let mut set = vec![
        format!("seed={}", c.seed),
        format!("run.total_timesteps={}", c.steps),
        format!("run.max_wall_secs={}", c.wall_secs),
    ];
    if let Some(d) = c.dist {
        set.push(format!("model.dist={d}"));
    }
    set.extend(study.set.iter().cloned());
    set.extend(
        study
            .overrides
            .get(&c.overrides)
            .cloned()
            .unwrap_or_default(),
    );
    set
}

fn cell_config(study: &Study, c: &Cell) -> Result<boxpush_learner::config::TrainConfig> {
    Ok(boxpush_learner::config::TrainConfig::resolve(
        Some(&c.scenario),
        Some(c.algo),
        None,
        &cell_sets(study, c),
    )?)
}

fn has_checkpoint(dir: &Path) -> bool {
    std::fs::read_dir(dir.join("checkpoints")).is_ok_and(|d| {
        d.filter_map(|e| e.ok())
            .any(|e| e.path().extension().is_some_and(|x| x == "json"))
    })
}

/// Rows of a run's metrics.jsonl.
fn metrics_rows(dir: &Path) -> Vec<Value> {
    std::fs::read_to_string(dir.join("metrics.jsonl"))
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect()
}

/// Trains one cell to its budget (resuming when it has a checkpoint), in a child process.
fn train_cell(study: &Study, c: &Cell, dir: &Path) -> Result<()> {
    let exe = std::env::current_exe().context("locating the boxpush binary")?;
    let resume = has_checkpoint(dir);
    if !resume && dir.exists() {
        // Interrupted before its first checkpoint: nothing to keep.
        std::fs::remove_dir_all(dir).with_context(|| format!("clearing {}", dir.display()))?;
    }
    std::fs::create_dir_all(dir)?;
    // The cell's config is resolved here, once; the training process loads it as it is.
    let config = boxpush_learner::records::write_config(dir, &cell_config(study, c)?)?;
    let mut cmd = Command::new(exe);
    cmd.args(["train", "--inline", "--quiet", "--config-json"])
        .arg(&config)
        .arg("--run-dir")
        .arg(dir);
    if resume {
        cmd.arg("--resume");
    }
    let log = std::fs::File::create(dir.join("train.log"))?;
    let status = cmd
        .stdout(std::process::Stdio::null())
        .stderr(log)
        .status()
        .context("starting a training process")?;
    if !status.success() {
        bail!(
            "cell {} failed ({status}); see {}",
            c.name(),
            dir.join("train.log").display()
        );
    }
    Ok(())
}

fn load_result(dir: &Path) -> Option<CellResult> {
    let text = std::fs::read_to_string(dir.join("eval.json")).ok()?;
    serde_json::from_str(&text).ok()
}

fn write_json(path: &Path, v: &impl Serialize) -> Result<()> {
    let tmp = path.with_extension("json.tmp");
    std::fs::write(&tmp, serde_json::to_string_pretty(v)?)?;
    std::fs::rename(&tmp, path)?;
    Ok(())
}

/// Runs `boxpush study`.
pub fn study(a: StudyArgs) -> Result<()> {
    let mut study = Study::load(&a.config)?;
    study.set.extend(a.set.iter().cloned());
    let out = a
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from(format!("runs/study-{}", study.name)));
    let cells = study.cells(a.max_steps);
    check_configs(&study, &cells)?;
    std::fs::create_dir_all(out.join("cells"))?;
    write_json(&out.join("study.json"), &study)?;

    // Train what is not done, at most `jobs` at once.
    let todo: Vec<&Cell> = cells
        .iter()
        .filter(|c| {
            load_result(&out.join("cells").join(c.name()))
                .is_none_or(|r| r.steps != c.steps || r.wall_secs != c.wall_secs)
        })
        .collect();
    eprintln!(
        "study {}: {} cells, {} to train, {} done",
        study.name,
        cells.len(),
        todo.len(),
        cells.len() - todo.len()
    );
    let queue = Mutex::new(todo.into_iter());
    let failures = Mutex::new(Vec::<String>::new());
    std::thread::scope(|s| {
        for _ in 0..a.jobs.max(1) {
            s.spawn(|| {
                loop {
                    let next = queue.lock().map(|mut q| q.next()).ok().flatten();
                    let Some(c) = next else { break };
                    let dir = out.join("cells").join(c.name());
                    let res = (|| -> Result<()> {
                        eprintln!("training {}", c.name());
                        train_cell(&study, c, &dir)?;
                        let final_eval =
                            evaluate(&dir, study.eval_episodes, true, 0, 16, &[] as &[String])?;
                        let last = metrics_rows(&dir).last().cloned().unwrap_or(Value::Null);
                        let r = CellResult {
                            steps: c.steps,
                            wall_secs: c.wall_secs,
                            env_steps: last["global_step"].as_u64().unwrap_or(0),
                            wall_s: last["time/wall_s"].as_f64().unwrap_or(0.0),
                            final_eval,
                            at_wall: None,
                        };
                        write_json(&dir.join("eval.json"), &r)?;
                        eprintln!(
                            "done {}: boxes {:.3} success {:.3}",
                            c.name(),
                            r.final_eval.boxes_delivered_frac,
                            r.final_eval.success_rate
                        );
                        Ok(())
                    })();
                    if let Err(e) = res {
                        eprintln!("{e:#}");
                        if let Ok(mut f) = failures.lock() {
                            f.push(format!("{}: {e:#}", c.name()));
                        }
                    }
                }
            });
        }
    });
    let failures = failures.into_inner().unwrap_or_default();
    if !failures.is_empty() {
        bail!(
            "{} cells failed (rerun the study to retry them):\n{}",
            failures.len(),
            failures.join("\n")
        );
    }

    // Equal wall time: per scenario, every cell is also judged by its checkpoint at the shortest
    // cell's wall time.
    let mut results: Vec<(Cell, CellResult)> = Vec::new();
    for c in &cells {
        let dir = out.join("cells").join(c.name());
        let r = load_result(&dir).with_context(|| format!("{}: no eval.json", c.name()))?;
        results.push((c.clone(), r));
    }
    let mut common: BTreeMap<String, f64> = BTreeMap::new();
    for (c, r) in &results {
        let e = common.entry(c.scenario.clone()).or_insert(f64::INFINITY);
        *e = e.min(r.wall_s);
    }
    for (c, r) in &mut results {
        let dir = out.join("cells").join(c.name());
        let t = common[&c.scenario];
        let ckpt = checkpoint_at_wall(&dir, t)?;
        let is_final = r.wall_s <= t;
        let cached = r
            .at_wall
            .as_ref()
            .is_some_and(|(tw, p, _)| *tw == t && Some(p.as_str()) == ckpt.as_deref());
        if is_final || cached {
            continue;
        }
        let Some(p) = ckpt else {
            continue;
        };
        let e = evaluate(
            Path::new(&p),
            study.eval_episodes,
            true,
            0,
            16,
            &[] as &[String],
        )?;
        r.at_wall = Some((t, p, e));
        write_json(&dir.join("eval.json"), r)?;
    }

    let summary = summarise(&study, &results, &common);
    write_json(&out.join("results.json"), &summary)?;
    let md = markdown(&study, &summary, &a, &out);
    std::fs::write(out.join("results.md"), &md)?;
    plots(&out, &results)?;
    println!("{md}");
    eprintln!("wrote {}", out.join("results.md").display());
    Ok(())
}

/// The latest checkpoint of `dir` taken at or before `t` wall seconds.
fn checkpoint_at_wall(dir: &Path, t: f64) -> Result<Option<String>> {
    let wall: BTreeMap<u64, f64> = metrics_rows(dir)
        .iter()
        .filter_map(|r| Some((r["update"].as_u64()?, r["time/wall_s"].as_f64()?)))
        .collect();
    let mut best: Option<(u64, PathBuf)> = None;
    for e in std::fs::read_dir(dir.join("checkpoints"))?.flatten() {
        let p = e.path();
        let Some(stem) = p.file_stem().and_then(|s| s.to_str()) else {
            continue;
        };
        if p.extension().is_none_or(|x| x != "safetensors") {
            continue;
        }
        let Some(u) = stem
            .strip_prefix("update_")
            .and_then(|n| n.parse::<u64>().ok())
        else {
            continue;
        };
        if wall.get(&u).is_some_and(|&w| w <= t + 1e-9) && best.as_ref().is_none_or(|b| u > b.0) {
            best = Some((u, p));
        }
    }
    Ok(best.map(|(_, p)| p.display().to_string()))
}

/// Mean, sample sd, 95 % percentile-bootstrap CI of the mean, and the interquartile mean.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Stats {
    pub n: usize,
    pub mean: f64,
    pub sd: f64,
    pub ci95: [f64; 2],
    pub iqm: f64,
}

/// Statistics of `x` over seeds; the bootstrap is seeded, so a rerun prints the same table.
pub fn stats(x: &[f64]) -> Stats {
    let n = x.len();
    if n == 0 {
        return Stats {
            n,
            mean: f64::NAN,
            sd: f64::NAN,
            ci95: [f64::NAN; 2],
            iqm: f64::NAN,
        };
    }
    let mean = x.iter().sum::<f64>() / n as f64;
    let sd = if n > 1 {
        (x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt()
    } else {
        0.0
    };
    let mut rng = rand::rngs::StdRng::seed_from_u64(0x5eed);
    let mut means: Vec<f64> = (0..2000)
        .map(|_| (0..n).map(|_| x[rng.random_range(0..n)]).sum::<f64>() / n as f64)
        .collect();
    means.sort_by(f64::total_cmp);
    let q = |p: f64| means[((p * (means.len() - 1) as f64).round() as usize).min(means.len() - 1)];
    Stats {
        n,
        mean,
        sd,
        ci95: [q(0.025), q(0.975)],
        iqm: iqm(x),
    }
}

/// Interquartile mean as rliable computes it (`scipy.stats.trim_mean(x, 0.25)`): the mean after
/// cutting ⌊n/4⌋ values from each end.
pub fn iqm(x: &[f64]) -> f64 {
    let mut v = x.to_vec();
    v.sort_by(f64::total_cmp);
    let cut = v.len() / 4;
    let mid = &v[cut..v.len() - cut];
    mid.iter().sum::<f64>() / mid.len() as f64
}

const MEASURES: [(&str, &str); 3] = [
    ("success", "success rate"),
    ("boxes", "boxes delivered"),
    ("return", "return"),
];

fn measures(e: &EvalReport) -> [f64; 3] {
    [
        e.success_rate as f64,
        e.boxes_delivered_frac as f64,
        e.mean_return as f64,
    ]
}

fn summarise(
    study: &Study,
    results: &[(Cell, CellResult)],
    common: &BTreeMap<String, f64>,
) -> Value {
    let mut groups: BTreeMap<GroupKey, Vec<&Done>> = BTreeMap::new();
    for r in results {
        groups.entry(r.0.group()).or_default().push(r);
    }
    let mut out = Vec::new();
    for ((scenario, algo, dist, ovr), rs) in &groups {
        let mut g = json!({
            "scenario": scenario, "algo": algo, "dist": dist, "overrides": ovr, "set": study.set,
            "override_sets": study.overrides.get(ovr).cloned().unwrap_or_default(),
            "seeds": rs.iter().map(|r| r.0.seed).collect::<Vec<_>>(),
            "env_steps": rs.iter().map(|r| r.1.env_steps).collect::<Vec<_>>(),
            "wall_s": rs.iter().map(|r| r.1.wall_s).collect::<Vec<_>>(),
            "common_wall_s": common.get(scenario),
        });
        for (at, pick) in [("equal_steps", false), ("equal_wall", true)] {
            let evals: Vec<&EvalReport> = rs
                .iter()
                .map(|r| match (&r.1.at_wall, pick) {
                    (Some((_, _, e)), true) => e,
                    _ => &r.1.final_eval,
                })
                .collect();
            let mut m = serde_json::Map::new();
            for (i, (key, _)) in MEASURES.iter().enumerate() {
                let xs: Vec<f64> = evals.iter().map(|e| measures(e)[i]).collect();
                m.insert((*key).into(), json!({"per_seed": xs, "stats": stats(&xs)}));
            }
            g[at] = Value::Object(m);
        }
        out.push(g);
    }
    json!({ "study": study.name, "groups": out })
}

fn fmt_stats(s: &Value) -> String {
    let f = |k: &str| s[k].as_f64().unwrap_or(f64::NAN);
    format!(
        "{:.3} ± {:.3} [{:.3}, {:.3}] iqm {:.3}",
        f("mean"),
        f("sd"),
        s["ci95"][0].as_f64().unwrap_or(f64::NAN),
        s["ci95"][1].as_f64().unwrap_or(f64::NAN),
        f("iqm")
    )
}

fn markdown(study: &Study, summary: &Value, a: &StudyArgs, out: &Path) -> String {
    let mut md = format!(
        "# Study `{}`\n\nReproduce: `boxpush study --config {}{}{}`\n\n\
         Each cell: deterministic eval, {} episodes, eval seed 0. Cells: mean ± sd over seeds \
         [95 % bootstrap CI of the mean] and the interquartile mean.\n",
        study.name,
        a.config.display(),
        a.max_steps
            .map(|m| format!(" --max-steps {m}"))
            .unwrap_or_default(),
        a.set
            .iter()
            .map(|kv| format!(" --set {kv}"))
            .collect::<String>(),
        study.eval_episodes
    );
    let groups = summary["groups"].as_array().cloned().unwrap_or_default();
    for sc in &study.scenarios {
        let gs: Vec<&Value> = groups.iter().filter(|g| g["scenario"] == **sc).collect();
        let steps: Vec<u64> = gs
            .iter()
            .flat_map(|g| g["env_steps"].as_array().cloned().unwrap_or_default())
            .filter_map(|v| v.as_u64())
            .collect();
        let wall = gs
            .first()
            .and_then(|g| g["common_wall_s"].as_f64())
            .unwrap_or(0.0);
        for (at, title) in [
            (
                "equal_steps",
                format!(
                    "equal env steps ({} per cell)",
                    steps.iter().max().copied().unwrap_or(0)
                ),
            ),
            (
                "equal_wall",
                format!("equal wall time ({wall:.0} s, the shortest cell's)"),
            ),
        ] {
            md += &format!(
                "\n## {sc}: {title}\n\n| algo | dist | overrides | seeds | {} |\n|---|---|---|---|{}\n",
                MEASURES.map(|m| m.1).join(" | "),
                "---|".repeat(MEASURES.len())
            );
            for g in &gs {
                let cells: Vec<String> = MEASURES
                    .iter()
                    .map(|(k, _)| fmt_stats(&g[at][*k]["stats"]))
                    .collect();
                md += &format!(
                    "| {} | {} | {} | {} | {} |\n",
                    g["algo"].as_str().unwrap_or(""),
                    g["dist"].as_str().unwrap_or(""),
                    g["overrides"].as_str().unwrap_or(""),
                    g["seeds"].as_array().map_or(0, Vec::len),
                    cells.join(" | ")
                );
            }
        }
        md += &format!("\n![{sc} curves]({sc}-curves.svg) ![{sc} bars]({sc}-bars.svg)\n",);
    }
    let _ = out;
    md
}

const PALETTE: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(23, 190, 207),
];

/// Per scenario: training curves of boxes delivered against env steps (mean over seeds, shaded
/// ±1.96 standard errors), and bars of the deterministic eval with their bootstrap CIs.
fn plots(out: &Path, results: &[(Cell, CellResult)]) -> Result<()> {
    let mut by_sc: BTreeMap<String, BTreeMap<String, Vec<&Done>>> = BTreeMap::new();
    for r in results {
        let (_, a, d, o) = r.0.group();
        by_sc
            .entry(r.0.scenario.clone())
            .or_default()
            .entry(format!("{a}/{d}/{o}"))
            .or_default()
            .push(r);
    }
    for (sc, groups) in &by_sc {
        // Curves, on a common grid of env steps.
        let max_steps = groups
            .values()
            .flatten()
            .map(|r| r.1.env_steps)
            .max()
            .unwrap_or(1)
            .max(1) as f64;
        let grid: Vec<f64> = (0..=50).map(|i| max_steps * i as f64 / 50.0).collect();
        let path = out.join(format!("{sc}-curves.svg"));
        let root = SVGBackend::new(&path, (720, 420)).into_drawing_area();
        root.fill(&WHITE).map_err(plot_err)?;
        let mut chart = ChartBuilder::on(&root)
            .caption(
                format!("{sc}: boxes delivered (training)"),
                ("sans-serif", 18),
            )
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(45)
            .build_cartesian_2d(0f64..max_steps, 0f64..1f64)
            .map_err(plot_err)?;
        chart
            .configure_mesh()
            .x_desc("env steps")
            .y_desc("boxes delivered")
            .draw()
            .map_err(plot_err)?;
        for (i, (name, rs)) in groups.iter().enumerate() {
            let color = PALETTE[i % PALETTE.len()];
            let curves: Vec<Vec<(f64, f64)>> = rs
                .iter()
                .map(|r| {
                    metrics_rows(&out.join("cells").join(r.0.name()))
                        .iter()
                        .filter_map(|m| {
                            Some((
                                m["global_step"].as_f64()?,
                                m["charts/boxes_delivered"].as_f64()?,
                            ))
                        })
                        .collect()
                })
                .collect();
            let mut mean = Vec::new();
            let mut lo = Vec::new();
            let mut hi = Vec::new();
            for &x in &grid {
                let ys: Vec<f64> = curves.iter().filter_map(|c| interp(c, x)).collect();
                if ys.is_empty() {
                    continue;
                }
                let n = ys.len() as f64;
                let m = ys.iter().sum::<f64>() / n;
                let se = if ys.len() > 1 {
                    (ys.iter().map(|y| (y - m).powi(2)).sum::<f64>() / (n - 1.0)).sqrt() / n.sqrt()
                } else {
                    0.0
                };
                mean.push((x, m));
                lo.push((x, (m - 1.96 * se).max(0.0)));
                hi.push((x, (m + 1.96 * se).min(1.0)));
            }
            let band: Vec<(f64, f64)> =
                hi.iter().copied().chain(lo.iter().rev().copied()).collect();
            if band.len() > 2 {
                chart
                    .draw_series(std::iter::once(Polygon::new(band, color.mix(0.2).filled())))
                    .map_err(plot_err)?;
            }
            chart
                .draw_series(LineSeries::new(mean, color.stroke_width(2)))
                .map_err(plot_err)?
                .label(name.clone())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], color));
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(plot_err)?;
        root.present().map_err(plot_err)?;

        // Bars of the final deterministic eval.
        let path = out.join(format!("{sc}-bars.svg"));
        let root = SVGBackend::new(&path, (720, 420)).into_drawing_area();
        root.fill(&WHITE).map_err(plot_err)?;
        let n = groups.len();
        let mut chart = ChartBuilder::on(&root)
            .caption(
                format!("{sc}: boxes delivered (deterministic eval, 95% CI)"),
                ("sans-serif", 18),
            )
            .margin(10)
            .x_label_area_size(60)
            .y_label_area_size(45)
            .build_cartesian_2d(0f64..n as f64, 0f64..1f64)
            .map_err(plot_err)?;
        let names: Vec<String> = groups.keys().cloned().collect();
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(n.max(1))
            .x_label_formatter(&|x| {
                let i = x.floor() as usize;
                names.get(i).cloned().unwrap_or_default()
            })
            .y_desc("boxes delivered")
            .draw()
            .map_err(plot_err)?;
        for (i, rs) in groups.values().enumerate() {
            let xs: Vec<f64> = rs
                .iter()
                .map(|r| r.1.final_eval.boxes_delivered_frac as f64)
                .collect();
            let s = stats(&xs);
            let color = PALETTE[i % PALETTE.len()];
            let x0 = i as f64 + 0.15;
            let x1 = i as f64 + 0.85;
            chart
                .draw_series(std::iter::once(Rectangle::new(
                    [(x0, 0.0), (x1, s.mean)],
                    color.filled(),
                )))
                .map_err(plot_err)?;
            let xm = i as f64 + 0.5;
            chart
                .draw_series(std::iter::once(PathElement::new(
                    vec![(xm, s.ci95[0]), (xm, s.ci95[1])],
                    BLACK.stroke_width(2),
                )))
                .map_err(plot_err)?;
        }
        root.present().map_err(plot_err)?;
    }
    Ok(())
}

fn plot_err<E: std::fmt::Display>(e: E) -> anyhow::Error {
    anyhow::anyhow!("plotting: {e}")
}

/// Linear interpolation of a curve sorted by x; None outside its range.
fn interp(c: &[(f64, f64)], x: f64) -> Option<f64> {
    let first = c.first()?;
    if x < first.0 {
        return None;
    }
    for w in c.windows(2) {
        let ((x0, y0), (x1, y1)) = (w[0], w[1]);
        if x >= x0 && x <= x1 {
            let t = if x1 > x0 { (x - x0) / (x1 - x0) } else { 0.0 };
            return Some(y0 + t * (y1 - y0));
        }
    }
    c.last().filter(|l| (x - l.0).abs() < 1e-9).map(|l| l.1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn iqm_matches_scipy_trim_mean() {
        // scipy.stats.trim_mean([1, 2, 3, 4, 100, 7, 5, 6], 0.25) == 4.5
        assert_eq!(iqm(&[1.0, 2.0, 3.0, 4.0, 100.0, 7.0, 5.0, 6.0]), 4.5);
        // n = 3 cuts nothing: the mean.
        assert!((iqm(&[0.0, 0.3, 0.9]) - 0.4).abs() < 1e-12);
        // scipy.stats.trim_mean([0, 1, 2, 3, 10], 0.25) == 2.0 (cuts one from each end)
        assert_eq!(iqm(&[10.0, 0.0, 1.0, 2.0, 3.0]), 2.0);
    }

    #[test]
    fn stats_by_hand() {
        let s = stats(&[0.2, 0.4, 0.6]);
        assert!((s.mean - 0.4).abs() < 1e-12);
        assert!((s.sd - 0.2).abs() < 1e-12); // sqrt(((0.04 + 0 + 0.04) / 2))
        assert!(s.ci95[0] >= 0.2 && s.ci95[0] < 0.4 && s.ci95[1] > 0.4 && s.ci95[1] <= 0.6);
        assert_eq!(stats(&[0.2, 0.4, 0.6]), s, "seeded bootstrap");
        let one = stats(&[0.5]);
        assert_eq!((one.sd, one.ci95), (0.0, [0.5, 0.5]));
    }

    #[test]
    fn study_wide_sets_come_before_each_cells_set() {
        let study: Study = toml::from_str(
            r#"
            name = "t"
            scenarios = ["warehouse"]
            algos = ["ippo"]
            seeds = [4]
            set = ["ppo.update_epochs=2", "ppo.learning_rate=3e-4"]
            [budget]
            steps = 1000
            [overrides]
            a = ["ppo.learning_rate=1e-3"]
            "#,
        )
        .expect("a study file");
        let cells = study.cells(None);
        assert_eq!(cells.len(), 1);
        assert_eq!(
            cell_sets(&study, &cells[0]),
            [
                "seed=4",
                "run.total_timesteps=1000",
                "run.max_wall_secs=0",
                "ppo.update_epochs=2",
                "ppo.learning_rate=3e-4",
                "ppo.learning_rate=1e-3",
            ]
        );
        // The cell's set wins over the study's: the last `--set` of a key is the one kept.
        let cfg = cell_config(&study, &cells[0]).expect("the cell's config");
        assert_eq!(cfg.ppo.update_epochs, 2);
        assert_eq!(cfg.ppo.learning_rate, 1e-3);
        let bad: Study = toml::from_str(
            r#"
            name = "t"
            scenarios = ["warehouse"]
            algos = ["ippo"]
            seeds = [1]
            set = ["ppo.no_such_key=1"]
            [budget]
            steps = 1000
            "#,
        )
        .expect("a study file");
        assert!(check_configs(&bad, &bad.cells(None)).is_err());
    }

    #[test]
    fn every_study_file_resolves_every_cell() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("studies");
        let mut n = 0;
        for e in std::fs::read_dir(&dir).expect("the studies folder") {
            let path = e.expect("a folder entry").path();
            if path.extension().is_some_and(|x| x == "toml") {
                let study =
                    Study::load(&path).unwrap_or_else(|e| panic!("{}: {e:#}", path.display()));
                check_configs(&study, &study.cells(None))
                    .unwrap_or_else(|e| panic!("{}: {e:#}", path.display()));
                n += 1;
            }
        }
        assert!(n >= 10, "found {n} study files in {}", dir.display());
    }

    #[test]
    fn interp_by_hand() {
        let c = [(0.0, 0.0), (10.0, 1.0), (20.0, 0.0)];
        assert_eq!(interp(&c, 5.0), Some(0.5));
        assert_eq!(interp(&c, 15.0), Some(0.5));
        assert_eq!(interp(&c, 20.0), Some(0.0));
        assert_eq!(interp(&c, 21.0), None);
    }
}
