//! Progress display, the one implementation of the binary: an indicatif bar with rate, ETA
//! and a message on a terminal; plain lines otherwise (one every tenth of the work or every
//! ten seconds, whichever comes first, and one at the end), so that logs stay readable.

use std::sync::Mutex;
use std::time::{Duration, Instant};

/// How often a plain line is written at most.
const LINE_EVERY: Duration = Duration::from_secs(10);

/// A progress display shared across threads.
pub struct Progress {
    bar: Option<indicatif::ProgressBar>,
    total: u64,
    unit: &'static str,
    /// Written before `done/total` in a plain line instead of the unit after it.
    prefix: Option<&'static str>,
    /// The tenth of the work and the time of the last plain line.
    last_line: Mutex<(u64, Instant)>,
}

impl Progress {
    /// A display for `total` steps of `unit`; a bar when `terminal`.
    pub fn new(total: u64, unit: &'static str, terminal: bool) -> Self {
        let bar = terminal.then(|| {
            let b = indicatif::ProgressBar::new(total);
            let style = indicatif::ProgressStyle::with_template(&format!(
                "{{bar:30}} {{pos}}/{{len}} {unit} [{{elapsed_precise}} < {{eta}}, {{per_sec}}] {{msg}}"
            ))
            .expect("a valid template");
            b.set_style(style);
            b
        });
        Progress { bar, total, unit, prefix: None, last_line: Mutex::new((0, Instant::now())) }
    }

    /// Plain lines read `PREFIX done/total message` (`step 140/630 epoch 2 ...`, the form
    /// `cargo xtask ablate` follows a run by) instead of `done/total unit message`.
    pub fn with_prefix(mut self, prefix: &'static str) -> Self {
        self.prefix = Some(prefix);
        self
    }

    /// Sets the number of steps done.
    pub fn set(&self, done: u64) {
        self.update(done, "");
    }

    /// Sets the number of steps done and the message beside it.
    pub fn update(&self, done: u64, message: &str) {
        match &self.bar {
            Some(b) => {
                b.set_position(done);
                if !message.is_empty() {
                    b.set_message(message.to_string());
                }
            }
            None => {
                let tenth = (done * 10) / self.total.max(1);
                let mut last = self.last_line.lock().unwrap_or_else(|e| e.into_inner());
                if tenth > last.0 || last.1.elapsed() >= LINE_EVERY || done == self.total {
                    *last = (tenth, Instant::now());
                    let line = match self.prefix {
                        Some(p) => format!("{p} {done}/{} {message}", self.total),
                        None => format!("{done}/{} {} {message}", self.total, self.unit),
                    };
                    eprintln!("{}", line.trim_end());
                }
            }
        }
    }

    /// Prints a line above the bar (or as a plain line).
    pub fn println(&self, line: &str) {
        match &self.bar {
            Some(b) => b.println(line),
            None => eprintln!("{line}"),
        }
    }

    /// Removes the bar.
    pub fn finish(&self) {
        if let Some(b) = &self.bar {
            b.finish_and_clear();
        }
    }
}
