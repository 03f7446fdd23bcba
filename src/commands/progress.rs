//! The pass progress display that `satd train` and `satd reprocess` share: an indicatif bar with
//! the stage, the pipeline's message and an ETA on a terminal; on anything else (a log file, a
//! pipe) a plain line at every stage change and every few seconds, since a bar drawn into a file
//! is only noise.

use std::io::IsTerminal;
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

use crate::pipeline::Progress;

/// Bar resolution: per mille of the pass.
const BAR_LEN: u64 = 1000;

/// Seconds between plain lines within one stage.
const LINE_EVERY_S: f64 = 5.0;

/// One pass's progress on stderr.
pub struct PassProgress {
    bar: Option<ProgressBar>,
    started: Instant,
    last_stage: &'static str,
    last_line_s: f64,
}

impl PassProgress {
    /// A bar when stderr is a terminal, plain lines otherwise.
    pub fn on_stderr() -> PassProgress {
        let bar = std::io::stderr().is_terminal().then(|| {
            let bar = ProgressBar::with_draw_target(Some(BAR_LEN), ProgressDrawTarget::stderr());
            bar.set_style(
                ProgressStyle::with_template("{spinner} [{elapsed_precise}] {bar:40} {percent:>3}% eta {eta:>4} {msg}")
                    .unwrap_or_else(|_| ProgressStyle::default_bar()),
            );
            bar.enable_steady_tick(Duration::from_millis(250));
            bar
        });
        PassProgress { bar, started: Instant::now(), last_stage: "", last_line_s: f64::NEG_INFINITY }
    }

    /// Show where the pass is: `fraction` of the whole pass, the stage and its message.
    pub fn update(&mut self, p: &Progress) {
        match &self.bar {
            Some(bar) => {
                bar.set_position((p.fraction.clamp(0.0, 1.0) * BAR_LEN as f64) as u64);
                bar.set_message(format!("{}: {}", p.stage, p.message));
            }
            None => {
                let now = self.started.elapsed().as_secs_f64();
                if p.stage != self.last_stage || now - self.last_line_s >= LINE_EVERY_S {
                    eprintln!("[{now:6.1} s] {:>3.0}% {:<10} {}", p.fraction * 100.0, p.stage, p.message);
                    self.last_stage = p.stage;
                    self.last_line_s = now;
                }
            }
        }
    }

    /// A line above the bar (or on its own without one).
    pub fn println(&self, line: impl AsRef<str>) {
        match &self.bar {
            Some(bar) => bar.println(line.as_ref()),
            None => eprintln!("{}", line.as_ref()),
        }
    }

    /// Remove the bar, so the summary that follows starts on a clean line.
    pub fn finish(&self) {
        if let Some(bar) = &self.bar {
            bar.finish_and_clear();
        }
    }
}

impl Drop for PassProgress {
    fn drop(&mut self) {
        self.finish();
    }
}
