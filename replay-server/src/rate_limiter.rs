//! Samples-per-insert rate limiting, as Reverb's `SampleToInsertRatio`
//! (used by Acme's D4PG): the learner may not sample far more than
//! `samples_per_insert` items per inserted item, and actors may not insert
//! far more than the learner consumes.

use serde::Serialize;

/// Errors in the limiter's settings.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum RateLimiterError {
    #[error(
        "replay.samples_per_insert_tolerance = {tolerance} is too small: it must be at least \
         (batch_size + samples_per_insert) / 2 = {needed} or inserting and sampling can block each other"
    )]
    ToleranceTooSmall { tolerance: f64, needed: f64 },
    #[error("replay.samples_per_insert = {0} must be positive")]
    NonPositiveRatio(f64),
}

/// State and counters of the limiter.
///
/// With `diff = inserts * samples_per_insert - samples`:
/// - inserting is allowed while the table holds fewer than `min_size` items,
///   or while `diff + samples_per_insert <= max_diff`;
/// - sampling `n` items needs at least `min_size` items in the table and
///   `diff - n >= min_diff`;
///
/// where `min_diff = min_size * spi - tolerance` and
/// `max_diff = min_size * spi + tolerance`.
#[derive(Debug, Clone, Serialize)]
pub struct RateLimiter {
    pub min_size: u64,
    pub samples_per_insert: f64,
    pub min_diff: f64,
    pub max_diff: f64,
    /// Items inserted so far.
    pub inserts: u64,
    /// Items sampled so far.
    pub samples: u64,
}

impl RateLimiter {
    /// A limiter; `batch_size` is checked against the tolerance so that
    /// inserting and sampling can never both be blocked.
    pub fn new(
        min_size: usize,
        samples_per_insert: f64,
        tolerance: f64,
        batch_size: usize,
    ) -> Result<Self, RateLimiterError> {
        if samples_per_insert.is_nan() || samples_per_insert <= 0.0 {
            return Err(RateLimiterError::NonPositiveRatio(samples_per_insert));
        }
        let needed = (batch_size as f64 + samples_per_insert) / 2.0;
        if tolerance < needed {
            return Err(RateLimiterError::ToleranceTooSmall { tolerance, needed });
        }
        let centre = min_size as f64 * samples_per_insert;
        Ok(Self {
            min_size: min_size as u64,
            samples_per_insert,
            min_diff: centre - tolerance,
            max_diff: centre + tolerance,
            inserts: 0,
            samples: 0,
        })
    }

    fn diff(&self) -> f64 {
        self.inserts as f64 * self.samples_per_insert - self.samples as f64
    }

    /// May one more item be inserted, with `size` items in the table?
    pub fn can_insert(&self, size: u64) -> bool {
        size < self.min_size || self.diff() + self.samples_per_insert <= self.max_diff
    }

    /// May `n` items be sampled, with `size` items in the table?
    pub fn can_sample(&self, n: u64, size: u64) -> bool {
        size >= self.min_size.max(1) && self.diff() - n as f64 >= self.min_diff
    }

    pub fn record_inserts(&mut self, n: u64) {
        self.inserts += n;
    }

    pub fn record_samples(&mut self, n: u64) {
        self.samples += n;
    }

    /// Undoes a sample that never reached a learner.
    pub fn rollback_samples(&mut self, n: u64) {
        self.samples = self.samples.saturating_sub(n);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn blocks_sampling_until_min_size_then_keeps_the_ratio() {
        let mut r = RateLimiter::new(10, 2.0, 8.0, 4).unwrap();
        let mut size = 0;
        // below min size: inserts always allowed, sampling never
        for _ in 0..9 {
            assert!(r.can_insert(size));
            assert!(!r.can_sample(4, size));
            r.record_inserts(1);
            size += 1;
        }
        r.record_inserts(1);
        size += 1;
        // diff = 20, min_diff = 12, max_diff = 28
        assert!(r.can_sample(4, size));
        assert!(r.can_insert(size)); // 20 + 2 <= 28
        for _ in 0..4 {
            r.record_inserts(1);
            size += 1;
        }
        // diff = 28: one more insert would exceed max_diff
        assert!(!r.can_insert(size));
        r.record_samples(4); // diff = 24
        assert!(r.can_insert(size));
        r.record_samples(8); // diff = 16
        assert!(r.can_sample(4, size)); // 16 - 4 = 12 >= 12
        r.record_samples(4); // diff = 12
        assert!(!r.can_sample(4, size));
        r.rollback_samples(4);
        assert!(r.can_sample(4, size));
    }

    #[test]
    fn never_both_blocked() {
        let batch = 16;
        let mut r = RateLimiter::new(50, 8.0, 12.0, batch).unwrap();
        let mut size = 0u64;
        for step in 0..10_000u64 {
            let ins = r.can_insert(size);
            let smp = r.can_sample(batch as u64, size);
            assert!(ins || smp, "deadlock at step {step}: {r:?}");
            if ins && (step % 3 != 0 || !smp) {
                r.record_inserts(1);
                size = (size + 1).min(1000);
            } else {
                r.record_samples(batch as u64);
            }
        }
    }

    #[test]
    fn too_small_tolerance_is_rejected_with_the_field() {
        let e = RateLimiter::new(10, 8.0, 3.0, 64).unwrap_err();
        assert!(
            e.to_string().contains("samples_per_insert_tolerance"),
            "{e}"
        );
    }
}
