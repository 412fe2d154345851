//! The `boxpush` command line: thin parsing over the workspace crates.

mod sim_cmd;

use clap::{Parser, Subcommand};

/// Cooperative multi-robot box-pushing RL.
#[derive(Parser)]
#[command(name = "boxpush", version, about)]
struct Cli {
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
}

fn main() {
    let cli = Cli::parse();
    let result = match cli.cmd {
        Cmd::Sim(c) => sim_cmd::run_sim(c),
        Cmd::Bench(c) => sim_cmd::run_bench(c),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(2);
    }
}
