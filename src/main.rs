//! `vscreen`: the daemon and the engineering tools, one binary.
use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "vscreen", version, about = "Drive controller for a 1-DOF parallel vibrating screen")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Integrate the forward dynamics (the paper's drive case by default).
    Simulate(vscreen::tools::simulate::Args),
    /// Global energy transfer efficiency f_p for a mass set.
    Efficiency(vscreen::tools::efficiency::Args),
    /// Optimize the link masses by differential evolution (paper section 5).
    Optimize(vscreen::tools::optimize::Args),
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Simulate(a) => vscreen::tools::simulate::run(a),
        Command::Efficiency(a) => vscreen::tools::efficiency::run(a),
        Command::Optimize(a) => vscreen::tools::optimize::run(a),
    }
}
