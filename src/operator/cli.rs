//! Operator commands: status, start, stop, fault-reset, profile (being written).

/// Operator subcommands (flattened into `vscreen`'s).
#[derive(clap::Subcommand, Debug)]
pub enum Command {
    /// Print the daemon's state.
    Status {},
}

/// Run an operator command.
pub fn run(_cmd: Command) -> anyhow::Result<()> {
    anyhow::bail!("operator commands are not implemented yet")
}
