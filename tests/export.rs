//! `boxpush export` over real files: train a short checkpoint, export it, and require
//! onnxruntime (through `examples/python/act_onnx.py`) to act as `Policy.Act` does, on random
//! and recorded observations and, for hierarchical policies, over whole episodes with the
//! plan carried from step to step. Every exported file passes `onnx.checker` (full check).
//!
//! The reference is the policy `Policy.Act` serves: a checkpoint's [`Agent`], acting
//! deterministically, with fresh plans (as `boxpush act` sends none) or carried ones.
#![allow(clippy::unwrap_used)]

mod common;

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Arc;

use boxpush_learner::checkpoint;
use boxpush_policy::agent::{Agent, build_agent};
use boxpush_policy::hierarchy::Plan;
use boxpush_policy::model::import;
use boxpush_sim::{Scenario, VecEnv, VecEnvConfig};
use rand::{Rng, SeedableRng};
use serde_json::{Value, json};

use common::{tmp, tool};

/// Largest allowed |onnxruntime − Policy.Act| on actions and distribution parameters.
const TOL: f32 = 1e-5;

fn boxpush(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_boxpush"))
        .args(args)
        .env("RAYON_NUM_THREADS", "1")
        .env("NO_COLOR", "1")
        .output()
        .unwrap()
}

fn ok(out: std::process::Output, what: &str) -> String {
    assert!(
        out.status.success(),
        "{what} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

/// A short training run (two updates) in `dir/run`.
fn train(dir: &Path, args: &[&str]) -> PathBuf {
    let run = dir.join("run");
    let run_s = run.display().to_string();
    let mut a = vec![
        "train",
        "--inline",
        "--quiet",
        "--run-dir",
        &run_s,
        "--set",
        "rollout.num_envs=4",
        "--set",
        "rollout.num_steps=32",
        "--set",
        "run.total_timesteps=256",
    ];
    a.extend_from_slice(args);
    ok(boxpush(&a), "train");
    run
}

/// `boxpush export` of `run` into `dir/onnx/policy.onnx`; the folder.
fn export(dir: &Path, run: &Path) -> PathBuf {
    let out = dir.join("onnx");
    let model = out.join("policy.onnx").display().to_string();
    let summary = ok(
        boxpush(&[
            "export",
            "--checkpoint",
            &run.display().to_string(),
            "--out",
            &model,
        ]),
        "export",
    );
    let v: Value = serde_json::from_str(summary.trim()).unwrap();
    eprintln!("export took {:.3} s", v["seconds"].as_f64().unwrap());
    out
}

fn python(args: &[&str], stdin: Option<&str>) -> String {
    let mut child = Command::new(tool("python"))
        .args(args)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let input = stdin.unwrap_or("").to_string();
    let mut sin = child.stdin.take().unwrap();
    let writer = std::thread::spawn(move || sin.write_all(input.as_bytes()));
    let out = child.wait_with_output().unwrap();
    writer.join().unwrap().unwrap();
    ok(out, &format!("python {args:?}"))
}

fn script() -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("examples/python/act_onnx.py")
        .display()
        .to_string()
}

/// Every ONNX file in `dir` passes `onnx.checker.check_model(full_check=True)`; their
/// descriptions (inputs, outputs, metadata), by file name.
fn check_models(dir: &Path) -> Vec<Value> {
    let mut files: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "onnx"))
        .map(|p| p.display().to_string())
        .collect();
    files.sort();
    let checker = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/check_onnx.py");
    let mut args = vec![checker.display().to_string()];
    args.extend(files);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    python(&args, None)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

/// The checkpoint's policy, as `Policy.Act` builds it.
fn load_agent(run: &Path) -> (Agent, Arc<dyn Scenario>) {
    let path = checkpoint::resolve(run).unwrap();
    let (meta, _) = checkpoint::load(&path).unwrap();
    let sc = boxpush_sim::scenarios::build(&meta.config.scenario, meta.config.env.clone()).unwrap();
    let (vm, agent) = build_agent(&meta.config.arch(), sc.spec(), &meta.config.hierarchy).unwrap();
    import(&vm, "", &std::fs::read(&path).unwrap()).unwrap();
    (agent, sc)
}

/// What `Policy.Act` answers (deterministic) for `obs` of `plans.len()` envs: actions, the
/// distribution's two parameters, and the plans' assignments.
struct Answer {
    actions: Vec<f32>,
    params: (Vec<f32>, Vec<f32>),
    assignment: Vec<Vec<i32>>,
}

