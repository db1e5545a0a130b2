//! `vscreen demo` (being written).

/// Command-line arguments.
#[derive(clap::Args, Debug)]
pub struct Args {}

/// Run the command.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("vscreen demo is not implemented yet")
}
