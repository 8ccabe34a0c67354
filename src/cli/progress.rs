//! Progress for people and for logs: a bar when stderr is a terminal; otherwise (Slurm, CI) a
//! line per chunk with the count, the rate and the ETA, at most one every few seconds.

use crate::progress::Progress;
use std::io::IsTerminal;
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// Seconds between two log lines (the first and the last are always written).
const LOG_EVERY: Duration = Duration::from_secs(5);

/// The progress sink of one command.
pub enum Reporter {
    /// An indicatif bar on a terminal.
    Bar(Mutex<Option<indicatif::ProgressBar>>),
    /// Log lines on a pipe or file.
    Log(Mutex<LogState>),
}

/// What the log form remembers between chunks.
pub struct LogState {
    what: String,
    total: u64,
    done: u64,
    start: Instant,
    last: Option<Instant>,
    /// Least time between two lines (zero: a line per advance).
    every: Duration,
}

impl Reporter {
    /// A bar on a terminal, log lines otherwise (at most one every few seconds).
    pub fn new() -> Reporter {
        Reporter::with_log_interval(LOG_EVERY)
    }

    /// A bar on a terminal, otherwise a log line for every advance (slow units such as sweep
    /// points, where each line is news).
    pub fn per_unit() -> Reporter {
        Reporter::with_log_interval(Duration::ZERO)
    }

    fn with_log_interval(every: Duration) -> Reporter {
        if std::io::stderr().is_terminal() {
            Reporter::Bar(Mutex::new(None))
        } else {
            Reporter::Log(Mutex::new(LogState {
                what: String::new(),
                total: 0,
                done: 0,
                start: Instant::now(),
                last: None,
                every,
            }))
        }
    }
}

impl Default for Reporter {
    fn default() -> Self {
        Reporter::new()
    }
}

/// `12.3 s`, `4 min 05 s`, `1 h 02 min`.
pub fn duration(s: f64) -> String {
    if !s.is_finite() {
        return "?".into();
    }
    let t = s.round() as u64;
    if s < 60.0 {
        format!("{s:.1} s")
    } else if t < 3600 {
        format!("{} min {:02} s", t / 60, t % 60)
    } else {
        format!("{} h {:02} min", t / 3600, (t % 3600) / 60)
    }
}

/// A rate with two significant digits below 10 (`0.33`), whole above (`93412`).
fn rate_text(r: f64) -> String {
    if r >= 10.0 || r == 0.0 {
        format!("{r:.0}")
    } else {
        format!("{r:.2}").trim_end_matches('0').trim_end_matches('.').to_string()
    }
}

impl LogState {
    fn line(&self) -> String {
        let secs = self.start.elapsed().as_secs_f64();
        let rate = if secs > 0.0 { self.done as f64 / secs } else { 0.0 };
        let pct = 100.0 * self.done as f64 / self.total.max(1) as f64;
        let eta = if self.done == 0 || rate <= 0.0 {
            "eta ?".to_string()
        } else if self.done >= self.total {
            format!("done in {}", duration(secs))
        } else {
            format!("eta {}", duration((self.total - self.done) as f64 / rate))
        };
        format!("suncal: {} {}/{} ({pct:.0}%), {}/s, {eta}", self.what, self.done, self.total, rate_text(rate))
    }
}

impl Progress for Reporter {
    fn start(&self, total: u64, what: &str) {
        match self {
            Reporter::Bar(slot) => {
                let bar =
                    indicatif::ProgressBar::with_draw_target(Some(total), indicatif::ProgressDrawTarget::stderr());
                let style = indicatif::ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} {per_sec} eta {eta}")
                    .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar());
                bar.set_style(style.progress_chars("=> "));
                bar.set_message(what.to_string());
                bar.reset_eta();
                *slot.lock().unwrap_or_else(|p| p.into_inner()) = Some(bar);
            }
            Reporter::Log(st) => {
                let mut s = st.lock().unwrap_or_else(|p| p.into_inner());
                let every = s.every;
                *s = LogState { what: what.to_string(), total, done: 0, start: Instant::now(), last: None, every };
            }
        }
    }

    fn advance(&self, n: u64) {
        match self {
            Reporter::Bar(slot) => {
                if let Some(b) = slot.lock().unwrap_or_else(|p| p.into_inner()).as_ref() {
                    b.inc(n);
                }
            }
            Reporter::Log(st) => {
                let mut s = st.lock().unwrap_or_else(|p| p.into_inner());
                s.done += n;
                let due = s.last.is_none_or(|t| t.elapsed() >= s.every) || s.done >= s.total;
                if due {
                    eprintln!("{}", s.line());
                    s.last = Some(Instant::now());
                }
            }
        }
    }

    fn finish(&self) {
        if let Reporter::Bar(slot) = self {
            if let Some(b) = slot.lock().unwrap_or_else(|p| p.into_inner()).take() {
                b.finish_and_clear();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn durations_read_as_a_person_writes_them() {
        assert_eq!(duration(3.25), "3.2 s");
        assert_eq!(duration(125.0), "2 min 05 s");
        assert_eq!(duration(3720.0), "1 h 02 min");
        assert_eq!(duration(f64::INFINITY), "?");
    }

    #[test]
    fn log_line_has_rate_and_eta() {
        let s = LogState {
            what: "rendering".into(),
            total: 100,
            done: 50,
            start: Instant::now() - Duration::from_secs(10),
            last: None,
            every: LOG_EVERY,
        };
        let l = s.line();
        assert!(l.contains("50/100 (50%)") && l.contains("5/s") && l.contains("eta 10.0 s"), "{l}");
        let s = LogState { done: 0, ..s };
        assert!(s.line().contains("eta ?"), "no rate before the first chunk");
        assert_eq!(rate_text(0.3333), "0.33");
        assert_eq!(rate_text(2.5), "2.5");
        assert_eq!(rate_text(93412.4), "93412");
    }
}
