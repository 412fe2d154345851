//! `boxpush serve`: the `Policy` service alone, from a checkpoint.

use std::net::SocketAddr;
use std::path::PathBuf;

use anyhow::Result;
use boxpush_server::serve_checkpoint;
use clap::Args;

use crate::args::{ServerSecurity, TransportArgs, runtime, signal_token};

/// `boxpush serve`.
#[derive(Args, Debug)]
pub struct ServeArgs {
    /// Checkpoint file, checkpoints/ folder or run folder.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Address.
    #[arg(long, default_value = "127.0.0.1:50052")]
    pub listen: SocketAddr,
    /// Concurrent Act requests one forward pass may combine (1 disables batching).
    #[arg(long, default_value_t = boxpush_server::DEFAULT_MAX_BATCH)]
    pub max_batch: usize,
    /// Observation entries beyond ±this are refused.
    #[arg(long, default_value_t = 1000.0)]
    pub max_abs_obs: f32,
    #[command(flatten)]
    pub transport: TransportArgs,
    #[command(flatten)]
    pub sec: ServerSecurity,
}

/// Serves a checkpoint's policy until a signal.
pub fn serve(a: ServeArgs) -> Result<()> {
    let net = a.sec.options(a.listen, a.transport.limits())?;
    let act = a.transport.act(a.max_batch, a.max_abs_obs);
    runtime()?
        .block_on(async move { serve_checkpoint(&a.checkpoint, net, act, signal_token()).await })?;
    Ok(())
}