fn rust_act(agent: &Agent, obs: &[f32], plans: &mut [Plan]) -> Answer {
    let mut rng = rand::rngs::StdRng::seed_from_u64(0);
    let (step, _) = agent.act(obs, plans, &mut rng, true).unwrap();
    Answer {
        params: agent.actor().dist_params(&step.obs).unwrap(),
        actions: step.actions,
        assignment: plans.iter().map(|p| p.assignment.clone()).collect(),
    }
}

/// Random raw observations of `envs` envs: values in ±1.5, a third of them 0/1 (so the flags
/// the hierarchy reads are on about a third of the time).
fn random_obs(sc: &dyn Scenario, envs: usize, seed: u64) -> Vec<f32> {
    let spec = sc.spec();
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    (0..envs * spec.agents * spec.obs_dim)
        .map(|_| {
            let x: f32 = rng.random_range(-1.5..1.5);
            if x > 0.5 {
                1.0
            } else if x < -1.0 {
                0.0
            } else {
                x
            }
        })
        .collect()
}

/// `steps` steps of `envs` envs driven by the policy itself (deterministic, plans carried
/// as a client that sends them back): each step's raw observations and the answer.
fn record(
    agent: &Agent,
    sc: &Arc<dyn Scenario>,
    envs: usize,
    steps: usize,
    seed: u64,
) -> Vec<(Vec<f32>, Answer)> {
    let mut env = VecEnv::new(
        sc.clone(),
        VecEnvConfig {
            num_envs: envs,
            seed,
            group_size: 1,
            threads: 1,
        },
    )
    .unwrap();
    let mut plans = vec![Plan::default(); envs];
    let mut out = Vec::with_capacity(steps);
    for _ in 0..steps {
        let obs = env.obs.clone();
        let a = rust_act(agent, &obs, &mut plans);
        for (i, p) in plans.iter().enumerate() {
            if !p.assignment.is_empty() {
                env.set_targets(i, &p.targets());
            }
        }
        env.step(&a.actions).unwrap();
        out.push((obs, a));
    }
    out
}

fn floats(v: &Value) -> Vec<f32> {
    v.as_array()
        .unwrap()
        .iter()
        .flat_map(|r| {
            r.as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap() as f32)
        })
        .collect()
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

fn assignments(v: &Value) -> Vec<Vec<i32>> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|r| {
            r.as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_i64().unwrap() as i32)
                .collect()
        })
        .collect()
}

/// Compares one printed answer with the reference; the largest action and parameter diffs.
fn compare(got: &Value, want: &Answer, names: (&str, &str), what: &str) -> (f32, f32) {
    let hierarchical = !want.assignment.iter().all(Vec::is_empty);
    if hierarchical {
        let got_a = assignments(&got["assignment"]);
        let bad: Vec<usize> = (0..got_a.len())
            .filter(|&e| got_a[e] != want.assignment[e])
            .collect();
        assert!(
            bad.is_empty(),
            "{what}: {} of {} envs assigned differently, first env {}: {:?} vs {:?}",
            bad.len(),
            got_a.len(),
            bad[0],
            got_a[bad[0]],
            want.assignment[bad[0]]
        );
    } else {
        assert_eq!(got["assignment"], json!([]), "{what}");
    }
    let da = max_diff(&floats(&got["actions"]), &want.actions);
    let dp = max_diff(&floats(&got[names.0]), &want.params.0)
        .max(max_diff(&floats(&got[names.1]), &want.params.1));
    assert!(
        da <= TOL && dp <= TOL,
        "{what}: actions {da:e}, params {dp:e}"
    );
    (da, dp)
}

fn param_names(dist: &str) -> (&'static str, &'static str) {
    if dist == "beta" {
        ("alpha", "beta")
    } else {
        ("mean", "log_std")
    }
}

/// One architecture end to end. Returns the onnx folder, the agent and scenario, for more
/// checks by the caller.
fn case(name: &str, args: &[&str]) -> (PathBuf, Agent, Arc<dyn Scenario>) {
    let dir = tmp(&format!("export-{name}"));
    let run = train(&dir, args);
    case_of(name, &dir, &run)
}

