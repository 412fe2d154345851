//! `boxpush config show` and `boxpush config keys`.

use anyhow::Result;
use clap::Subcommand;

use crate::args::ConfigArgs;

/// Config subcommands.
#[derive(Subcommand)]
pub enum ConfigCmd {
    /// Print the effective training config as TOML.
    Show(ConfigArgs),
    /// Print the table of renamed config keys (old spellings keep working, with a warning).
    Keys,
}

/// Runs a `config` subcommand.
pub fn run(c: ConfigCmd) -> Result<()> {
    match c {
        ConfigCmd::Show(a) => print!("{}", a.resolve()?.to_toml()?),
        ConfigCmd::Keys => print!("{}", boxpush_learner::config::keys::table()),
    }
    Ok(())
}
