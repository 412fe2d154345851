//! The `boxpush` command line: thin parsing over the workspace crates.

mod bench_grpc;
mod certs_cmd;
mod dashboard;
mod dist_cmd;
mod metrics_http;
mod sim_cmd;
mod study_cmd;
mod train_cmd;

use clap::{Parser, Subcommand};

/// mimalloc instead of glibc's malloc: training allocates and frees tensors of the same few
/// sizes thousands of times a second; glibc returned the large ones to the kernel and paid a
/// page fault per page to get them back (≈10 % of an update in a profile), mimalloc keeps them.
#[global_allocator]
static ALLOC: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// Cooperative multi-robot box-pushing RL.
#[derive(Parser)]
#[command(name = "boxpush", version, about)]
struct Cli {
    /// Log format on stderr: `text` for people, `json` (one object per line) for machines.
    /// The level comes from RUST_LOG (default: info).
    #[arg(
        long,
        global = true,
        env = "BOXPUSH_LOG_FORMAT",
        default_value = "text",
        value_parser = ["text", "json"]
    )]
    log_format: String,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Simulator tools: list scenarios, roll out scripted policies, render episodes.
    #[command(subcommand)]
    Sim(sim_cmd::SimCmd),
    /// Benchmarks (JSON output).
    #[command(subcommand)]
    Bench(sim_cmd::BenchCmd),
    /// Train a policy.
    Train(train_cmd::TrainArgs),
    /// Evaluate a checkpoint.
    Eval(train_cmd::EvalArgs),
    /// Config tools.
    #[command(subcommand)]
    Config(ConfigCmd),
    /// Run the learner process (gRPC Learner + Policy services).
    Learner(dist_cmd::LearnerArgs),
    /// Run a rollout actor process.
    Actor(dist_cmd::ActorArgs),
    /// Serve a checkpoint's policy over gRPC.
    Serve(dist_cmd::ServeArgs),
    /// Query a policy server once.
    Act(dist_cmd::ActArgs),
    /// Make a private CA and TLS certificates signed by it (server, optional clients).
    Certs(certs_cmd::CertsArgs),
    /// Run a grid of training runs and tabulate their deterministic evals (resumable).
    Study(study_cmd::StudyArgs),
    /// Serve a live web dashboard over a folder of runs.
    Dashboard(dashboard::DashboardArgs),
}

#[derive(Subcommand)]
enum ConfigCmd {
    /// Print the effective training config as TOML.
    Show(train_cmd::ConfigArgs),
}

/// candle sizes its matmul thread pool from `RAYON_NUM_THREADS`, and without it re-reads
/// /proc/cpuinfo on every matmul (≈5 % of a training step in a profile). One thread is also the
/// faster setting for this project's small networks on 2 cores, and leaves the other core to
/// the simulator or a second process.
#[allow(unsafe_code)]
fn default_threads() {
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        // SAFETY: called first thing in main, before any other thread exists.
        unsafe { std::env::set_var("RAYON_NUM_THREADS", "1") };
    }
}

fn main() {
    default_threads();
    let cli = Cli::parse();
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let logs = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    if cli.log_format == "json" {
        logs.json().with_current_span(false).init();
    } else {
        logs.with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
            .init();
    }
    let result = match cli.cmd {
        Cmd::Sim(c) => sim_cmd::run_sim(c),
        Cmd::Bench(c) => sim_cmd::run_bench(c),
        Cmd::Train(a) => train_cmd::train(a),
        Cmd::Eval(a) => train_cmd::eval(a),
        Cmd::Config(ConfigCmd::Show(c)) => train_cmd::config_show(c),
        Cmd::Learner(a) => dist_cmd::learner(a),
        Cmd::Actor(a) => dist_cmd::actor(a),
        Cmd::Serve(a) => dist_cmd::serve(a),
        Cmd::Act(a) => dist_cmd::act(a),
        Cmd::Certs(a) => certs_cmd::certs(a),
        Cmd::Study(a) => study_cmd::study(a),
        Cmd::Dashboard(a) => dashboard::dashboard(a),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(2);
    }
}