/// [`case`] on a run already trained in `dir`.
fn case_of(name: &str, dir: &Path, run: &Path) -> (PathBuf, Agent, Arc<dyn Scenario>) {
    let onnx = export(dir, run);
    let (agent, sc) = load_agent(run);
    let described = check_models(&onnx);
    let spec = sc.spec();
    let low = &described[0];
    assert_eq!(
        low["inputs"]["obs"],
        json!(["batch", spec.agents, spec.obs_dim])
    );
    let hierarchical = agent.hierarchy().is_some();
    assert_eq!(
        low["inputs"].get("assignment").is_some(),
        hierarchical,
        "{low}"
    );
    let meta = &low["metadata"];
    let dist = meta["dist"].as_str().unwrap().to_string();
    for key in [
        "scenario",
        "algo",
        "dist",
        "obs_layout",
        "action_low",
        "action_high",
        "policy_version",
        "config_hash",
        "boxpush_version",
    ] {
        assert!(meta.get(key).is_some(), "metadata lacks {key}: {meta}");
    }
    let layout: Value = serde_json::from_str(meta["obs_layout"].as_str().unwrap()).unwrap();
    assert_eq!(layout.as_array().unwrap().len(), spec.obs_layout.len());
    let names = param_names(&dist);
    let model = onnx.display().to_string();

    // 1,000 random and 1,000 recorded observations, each decided afresh (as `boxpush act`).
    let per_env = spec.agents * spec.obs_dim;
    let random = random_obs(sc.as_ref(), 1000, 7);
    let recorded = record(&agent, &sc, 8, 125, 11);
    let rec_obs: Vec<f32> = recorded.iter().flat_map(|(o, _)| o.clone()).collect();
    let mut report = format!("EXPORT-DIFF {name} dist={dist}");
    for (what, obs) in [("random", random), ("recorded", rec_obs)] {
        let file = dir.join(format!("{what}.json"));
        std::fs::write(&file, json!({ "obs": obs }).to_string()).unwrap();
        let out = python(
            &[
                &script(),
                "--model",
                &model,
                "--obs-json",
                &file.display().to_string(),
                "--with-dist",
            ],
            None,
        );
        let got: Value = serde_json::from_str(out.trim()).unwrap();
        let mut plans = vec![Plan::default(); obs.len() / per_env];
        let want = rust_act(&agent, &obs, &mut plans);
        let (da, dp) = compare(&got, &want, names, &format!("{name} {what}"));
        report += &format!(" {what}: action={da:.2e} params={dp:.2e}");
    }
    // The recorded steps again as one episode stream, plans carried by the script.
    if hierarchical {
        let lines: String = recorded
            .iter()
            .map(|(o, _)| json!({ "obs": o }).to_string() + "\n")
            .collect();
        let out = python(
            &[
                &script(),
                "--model",
                &model,
                "--episode",
                "-",
                "--with-dist",
            ],
            Some(&lines),
        );
        let (mut da, mut dp) = (0f32, 0f32);
        let got: Vec<Value> = out
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        assert_eq!(got.len(), recorded.len());
        for (t, (g, (_, want))) in got.iter().zip(&recorded).enumerate() {
            let (a, p) = compare(g, want, names, &format!("{name} episode step {t}"));
            da = da.max(a);
            dp = dp.max(p);
        }
        report += &format!(" episodes: action={da:.2e} params={dp:.2e}");
    }
    eprintln!("{report}");
    (onnx, agent, sc)
}

#[test]
fn ippo_mlp_normal_and_beta() {
    // A log-std cap at the initial log-std: it binds once the entropy bonus raises the std.
    case(
        "ippo-normal",
        &[
            "--scenario",
            "pair-large",
            "--algo",
            "ippo",
            "--dist",
            "normal",
            "--set",
            "model.max_log_std=-0.5",
        ],
    );
    case(
        "ippo-beta",
        &[
            "--scenario",
            "pair-large",
            "--algo",
            "ippo",
            "--dist",
            "beta",
        ],
    );
}

#[test]
fn mappo_with_robot_ids_normal_and_beta() {
    for dist in ["normal", "beta"] {
        case(
            &format!("mappo-{dist}"),
            &[
                "--scenario",
                "pair-large",
                "--algo",
                "mappo",
                "--dist",
                dist,
                "--set",
                "model.agent_id=true",
            ],
        );
    }
}

