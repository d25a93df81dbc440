//! Exponential backoff with full jitter, shared by the runner (transient batch errors) and
//! the HTTP weather providers (5xx, 429, timeouts).

use std::time::Duration;

/// The wait before retry number `attempt` (1 = after the first failure): `base` doubled per
/// attempt, at most `cap`, then a uniform random share of 50-100% of that, so that workers
/// that failed together do not retry together.
pub fn jittered_backoff(base: Duration, attempt: u32, cap: Duration) -> Duration {
    let ceiling = base.saturating_mul(1 << attempt.min(16)).min(cap);
    ceiling.mul_f64(0.5 + 0.5 * fastrand::f64())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grows_and_is_capped() {
        let base = Duration::from_millis(100);
        let cap = Duration::from_secs(60);
        for attempt in 1..30 {
            let delay = jittered_backoff(base, attempt, cap);
            let ceiling = base.saturating_mul(1 << attempt.min(16)).min(cap);
            assert!(delay <= ceiling && delay >= ceiling / 2, "{attempt}: {delay:?}");
        }
    }
}
