//! The weather cache's claims on a shared catalogue: a worker claims the (location, day) pairs
//! it is about to fetch (`weather_claims`), so that another needing the same days waits for
//! that response instead of asking again; a claim expires unless its holder renews it.

use std::time::Duration;

use sqlx::{PgPool, Row};

use super::PgBackend;
use crate::catalogue::weather_cache::claims_lock;
use crate::weather::store::{CACHE_VARIABLES, Claim};

/// See [`crate::catalogue::backend::Backend::claim_weather_days`].
pub(super) async fn claim(
    backend: &PgBackend,
    provider: &str,
    pairs: &[(String, i64)],
    holder: &str,
    ttl: Duration,
    since_s: f64,
) -> Result<Claim, sqlx::Error> {
    let (locations, days): (Vec<&str>, Vec<i64>) = pairs.iter().map(|(l, d)| (l.as_str(), *d)).unzip();
    let result: Result<Vec<(String, i64, bool)>, sqlx::Error> = async {
        let mut transaction = super::begin_bounded(&backend.pool, &backend.limits).await?;
        // Claims and stores of a provider are serialised, so that this claim's statement
        // sees every fetch stored before it: a pair whose claim was just released with
        // its results is seen fetched, never claimed again.
        super::advisory_xact_lock(&mut transaction, &claims_lock(provider)).await?;
        let rows = sqlx::query(
            "WITH wanted AS (
                 SELECT w.location_key, w.day FROM unnest($2::text[], $3::bigint[]) AS w(location_key, day)
                 WHERE NOT EXISTS (SELECT 1 FROM weather_fetches f
                                   WHERE f.provider = $1 AND f.location_key = w.location_key AND f.day = w.day
                                     AND ((f.missing_hours = 0 AND f.variables >= $7) OR f.fetched_at_s >= $6))
             ), taken AS (
                 INSERT INTO weather_claims AS c (provider, location_key, day, holder, expires_at)
                 SELECT $1, location_key, day, $4, clock_timestamp() + make_interval(secs => $5) FROM wanted
                 ON CONFLICT (provider, location_key, day) DO UPDATE
                     SET holder = excluded.holder, expires_at = excluded.expires_at
                     WHERE c.expires_at < clock_timestamp() OR c.holder = excluded.holder
                 RETURNING location_key, day
             )
             SELECT location_key, day, true FROM taken
             UNION ALL
             SELECT w.location_key, w.day, false FROM wanted w
             WHERE NOT EXISTS (SELECT 1 FROM taken t WHERE t.location_key = w.location_key AND t.day = w.day)",
        )
        .bind(provider)
        .bind(&locations)
        .bind(&days)
        .bind(holder)
        .bind(ttl.as_secs_f64())
        .bind(since_s)
        .bind(i64::from(CACHE_VARIABLES))
        .fetch_all(&mut *transaction)
        .await?;
        transaction.commit().await?;
        rows.iter().map(|row| Ok((row.try_get(0)?, row.try_get(1)?, row.try_get(2)?))).collect()
    }
    .await;
    let mut claim = Claim::default();
    for (location, day, mine) in result? {
        if mine {
            claim.mine.push((location, day));
        } else {
            claim.held_elsewhere += 1;
        }
    }
    claim.mine.sort();
    Ok(claim)
}

/// Renews `holder`'s claims (for `ttl` from each renewal) every quarter of `ttl`, until the
/// task is aborted.
pub(super) fn keep(pool: PgPool, holder: String, ttl: Duration) -> tokio::task::JoinHandle<()> {
    tokio::spawn(async move {
        loop {
            tokio::time::sleep(ttl / 4).await;
            let renewed = sqlx::query(
                "UPDATE weather_claims SET expires_at = clock_timestamp() + make_interval(secs => $2)
                 WHERE holder = $1",
            )
            .bind(&holder)
            .bind(ttl.as_secs_f64())
            .execute(&pool)
            .await;
            if let Err(error) = renewed {
                // The next renewal may succeed; until the claim expires nobody takes it.
                tracing::warn!("renewing weather claims failed: {error}");
            }
        }
    })
}