#[test]
fn gppo_graph_layer_normal_and_beta() {
    case(
        "gppo-normal",
        &[
            "--scenario",
            "pair-large",
            "--algo",
            "gppo",
            "--dist",
            "normal",
        ],
    );
    // Four robots and a communication radius: edges that are cut.
    case(
        "gppo-beta",
        &[
            "--scenario",
            "transport",
            "--algo",
            "gppo",
            "--dist",
            "beta",
            "--set",
            "model.comm_radius=1.0",
        ],
    );
}

#[test]
fn hetgppo_per_robot_normal_and_beta() {
    case(
        "hetgppo-normal",
        &[
            "--scenario",
            "transport",
            "--algo",
            "hetgppo",
            "--dist",
            "normal",
        ],
    );
    case(
        "hetgppo-beta",
        &[
            "--scenario",
            "pair-large",
            "--algo",
            "hetgppo",
            "--dist",
            "beta",
        ],
    );
}

/// The default warehouse policy (IPPO, Beta, an MLP under the scripted hierarchy), and the
/// entity encoder under the same hierarchy with a Normal.
#[test]
fn warehouse_scripted_hierarchy_mlp_and_entity_encoder() {
    let (onnx, _, _) = case("warehouse", &["--scenario", "warehouse"]);
    let spec: Value =
        serde_json::from_str(&std::fs::read_to_string(onnx.join("policy.json")).unwrap()).unwrap();
    let hl = &spec["high_level"];
    assert_eq!(hl["kind"], "scripted");
    assert_eq!(hl["decide_every"], 25);
    assert_eq!(hl["hysteresis"]["keep_bonus"], 0.0);
    assert_eq!(
        hl["idle"], "large",
        "the policy's own idle help, not training's"
    );
    assert!(
        hl["assignment"]["cost"]
            .as_str()
            .unwrap()
            .contains("goal_weight")
    );
    // `boxpush act --deterministic` against `boxpush serve` and the script print the same
    // JSON: the same keys, the same assignments, the actions within the tolerance.
    let dir = onnx.parent().unwrap();
    let port = common::free_port();
    let _serve = common::spawn(
        &[
            "serve",
            "--checkpoint",
            &dir.join("run").display().to_string(),
            "--listen",
            &format!("127.0.0.1:{port}"),
        ],
        &dir.join("serve.log"),
    );
    let obs: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("recorded.json")).unwrap()).unwrap();
    let few = dir.join("few.json");
    let first: Vec<Value> = obs["obs"].as_array().unwrap()[..16 * 4 * 110].to_vec();
    std::fs::write(&few, json!({ "obs": first }).to_string()).unwrap();
    let few_s = few.display().to_string();
    let url = format!("http://127.0.0.1:{port}");
    let served = ok(
        boxpush(&[
            "act",
            "--policy",
            &url,
            "--obs-json",
            &few_s,
            "--deterministic",
        ]),
        "act",
    );
    let model = onnx.display().to_string();
    let scripted = python(&[&script(), "--model", &model, "--obs-json", &few_s], None);
    let (served, scripted): (Value, Value) = (
        serde_json::from_str(served.trim()).unwrap(),
        serde_json::from_str(scripted.trim()).unwrap(),
    );
    let keys = |v: &Value| v.as_object().unwrap().keys().cloned().collect::<Vec<_>>();
    assert_eq!(keys(&served), keys(&scripted));
    for k in ["assignment", "hierarchy", "policy_version", "scenario"] {
        assert_eq!(served[k], scripted[k], "{k}");
    }
    let d = max_diff(&floats(&served["actions"]), &floats(&scripted["actions"]));
    assert!(d <= TOL, "served against the script: {d}");
    case(
        "warehouse-entity",
        &[
            "--scenario",
            "warehouse",
            "--dist",
            "normal",
            "--set",
            "model.encoder=entity",
        ],
    );
}

