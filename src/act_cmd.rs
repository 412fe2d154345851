//! `boxpush act`: query a policy server once, by hand.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::Args;

use crate::args::{ClientSecurity, runtime};

/// `boxpush act`.
#[derive(Args, Debug)]
pub struct ActArgs {
    /// Policy server URL.
    #[arg(long)]
    pub policy: String,
    /// JSON file: `{"obs": [[...per agent...], ...]}` for one env, or a list of such envs, or a
    /// flat list of floats.
    #[arg(long, required_unless_present = "describe")]
    pub obs_json: Option<PathBuf>,
    /// Use the mode instead of sampling.
    #[arg(long)]
    pub deterministic: bool,
    /// Print the policy's description (GetPolicyInfo) instead of acting.
    #[arg(long)]
    pub describe: bool,
    /// Seconds to keep retrying a server that is not reachable yet (errors retrying cannot
    /// fix, such as a refused certificate or token, end at once).
    #[arg(long, default_value_t = 10.0)]
    pub wait: f64,
    #[command(flatten)]
    pub sec: ClientSecurity,
}

fn read_obs(path: &std::path::Path) -> Result<Vec<f32>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let v: serde_json::Value = serde_json::from_str(&text).context("obs file is not JSON")?;
    let v = v.get("obs").cloned().unwrap_or(v);
    let mut flat = Vec::new();
    fn walk(v: &serde_json::Value, out: &mut Vec<f32>) -> Result<()> {
        match v {
            serde_json::Value::Array(a) => a.iter().try_for_each(|x| walk(x, out)),
            serde_json::Value::Number(n) => {
                out.push(n.as_f64().context("bad number")? as f32);
                Ok(())
            }
            other => bail!("obs must contain only numbers, found {other}"),
        }
    }
    walk(&v, &mut flat)?;
    Ok(flat)
}

/// Queries the policy once and prints the answer as JSON. Like the actor, it retries a
/// server that is not reachable yet (capped, jittered backoff, for `--wait` seconds) and
/// stops at once on errors retrying cannot fix.
pub fn act(a: ActArgs) -> Result<()> {
    let flat = match &a.obs_json {
        Some(p) => read_obs(p)?,
        None => Vec::new(),
    };
    let connect = a.sec.connect(&a.policy)?;
    runtime()?.block_on(async move {
        let deadline = std::time::Instant::now() + Duration::from_secs_f64(a.wait.max(0.0));
        let mut backoff = boxpush_actor::client::Backoff::new(
            Duration::from_millis(100),
            Duration::from_secs(2),
        );
        let (mut client, info) = loop {
            let attempt = async {
                let mut client = connect.policy().await?;
                let info = client
                    .get_policy_info(boxpush_proto::pb::PolicyInfoRequest {})
                    .await
                    .map_err(boxpush_actor::ActorError::from)?
                    .into_inner();
                Ok::<_, boxpush_actor::ActorError>((client, info))
            };
            match attempt.await {
                Ok(ok) => break ok,
                Err(e) if e.is_transient() && std::time::Instant::now() < deadline => {
                    tokio::time::sleep(backoff.next_delay()).await;
                }
                Err(e) => return Err(anyhow::Error::from(e)),
            }
        };
        if a.describe {
            println!(
                "{}",
                serde_json::json!({
                    "scenario": info.scenario,
                    "algo": info.algo,
                    "dist": info.dist,
                    "hierarchy": info.hierarchy,
                    "joint": info.joint,
                    "agents": info.agents,
                    "obs_dim": info.obs_dim,
                    "action_dim": info.action_dim,
                    "policy_version": info.policy_version,
                    "checkpoint": info.checkpoint,
                    "obs_layout": info.obs_layout.iter().map(|s| serde_json::json!({"name": s.name, "offset": s.offset, "len": s.len})).collect::<Vec<_>>(),
                })
            );
            return Ok(());
        }
        let per_env = (info.agents * info.obs_dim) as usize;
        let num_envs = if per_env > 0 {
            flat.len().div_ceil(per_env)
        } else {
            1
        };
        let r = client
            .act(boxpush_proto::pb::ActRequest {
                obs: flat,
                num_envs: num_envs as u32,
                deterministic: a.deterministic,
                seed: 0,
                plans: vec![],
            })
            .await
            .map_err(|s| anyhow::anyhow!("{:?}: {}", s.code(), s.message()))?
            .into_inner();
        let ad = info.action_dim as usize;
        let actions: Vec<Vec<f32>> = r.actions.chunks(ad.max(1)).map(|c| c.to_vec()).collect();
        println!(
            "{}",
            serde_json::json!({
                "policy_version": r.policy_version,
                "scenario": info.scenario,
                "hierarchy": info.hierarchy,
                "actions": actions,
                "assignment": r.plans.iter().map(|p| p.assignment.clone()).collect::<Vec<_>>(),
            })
        );
        Ok::<(), anyhow::Error>(())
    })
}
