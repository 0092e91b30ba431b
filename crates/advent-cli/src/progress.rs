//! Progress display: an indicatif bar with rate and ETA on a terminal, plain lines
//! (about one every ten percent) otherwise, so that logs stay readable.

use std::sync::atomic::{AtomicU64, Ordering};

/// A progress display shared across threads.
pub struct Progress {
    bar: Option<indicatif::ProgressBar>,
    total: u64,
    unit: &'static str,
    last_line: AtomicU64,
}

impl Progress {
    /// A display for `total` steps of `unit`; a bar when `terminal`.
    pub fn new(total: u64, unit: &'static str, terminal: bool) -> Self {
        let bar = terminal.then(|| {
            let b = indicatif::ProgressBar::new(total);
            let style = indicatif::ProgressStyle::with_template(&format!(
                "{{bar:40}} {{pos}}/{{len}} {unit} [{{elapsed_precise}} < {{eta}}, {{per_sec}}]"
            ))
            .expect("a valid template");
            b.set_style(style);
            b
        });
        Progress { bar, total, unit, last_line: AtomicU64::new(0) }
    }

    /// Sets the number of steps done.
    pub fn set(&self, done: u64) {
        match &self.bar {
            Some(b) => b.set_position(done),
            None => {
                let tenth = (done * 10) / self.total.max(1);
                if self.last_line.fetch_max(tenth, Ordering::Relaxed) < tenth {
                    eprintln!("{done}/{} {}", self.total, self.unit);
                }
            }
        }
    }

    /// Removes the bar.
    pub fn finish(&self) {
        if let Some(b) = &self.bar {
            b.finish_and_clear();
        }
    }
}
