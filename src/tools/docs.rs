//! Man pages and shell completions, generated from the binary's own clap definitions.
//!
//! The Debian package build (`debian/build.sh`) runs `vscreen generate-docs DIR` (a
//! hidden subcommand) on the freshly built binary, so the pages and completions in the
//! package describe exactly the command line that binary parses: they cannot drift from
//! the code, because there is no second copy of it. The layout under `DIR`:
//!
//! ```text
//! man/man1/vscreen.1, vscreen-run.1, vscreen-profile-check.1, ... (one per subcommand)
//! completions/bash/vscreen  completions/zsh/_vscreen  completions/fish/vscreen.fish
//! ```

use std::path::Path;

use anyhow::Context;
use clap_complete::Shell;

/// The shells a package ships completions for, and the file name each one's loader
/// looks for (bash-completion: the command's name; zsh: `_NAME`; fish: `NAME.fish`).
pub fn completion_file_name(shell: Shell, bin: &str) -> String {
    match shell {
        Shell::Zsh => format!("_{bin}"),
        Shell::Fish => format!("{bin}.fish"),
        _ => bin.to_string(),
    }
}

/// Write `man/man1/BIN.1` and one page per visible subcommand (`BIN-SUB.1`, recursively),
/// each titled with the program's name and version (`.TH vscreen-run 1 "" "vscreen 0.1.0"`).
pub fn write_man_pages(cmd: clap::Command, out: &Path) -> anyhow::Result<()> {
    fn generate(cmd: clap::Command, dir: &Path, source: &str) -> std::io::Result<()> {
        for sub in cmd.get_subcommands().filter(|s| !s.is_hide_set()) {
            generate(sub.clone(), dir, source)?;
        }
        clap_mangen::Man::new(cmd)
            .source(source)
            .manual("vscreen manual")
            .generate_to(dir)
            .map(drop)
    }
    let dir = out.join("man/man1");
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let source = format!(
        "{} {}",
        cmd.get_name(),
        cmd.get_version().unwrap_or_default()
    );
    // as clap_mangen::generate_to: built, so that subcommands know their full names
    let mut cmd = cmd.disable_help_subcommand(true);
    cmd.build();
    generate(cmd, &dir, &source)
        .with_context(|| format!("writing man pages into {}", dir.display()))
}

/// Write bash, zsh and fish completions for `cmd` under `completions/SHELL/`.
pub fn write_completions(mut cmd: clap::Command, out: &Path) -> anyhow::Result<()> {
    let bin = cmd.get_name().to_string();
    for shell in [Shell::Bash, Shell::Zsh, Shell::Fish] {
        let dir = out.join("completions").join(shell.to_string());
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        let mut text = Vec::new();
        clap_complete::generate(shell, &mut cmd, &bin, &mut text);
        let path = dir.join(completion_file_name(shell, &bin));
        std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

/// The man pages and completions of one binary.
pub fn write_all(cmd: clap::Command, out: &Path) -> anyhow::Result<()> {
    write_man_pages(cmd.clone(), out)?;
    write_completions(cmd, out)
}