/// A learned high level, deciding jointly (the default) and robot by robot with pairing.
#[test]
fn warehouse_learned_hierarchy_joint_and_paired() {
    let (onnx, _, _) = case(
        "learned-joint",
        &["--scenario", "warehouse", "--hierarchy", "learned"],
    );
    assert!(onnx.join("policy-high.onnx").is_file());
    // `hierarchy.joint` cannot be set with --set or --config (it is absent from the presets),
    // so the second run trains from a resolved config with it turned off.
    let dir = tmp("export-learned-paired");
    let first = train(
        &dir,
        &[
            "--scenario",
            "warehouse",
            "--dist",
            "normal",
            "--hierarchy",
            "learned",
        ],
    );
    let mut cfg: Value =
        serde_json::from_str(&std::fs::read_to_string(first.join("config.json")).unwrap()).unwrap();
    cfg["config"]["hierarchy"]["joint"] = json!(false);
    let file = dir.join("config.json");
    std::fs::write(&file, cfg.to_string()).unwrap();
    let run = dir.join("paired");
    ok(
        boxpush(&[
            "train",
            "--inline",
            "--quiet",
            "--config-json",
            &file.display().to_string(),
            "--run-dir",
            &run.display().to_string(),
        ]),
        "train",
    );
    let (onnx, _, _) = case_of("learned-paired", &dir, &run);
    let spec: Value =
        serde_json::from_str(&std::fs::read_to_string(onnx.join("policy.json")).unwrap()).unwrap();
    assert_eq!(spec["high_level"]["joint"], false);
}

/// Per env, its first episode's length, delivered, large and small fractions, success.
type Episode = (u32, f32, f32, f32, bool);

/// What one pass of 20 warehouse episodes gave.
struct Drive {
    outcome: Vec<Episode>,
    steps: usize,
    /// Steps on which the script's assignment of some env was not the policy's.
    differ: usize,
    /// The largest |script − policy| action on the steps where they agreed.
    worst: f32,
}

/// Runs 20 envs (`boxpush eval --seed 0`'s seeds) until each has finished an episode, with
/// `act_onnx.py --episode -` answering every step through a pipe and the policy answering the
/// same observations with its own carried plans; the script's actions drive the simulator
/// when `script_drives`, the policy's otherwise.
fn drive(onnx: &Path, agent: &Agent, sc: &Arc<dyn Scenario>, script_drives: bool) -> Drive {
    let envs = 20;
    let cfg = VecEnvConfig {
        num_envs: envs,
        seed: 1 << 40,
        group_size: 1,
        threads: 1,
    };
    let mut child = Command::new(tool("python"))
        .args([
            &script(),
            "--model",
            &onnx.display().to_string(),
            "--episode",
            "-",
        ])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut sin = child.stdin.take().unwrap();
    let mut sout = BufReader::new(child.stdout.take().unwrap());
    let mut env = VecEnv::new(sc.clone(), cfg).unwrap();
    let mut plans = vec![Plan::default(); envs];
    let mut done: Vec<Option<Episode>> = vec![None; envs];
    let (mut worst, mut steps, mut differ) = (0f32, 0usize, 0usize);
    while done.iter().any(Option::is_none) {
        let obs = env.obs.clone();
        writeln!(sin, "{}", json!({ "obs": obs })).unwrap();
        sin.flush().unwrap();
        let mut line = String::new();
        sout.read_line(&mut line).unwrap();
        let got: Value = serde_json::from_str(&line).unwrap();
        let actions = floats(&got["actions"]);
        let mine = rust_act(agent, &obs, &mut plans);
        let theirs = assignments(&got["assignment"]);
        if theirs == mine.assignment {
            worst = worst.max(max_diff(&actions, &mine.actions));
        } else {
            differ += 1;
        }
        let (a, targets) = if script_drives {
            (actions, theirs)
        } else {
            (mine.actions, mine.assignment)
        };
        for (i, t) in targets.iter().enumerate() {
            let t: Vec<Option<usize>> = t.iter().map(|&b| usize::try_from(b).ok()).collect();
            env.set_targets(i, &t);
        }
        env.step(&a).unwrap();
        for ep in env.drain_episodes() {
            if done[ep.env].is_none() {
                done[ep.env] = Some((
                    ep.length,
                    ep.delivered_frac,
                    ep.large_frac,
                    ep.small_frac,
                    ep.success,
                ));
            }
        }
        steps += 1;
    }
    drop(sin);
    let _ = child.wait();
    Drive {
        outcome: done.into_iter().map(Option::unwrap).collect(),
        steps,
        differ,
        worst,
    }
}

