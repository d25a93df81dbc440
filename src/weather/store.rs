//! The weather cache as Open-Meteo's provider sees it ([`WeatherStore`]): hourly values by
//! provider, location and UTC hour, the (location, day) pairs fetched, the claims that keep
//! two workers from fetching the same days, and the ledger the rate limits count. The
//! catalogue implements it (`catalogue::WeatherCache`, on SQLite and PostgreSQL); the
//! provider and the weather stage hold only this.

use std::time::Duration;

use super::HourlyWeather;
use super::open_meteo::CallLimits;
use crate::contract::StoreError;

/// A cached hour with the position it was fetched for.
#[derive(Debug, Clone, PartialEq)]
pub struct CachedHour {
    pub latitude: f64,
    pub longitude: f64,
    pub weather: HourlyWeather,
}

/// One fetched (location, UTC day) of the cache.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FetchedDay {
    pub day: i64,
    /// Of the day's 24 hours, how many came back absent or with a null.
    pub missing_hours: u32,
    /// When it was (last) fetched, Unix seconds.
    pub fetched_at_s: Option<f64>,
    /// The set of variables it was fetched with ([`CACHE_VARIABLES`] now).
    pub variables: u32,
}

impl FetchedDay {
    /// Whether its missing hours are final: it was fetched when the day had ended at least
    /// `recheck_s` before (the archive fills its latest days over about five days; what is
    /// still missing after that stays missing).
    pub fn gaps_final(&self, recheck_s: f64) -> bool {
        self.missing_hours == 0
            || self.fetched_at_s.is_some_and(|at| at - ((self.day + 1) * 86_400) as f64 >= recheck_s)
    }

    /// Whether a run that started at `since_s` needs no request for it: fetched in this run
    /// already, or with the variables asked for now and complete or with final gaps.
    pub fn settled(&self, since_s: f64, recheck_s: f64) -> bool {
        (!self.outdated() && self.gaps_final(recheck_s)) || self.fetched_at_s.is_some_and(|at| at >= since_s)
    }

    /// Fetched with an older set of variables than drivemeta asks for now.
    pub fn outdated(&self) -> bool {
        self.variables < CACHE_VARIABLES
    }
}

/// What a claim got: the pairs this worker is to fetch, and how many another one is fetching.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Claim {
    pub mine: Vec<(String, i64)>,
    pub held_elsewhere: usize,
}

/// The set of variables the cache's days are fetched with now (`weather_fetches.variables`):
/// 1, the five fields; 2, with the present weather and snow. A day of an older set is fetched
/// again.
pub const CACHE_VARIABLES: u32 = 2;

/// The cache's operations, each riding out a lost connection to the catalogue for as long as
/// the stages' writes do (`run.reconnect_s`).
#[async_trait::async_trait]
pub trait WeatherStore: Send + Sync {
    /// What the cache holds of `days` (Unix day numbers) for this provider and location:
    /// the days fetched, in day order, with how many hours each lacks.
    async fn fetched_days(&self, provider: &str, location: &str, days: &[i64]) -> Result<Vec<FetchedDay>, StoreError>;

    /// Claims the (location, day) pairs to fetch, for this process. Pairs another live
    /// worker claimed are counted in `held_elsewhere`: wait for its response. Pairs fetched
    /// meanwhile (complete, or at all since `since_s`, this run's start) are in neither.
    /// A claim lasts `ttl` unless renewed.
    async fn claim(
        &self,
        provider: &str,
        pairs: &[(String, i64)],
        ttl: Duration,
        since_s: f64,
    ) -> Result<Claim, StoreError>;

    /// Gives back this process's claims of `provider` (its fetch failed): others may take them.
    async fn release_claims(&self, provider: &str) -> Result<(), StoreError>;

    /// Records a call of `weight` if `limits` allow it now, counting every call in the
    /// catalogue. Returns how long to wait first (nothing recorded; ask again then), or
    /// `Err` with the reason when the daily budget is spent.
    async fn reserve_call(
        &self,
        provider: &str,
        weight: f64,
        limits: CallLimits,
    ) -> Result<Result<Duration, String>, StoreError>;

    /// Stores fetched hours and marks `days` fetched with the hours each lacks, in one
    /// transaction (a response is kept whole or not at all); this process's claims of those
    /// days go with it. A value the cache has is not replaced by a null.
    async fn store(
        &self,
        provider: &str,
        location: &str,
        position: (f64, f64),
        days: &[(i64, u32)],
        hours: &[HourlyWeather],
    ) -> Result<(), StoreError>;

    /// The cached hours of a location in `[from_hour, to_hour]`, in time order.
    async fn hours(
        &self,
        provider: &str,
        location: &str,
        from_hour: i64,
        to_hour: i64,
    ) -> Result<Vec<CachedHour>, StoreError>;

    /// Keeps this process's claims alive (for `ttl` from each renewal) until the returned
    /// guard is dropped.
    fn keep_claims(&self, ttl: Duration) -> Box<dyn Send>;
}
