//! Progress lines on stderr: one live line per phase on a terminal, a line
//! every few percent in a log; messages that must stay go through `say`, so
//! they never land in the middle of a drawn line.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

/// Whether a progress line is drawn in place and not yet ended by a newline.
static DRAWN: AtomicBool = AtomicBool::new(false);

/// The progress line on stderr: redrawn in place on a terminal, one line
/// per call otherwise (logs); `throttled` keeps a fast phase's line to a few
/// redraws a second on a terminal and one line per 5 % in a log.
#[derive(Debug)]
pub struct Progress {
    terminal: bool,
    drawn_at: Option<Instant>,
    /// In a log: the part and the percent last printed.
    logged: Option<(&'static str, u64)>,
}

impl Default for Progress {
    fn default() -> Self {
        Self::new()
    }
}

/// A terminal's line is redrawn at most this often by `throttled`.
const REDRAW: std::time::Duration = std::time::Duration::from_millis(200);

impl Progress {
    pub fn new() -> Self {
        use std::io::IsTerminal;
        Self {
            terminal: std::io::stderr().is_terminal(),
            drawn_at: None,
            logged: None,
        }
    }

    /// Whether the line is redrawn in place (stderr is a terminal).
    pub fn is_terminal(&self) -> bool {
        self.terminal
    }

    pub fn show(&mut self, text: &str) {
        if self.terminal {
            eprint!("\r{text}\x1b[K");
            DRAWN.store(true, Ordering::Relaxed);
        } else {
            eprintln!("{text}");
        }
    }

    /// `part`'s progress, `done` of `total`: on a terminal redrawn at most
    /// five times a second (and at the end), in a log printed at the start,
    /// every 5 % and at the end. `text` is only made when it is shown.
    pub fn throttled(
        &mut self,
        part: &'static str,
        done: u64,
        total: u64,
        text: impl FnOnce() -> String,
    ) {
        let end = done >= total;
        let due = if self.terminal {
            end || self.drawn_at.is_none_or(|t| t.elapsed() >= REDRAW)
        } else {
            let percent = (done * 100).checked_div(total).unwrap_or(100);
            let due = match self.logged {
                Some((p, last)) if p == part => percent >= last + 5 || (end && percent > last),
                _ => true,
            };
            if due {
                self.logged = Some((part, percent));
            }
            due
        };
        if due {
            self.show(&text());
            self.drawn_at = Some(Instant::now());
        }
    }

    /// A message that must stay: below the bar, which is drawn again next time.
    pub fn line(&mut self, text: &str) {
        say(text);
    }
}

/// A line on stderr that must stay: below a progress line that is drawn in
/// place (by any `Progress` of this process), which is drawn again next time.
pub fn say(text: &str) {
    // One write for the line (and the newline that ends a drawn one), so
    // other processes' lines on the same stderr never land inside it.
    let mut bytes = Vec::with_capacity(text.len() + 2);
    if DRAWN.swap(false, Ordering::Relaxed) {
        bytes.push(b'\n');
    }
    bytes.extend_from_slice(text.as_bytes());
    bytes.push(b'\n');
    let _ = std::io::Write::write_all(&mut std::io::stderr(), &bytes);
}

pub fn bar(done: u64, total: u64, width: usize) -> String {
    let filled = (done as usize * width)
        .checked_div(total as usize)
        .unwrap_or(width);
    format!(
        "[{}{}]",
        "#".repeat(filled.min(width)),
        "-".repeat(width - filled.min(width))
    )
}

/// The time left at this process's own rate: `done_here` units done in
/// `elapsed` seconds, `left` to go. A resumed run's earlier units are not
/// counted as this process's work (they would make the ETA far too short);
/// before the first unit here it is `?`.
pub fn eta(elapsed: f64, done_here: u64, left: u64) -> String {
    if done_here == 0 {
        return "?".into();
    }
    clock(elapsed / done_here as f64 * left as f64)
}

/// `1h02m`, `4m05s`, `12s`.
pub fn clock(seconds: f64) -> String {
    if !seconds.is_finite() {
        return "?".into();
    }
    let s = seconds.round() as u64;
    match (s / 3600, s % 3600 / 60, s % 60) {
        (0, 0, s) => format!("{s}s"),
        (0, m, s) => format!("{m}m{s:02}s"),
        (h, m, _) => format!("{h}h{m:02}m"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_eta_is_at_this_processs_rate_not_counting_a_resumed_runs_earlier_work() {
        // Resumed after 100 of 250 episodes, 1 more done here in 60 s: 149
        // to go at 60 s each, not at 100 + 1 episodes a minute.
        assert_eq!(eta(60.0, 1, 149), "2h29m");
        assert_eq!(eta(60.0, 0, 149), "?", "no rate before the first unit here");
        assert_eq!(eta(60.0, 5, 0), "0s");
        assert_eq!(clock(245.0), "4m05s");
    }
}
