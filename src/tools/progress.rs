//! Progress on long work: a bar with the rate and the time left, on a terminal only.
//!
//! Commands that can run for minutes (`vscreen simulate` on a long span, `vscreen demo
//! --simulated` for a simulated day, identification on a long capture) draw an
//! [indicatif] bar on stderr. It is drawn only when both stdout and stderr are
//! terminals and the user did not ask for `--quiet` or `--json`: a pipe, a file, a
//! journal or a script gets nothing but the command's own output. A hidden bar costs a
//! branch per update, so callers may update it from a loop; they still update it only
//! every few thousand iterations, since indicatif takes the time on every call.
//!
//! ```no_run
//! use vscreen::tools::progress::Progress;
//! let steps = 1_000_000u64;
//! let bar = Progress::new(steps, "steps", Progress::wanted(false));
//! for i in 0..steps {
//!     if i % 4096 == 0 {
//!         bar.set(i);
//!     }
//! }
//! bar.finish();
//! ```

use std::io::IsTerminal;

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

/// The rule of [`Progress::wanted`], on given facts.
pub fn wanted_for(quiet: bool, stdout_is_terminal: bool, stderr_is_terminal: bool) -> bool {
    !quiet && stdout_is_terminal && stderr_is_terminal
}

/// A progress bar that may be hidden (then every call does nothing).
#[derive(Debug)]
pub struct Progress {
    bar: Option<ProgressBar>,
}

impl Progress {
    /// Whether a bar should be drawn: not `quiet` (`--quiet`, `--json`), and both stdout
    /// and stderr are terminals.
    pub fn wanted(quiet: bool) -> bool {
        wanted_for(
            quiet,
            std::io::stdout().is_terminal(),
            std::io::stderr().is_terminal(),
        )
    }

    /// A bar over `total` units named `unit` ("steps", "s simulated"), drawn on stderr
    /// when `show` (normally [`Progress::wanted`]), with the rate and the time left.
    pub fn new(total: u64, unit: &str, show: bool) -> Progress {
        if !show {
            return Progress { bar: None };
        }
        let bar = ProgressBar::with_draw_target(Some(total), ProgressDrawTarget::stderr());
        let template = format!(
            "{{bar:20}} {{human_pos}}/{{human_len}} {unit} | {{per_sec}} | {{eta}} left | {{msg}}"
        );
        if let Ok(style) = ProgressStyle::with_template(&template) {
            bar.set_style(style.progress_chars("=> "));
        }
        Progress { bar: Some(bar) }
    }

    /// A bar that draws nothing, whatever the terminal.
    pub fn hidden() -> Progress {
        Progress { bar: None }
    }

    /// Whether this bar draws.
    pub fn is_visible(&self) -> bool {
        self.bar.is_some()
    }

    /// Set the position (units done so far).
    pub fn set(&self, done: u64) {
        if let Some(b) = &self.bar {
            b.set_position(done);
        }
    }

    /// Set the free text after the numbers (state, speed, ...).
    pub fn message(&self, text: impl Into<std::borrow::Cow<'static, str>>) {
        if let Some(b) = &self.bar {
            b.set_message(text);
        }
    }

    /// Remove the bar from the terminal (the command's output follows).
    pub fn finish(&self) {
        if let Some(b) = &self.bar {
            b.finish_and_clear();
        }
    }
}

impl Drop for Progress {
    fn drop(&mut self) {
        // an early return (an error) must not leave a half-drawn bar behind
        self.finish();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn drawn_only_on_a_terminal_and_not_quiet() {
        assert!(wanted_for(false, true, true));
        assert!(!wanted_for(true, true, true), "--quiet / --json");
        assert!(!wanted_for(false, false, true), "stdout to a pipe or file");
        assert!(!wanted_for(false, true, false), "stderr to a pipe or file");
        let p = Progress::new(10, "steps", false);
        assert!(!p.is_visible());
        p.set(5);
        p.message("x");
        p.finish();
        assert!(Progress::new(10, "steps", true).is_visible());
        assert!(!Progress::hidden().is_visible());
    }
}
