//! The `boxpush` command line: thin parsing over the workspace crates, one file per command
//! (`*_cmd.rs`) and the flags they share (`args.rs`).

mod act_cmd;
mod actor_cmd;
mod args;
mod bench_cmd;
mod bench_grpc;
mod certs_cmd;
mod config_cmd;
mod dashboard_cmd;
mod eval_cmd;
mod export_cmd;
mod health_cmd;
mod learner_cmd;
mod serve_cmd;
mod sim_cmd;
mod study_cmd;
mod train_cmd;

use clap::{Parser, Subcommand, ValueEnum};

/// mimalloc instead of glibc's malloc: training allocates and frees tensors of the same few
/// sizes thousands of times a second; glibc returned the large ones to the kernel and paid a
/// page fault per page to get them back, mimalloc keeps them.
#[global_allocator]
static ALLOC: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// Log formats on stderr.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum LogFormat {
    /// For people.
    Text,
    /// One JSON object per line, for machines.
    Json,
}

/// Cooperative multi-robot box-pushing RL.
#[derive(Parser)]
#[command(name = "boxpush", version, about)]
struct Cli {
    /// Log format on stderr. The level comes from RUST_LOG (default: info).
    #[arg(
        long,
        global = true,
        env = "BOXPUSH_LOG_FORMAT",
        default_value = "text",
        value_enum
    )]
    log_format: LogFormat,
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
    Bench(bench_cmd::BenchCmd),
    /// Train a policy.
    Train(train_cmd::TrainArgs),
    /// Evaluate a checkpoint.
    Eval(eval_cmd::EvalArgs),
    /// Export a checkpoint's policy as ONNX (with policy.json beside it).
    Export(export_cmd::ExportArgs),
    /// Config tools.
    #[command(subcommand)]
    Config(config_cmd::ConfigCmd),
    /// Run the learner process (gRPC Learner + Policy services).
    Learner(Box<learner_cmd::LearnerArgs>),
    /// Run a rollout actor process.
    Actor(actor_cmd::ActorArgs),
    /// Serve a checkpoint's policy over gRPC.
    Serve(Box<serve_cmd::ServeArgs>),
    /// Query a policy server once.
    Act(act_cmd::ActArgs),
    /// Ask a server's grpc.health.v1 whether it is serving (exit 0 when it is): a probe.
    Health(health_cmd::HealthArgs),
    /// Make a private CA and TLS certificates signed by it (server, optional clients).
    Certs(certs_cmd::CertsArgs),
    /// Run a grid of training runs and tabulate their deterministic evals (resumable).
    Study(study_cmd::StudyArgs),
    /// Serve a live web dashboard over a folder of runs.
    Dashboard(dashboard_cmd::DashboardArgs),
}

/// candle sizes its matmul thread pool from `RAYON_NUM_THREADS`, and without it re-reads
/// /proc/cpuinfo on every matmul. One thread is also the faster setting for this project's
/// small networks on 2 cores, and leaves the other core to the simulator or a second process.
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
    match cli.log_format {
        LogFormat::Json => logs.json().with_current_span(false).init(),
        LogFormat::Text => logs
            .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
            .init(),
    }
    let result = match cli.cmd {
        Cmd::Sim(c) => sim_cmd::run(c),
        Cmd::Bench(c) => bench_cmd::run(c),
        Cmd::Train(a) => train_cmd::train(a),
        Cmd::Eval(a) => eval_cmd::eval(a),
        Cmd::Export(a) => export_cmd::run(a),
        Cmd::Config(c) => config_cmd::run(c),
        Cmd::Learner(a) => learner_cmd::learner(*a),
        Cmd::Actor(a) => actor_cmd::actor(a),
        Cmd::Serve(a) => serve_cmd::serve(*a),
        Cmd::Act(a) => act_cmd::act(a),
        Cmd::Health(a) => health_cmd::health(a),
        Cmd::Certs(a) => certs_cmd::certs(a),
        Cmd::Study(a) => study_cmd::study(a),
        Cmd::Dashboard(a) => dashboard_cmd::dashboard(a),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(2);
    }
}
