//! `boxpush study`: a two-cell grid trains, evaluates and tabulates; a rerun trains nothing and
//! prints the same table; an interrupted study resumes its cells from their checkpoints.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::os::unix::process::CommandExt;
use std::path::Path;
use std::process::{Command, Stdio};

use common::*;

fn study_toml(dir: &Path, steps: u64) -> std::path::PathBuf {
    let p = dir.join("study.toml");
    std::fs::write(
        &p,
        format!(
            r#"
name = "smoke"
scenarios = ["push-one"]
algos = ["ippo", "mappo"]
seeds = [1]
eval_episodes = 8

[budget]
steps = {steps}

[overrides]
small = ["rollout.num_envs=4", "rollout.num_steps=32", "run.checkpoint_interval=4"]
"#
        ),
    )
    .unwrap();
    p
}

fn run_study(cfg: &Path, out: &Path) -> (String, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_boxpush"))
        .args([
            "study",
            "--config",
            cfg.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ])
        .env("RAYON_NUM_THREADS", "1")
        .output()
        .unwrap();
    let (so, se) = (
        String::from_utf8_lossy(&o.stdout).to_string(),
        String::from_utf8_lossy(&o.stderr).to_string(),
    );
    assert!(o.status.success(), "study failed:\n{so}\n{se}");
    (so, se)
}

fn mtime(p: &Path) -> std::time::SystemTime {
    std::fs::metadata(p).unwrap().modified().unwrap()
}

#[test]
fn a_study_tabulates_its_cells_and_a_rerun_trains_nothing() {
    let dir = tmp("study");
    let cfg = study_toml(&dir, 2048);
    let out = dir.join("out");
    let (table, err) = run_study(&cfg, &out);
    assert!(err.contains("2 cells, 2 to train"), "{err}");
    for row in [
        "| ippo | preset | small | 1 |",
        "| mappo | preset | small | 1 |",
    ] {
        assert!(table.contains(row), "no row {row} in:\n{table}");
    }
    assert!(
        table.contains("equal env steps") && table.contains("equal wall time"),
        "{table}"
    );
    let md = std::fs::read_to_string(out.join("results.md")).unwrap();
    assert_eq!(md.trim(), table.trim());
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap();
    let groups = json["groups"].as_array().unwrap();
    assert_eq!(groups.len(), 2);
    for g in groups {
        for at in ["equal_steps", "equal_wall"] {
            for m in ["success", "boxes", "return"] {
                let s = &g[at][m]["stats"];
                assert_eq!(s["n"], 1, "{g}");
                for k in ["mean", "sd", "iqm"] {
                    assert!(s[k].is_number(), "{at}.{m}.{k} in {g}");
                }
                assert_eq!(s["ci95"].as_array().unwrap().len(), 2);
            }
        }
        assert!(g["env_steps"][0].as_u64().unwrap() >= 2048, "{g}");
    }
    for svg in ["push-one-curves.svg", "push-one-bars.svg"] {
        let text = std::fs::read_to_string(out.join(svg)).unwrap();
        assert!(text.contains("<svg") && text.contains("<polyline"), "{svg}");
    }
    let cell = out.join("cells/push-one__ippo__preset__small__s1");
    let before = mtime(&cell.join("metrics.jsonl"));

    let (again, err) = run_study(&cfg, &out);
    assert!(err.contains("0 to train, 2 done"), "{err}");
    assert_eq!(again, table, "a rerun prints the same table");
    assert_eq!(
        mtime(&cell.join("metrics.jsonl")),
        before,
        "a rerun trains nothing"
    );
}

#[test]
fn an_interrupted_study_resumes_its_cell_from_the_checkpoint() {
    let dir = tmp("study-resume");
    let cfg = study_toml(&dir, 400_000);
    let out = dir.join("out");
    let mut child = Command::new(env!("CARGO_BIN_EXE_boxpush"))
        .args([
            "study",
            "--config",
            cfg.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ])
        .env("RAYON_NUM_THREADS", "1")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .process_group(0)
        .spawn()
        .unwrap();
    let cell = out.join("cells/push-one__ippo__preset__small__s1");
    wait_until(120, "the first cell's second checkpoint", || {
        std::fs::read_dir(cell.join("checkpoints"))
            .map(|d| {
                d.flatten()
                    .filter(|e| e.path().extension().is_some_and(|x| x == "json"))
                    .count()
                    >= 2
            })
            .unwrap_or(false)
    });
    // Ctrl-C reaches the whole process group; SIGKILL is the harsher version of it.
    let pg = nix::unistd::Pid::from_raw(-(child.id() as i32));
    nix::sys::signal::kill(pg, nix::sys::signal::Signal::SIGKILL).unwrap();
    child.wait().unwrap();
    assert!(!cell.join("eval.json").exists());

    // Finish it with a smaller budget (the budget is resume-safe): the cell continues from
    // its checkpoint instead of starting over.
    let cfg = study_toml(&dir, 8192);
    let (table, err) = run_study(&cfg, &out);
    assert!(err.contains("2 to train"), "{err}");
    let log = std::fs::read_to_string(cell.join("train.log")).unwrap();
    assert!(
        log.contains("resum"),
        "the interrupted cell did not resume:\n{log}"
    );
    let (again, _) = run_study(&cfg, &out);
    assert_eq!(again, table);
}
