//! `vscreen`: the daemon, the operator's client and the engineering tools, one binary.
use clap::{Parser, Subcommand};
use vscreen::{app, operator, tools};

#[derive(Parser)]
#[command(
    name = "vscreen",
    version,
    about = "Drive controller for a 1-DOF parallel vibrating screen"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Integrate the forward dynamics (the paper's drive case by default).
    #[command(after_help = "--plot writes the paper's Figs. 2, 4-8.")]
    Simulate(tools::simulate::Args),
    /// Global energy transfer efficiency f_p for a mass set.
    #[command(after_help = "--plot writes zeta_p(q) over one crank turn.")]
    Efficiency(tools::efficiency::Args),
    /// Optimize the link masses by differential evolution (paper section 5).
    #[command(
        after_help = "--plot writes Fig. 9 (best f_p per generation) and zeta_p(q) before/after; \
                      --config's masses are the \"before\" column."
    )]
    Optimize(tools::optimize::Args),
    /// Run the control daemon (the real-time loop) on a CAN bus.
    Run(app::run::Args),
    /// Daemon and virtual prototype together on the in-process bus, in real time.
    Demo(app::demo::Args),
    #[command(flatten)]
    Operator(operator::cli::Command),
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Simulate(a) => tools::simulate::run(a),
        Command::Efficiency(a) => tools::efficiency::run(a),
        Command::Optimize(a) => tools::optimize::run(a),
        Command::Run(a) => app::run::run(a),
        Command::Demo(a) => app::demo::run(a),
        Command::Operator(c) => operator::cli::run(c),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            // `{:#}`: the whole context chain on one line (which file, field or
            // interface, then why), and no backtrace: this is an operator's tool.
            eprintln!("vscreen: error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