/// 20 deterministic warehouse episodes of `boxpush eval`'s seeds, with `act_onnx.py` answering
/// every step through a pipe: on the policy's own episodes (the policy drives) the script's
/// plans and actions are the policy's at every step, so it delivers the same boxes; driving
/// the simulator itself it agrees with the policy at every step it reaches. A trained
/// checkpoint can be given in `BOXPUSH_EXPORT_CHECKPOINT` (otherwise a two-update one is
/// trained).
///
/// The two passes' deliveries are not compared: the actions differ by ~1e-7 (the products'
/// summation order), and contact dynamics amplify that over hundreds of steps, so the
/// script-driven episodes leave the policy's (measured on a 5.8 M-step checkpoint: 10 of 20
/// episodes ended differently; 9.33 boxes' worth delivered by the script against 8.83).
#[test]
fn warehouse_episodes_through_the_script() {
    let dir = tmp("export-episodes");
    let run = match std::env::var_os("BOXPUSH_EXPORT_CHECKPOINT") {
        Some(p) => PathBuf::from(p),
        None => train(&dir, &["--scenario", "warehouse"]),
    };
    let onnx = export(&dir, &run);
    let (agent, sc) = load_agent(&run);
    for script_drives in [false, true] {
        let d = drive(&onnx, &agent, &sc, script_drives);
        let delivered: f32 = d.outcome.iter().map(|e| e.1).sum();
        eprintln!(
            "EXPORT-EPISODES script_drives={script_drives}: {} steps, assignment differed on {}, max action diff {:.2e}, {delivered:.2} boxes' worth delivered over 20 episodes: {:?}",
            d.steps, d.differ, d.worst, d.outcome
        );
        assert_eq!(d.differ, 0, "the script's plans left the policy's");
        assert!(d.worst <= TOL, "{}", d.worst);
    }
}

/// Bad input: an error that says what is wrong, and no file written.
#[test]
fn bad_checkpoints_get_clear_errors_and_leave_nothing_behind() {
    let dir = tmp("export-errors");
    let empty = dir.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let out = dir.join("out/policy.onnx");
    let o = out.display().to_string();
    let err = |run: &Path| {
        let r = boxpush(&[
            "export",
            "--checkpoint",
            &run.display().to_string(),
            "--out",
            &o,
        ]);
        assert!(!r.status.success());
        String::from_utf8_lossy(&r.stderr).into_owned()
    };
    assert!(err(&empty).contains("no checkpoint"), "{}", err(&empty));
    let run = train(&dir, &["--scenario", "pair-large"]);
    let st = checkpoint::resolve(&run).unwrap();
    // A corrupt tensor file.
    let good = std::fs::read(&st).unwrap();
    std::fs::write(&st, &good[..good.len() / 2]).unwrap();
    let e = err(&run);
    assert!(e.contains("is corrupt"), "{e}");
    std::fs::write(&st, &good).unwrap();
    // A config naming an encoder this build does not know.
    let js = st.with_extension("json");
    let text = std::fs::read_to_string(&js).unwrap();
    let mut v: Value = serde_json::from_str(&text).unwrap();
    v["config"]["model"]["encoder"] = json!("transformer");
    std::fs::write(&js, v.to_string()).unwrap();
    let e = err(&run);
    assert!(e.contains("architecture"), "{e}");
    std::fs::write(&js, &text).unwrap();
    // An opset outside the supported range is refused by the parser.
    let r = boxpush(&[
        "export",
        "--checkpoint",
        &run.display().to_string(),
        "--out",
        &o,
        "--opset",
        "9",
    ]);
    assert!(!r.status.success());
    assert!(!out.exists() && !out.with_extension("json").exists());
    let leftovers: Vec<_> = std::fs::read_dir(dir.join("out"))
        .map(|d| d.map(|e| e.unwrap().path()).collect())
        .unwrap_or_default();
    assert!(leftovers.is_empty(), "{leftovers:?}");
    // A policy whose box-assignment layer routes boxes around shelves is refused, with the
    // way out named: policy.json does not describe routes.
    let clutter = train(&dir.join("clutter"), &["--scenario", "warehouse-clutter"]);
    let e = err(&clutter);
    assert!(e.contains("hierarchy.sub_goals = false"), "{e}");
    assert!(!out.exists());
    // And the same checkpoint exports at the lowest and highest opsets.
    for opset in ["13", "21"] {
        let sub = dir.join(format!("opset{opset}"));
        let model = sub.join("policy.onnx").display().to_string();
        ok(
            boxpush(&[
                "export",
                "--checkpoint",
                &run.display().to_string(),
                "--out",
                &model,
                "--opset",
                opset,
            ]),
            "export",
        );
        let d = check_models(&sub);
        assert_eq!(d[0]["opset"].as_i64().unwrap().to_string(), opset);
    }
}
