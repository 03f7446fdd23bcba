//! The clocks the pure stages are handed. Training and preprocessing never read the system clock
//! themselves: their time budgets, search deadlines and step timings come from a `Clock` their
//! caller passes in, so the caller decides what time is (the system's monotonic clock in the
//! product, a clock a test sets by hand to drive a budget without sleeping).

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

/// A monotonic source of seconds from an arbitrary origin.
pub trait Clock: Sync {
    fn now_s(&self) -> f64;
}

/// The system's monotonic clock, counted from when it was made.
#[derive(Clone, Copy, Debug)]
pub struct SystemClock {
    origin: Instant,
}

impl SystemClock {
    pub fn new() -> SystemClock {
        SystemClock { origin: Instant::now() }
    }
}

impl Default for SystemClock {
    fn default() -> Self {
        Self::new()
    }
}

impl Clock for SystemClock {
    fn now_s(&self) -> f64 {
        self.origin.elapsed().as_secs_f64()
    }
}

/// A clock that reads what it was last set to: for timings nobody reads, and for tests.
#[derive(Debug, Default)]
pub struct ManualClock {
    bits: AtomicU64,
}

impl ManualClock {
    pub fn at(seconds: f64) -> ManualClock {
        ManualClock { bits: AtomicU64::new(seconds.to_bits()) }
    }

    pub fn set(&self, seconds: f64) {
        self.bits.store(seconds.to_bits(), Ordering::Relaxed);
    }
}

impl Clock for ManualClock {
    fn now_s(&self) -> f64 {
        f64::from_bits(self.bits.load(Ordering::Relaxed))
    }
}

/// A point in time on a clock, after which work stops starting.
#[derive(Clone, Copy)]
pub struct Deadline<'a> {
    pub clock: &'a dyn Clock,
    /// In the clock's seconds; infinite for none.
    pub at_s: f64,
}

impl Deadline<'_> {
    pub fn passed(&self) -> bool {
        self.passed_after(0.0)
    }

    /// Whether work of `seconds` started now would end at or past the deadline.
    pub fn passed_after(&self, seconds: f64) -> bool {
        self.clock.now_s() + seconds >= self.at_s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_deadline_passes_when_its_clock_reaches_it() {
        let clock = ManualClock::at(10.0);
        let deadline = Deadline { clock: &clock, at_s: 12.5 };
        assert!(!deadline.passed());
        assert!(!deadline.passed_after(2.4) && deadline.passed_after(2.5));
        clock.set(12.5);
        assert!(deadline.passed());
        let never = Deadline { clock: &clock, at_s: f64::INFINITY };
        clock.set(1e300);
        assert!(!never.passed());
    }

    #[test]
    fn the_system_clock_counts_up_from_zero() {
        let clock = SystemClock::new();
        let (a, b) = (clock.now_s(), clock.now_s());
        assert!((0.0..1.0).contains(&a) && b >= a, "{a} {b}");
    }
}
