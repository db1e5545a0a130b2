//! `vscreen`: the daemon, the operator's client and the engineering tools, one binary.
use clap::{CommandFactory, Parser, Subcommand};
use std::path::PathBuf;
use vscreen::{app, hmi, operator, tools};

#[derive(Parser)]
#[command(
    name = "vscreen",
    version,
    long_version = long_version(),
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
    /// Fit the model to the machine as built from a candump -L capture.
    Identify(tools::identify::Args),
    /// Run the control daemon (the real-time loop) on a CAN bus.
    Run(app::run::Args),
    /// Daemon and virtual prototype together on the in-process bus, in real time.
    Demo(app::demo::Args),
    /// The operators' web page and Prometheus metrics, a client of the control socket.
    Hmi(hmi::Args),
    /// Print a users-file line for the HMI (the password is read from standard input).
    HmiPasswd(hmi::PasswdArgs),
    #[command(flatten)]
    Operator(operator::cli::Command),
    /// Write the man pages and shell completions of this binary into DIR (used by the
    /// package build, `debian/build.sh`; hidden: not an operator's command).
    #[command(hide = true)]
    GenerateDocs {
        /// Output directory (`man/man1`, `man/man5` and `completions/SHELL` below it).
        dir: PathBuf,
    },
}

/// `vscreen --version`: the version, the commit it was built from (build.rs) and the
/// CANSimple dialects the daemon can speak to a drive (`[drive] protocol`).
fn long_version() -> &'static str {
    static TEXT: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    TEXT.get_or_init(|| {
        let dialects: Vec<String> = vscreen::can::cansimple::ProtocolVersion::ALL
            .iter()
            .map(|p| p.describe().to_string())
            .collect();
        format!(
            "{}\ncommit {}\nCANSimple dialects: {}",
            env!("CARGO_PKG_VERSION"),
            env!("VSCREEN_GIT_COMMIT"),
            dialects.join("; ")
        )
    })
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Simulate(a) => tools::simulate::run(a),
        Command::Efficiency(a) => tools::efficiency::run(a),
        Command::Optimize(a) => tools::optimize::run(a),
        Command::Identify(a) => tools::identify::run(a),
        Command::Run(a) => app::run::run(a),
        Command::Demo(a) => app::demo::run(a),
        Command::Hmi(a) => hmi::run(a),
        Command::HmiPasswd(a) => hmi::passwd(a),
        Command::Operator(c) => operator::cli::run(c),
        Command::GenerateDocs { dir } => tools::docs::write_all(Cli::command(), &dir),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) if vscreen::operator::cli::is_broken_pipe(&e) => {
            // `vscreen ... | head -1`: the reader has what it wanted
            std::process::ExitCode::SUCCESS
        }
        Err(e) => {
            // `{:#}`: the whole context chain on one line (which file, field or
            // interface, then why), and no backtrace: this is an operator's tool.
            eprintln!(
                "vscreen: error: {}",
                vscreen::operator::cli::error_chain(&e)
            );
            std::process::ExitCode::FAILURE
        }
    }
}
