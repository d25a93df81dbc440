-- The weather cache shared by many workers (issue #9): SQLite schema 9's call ledger, and the
-- claims that let one worker fetch a grid point's days while the others wait for it.

-- Remote weather calls made, with their weights: the Open-Meteo rate limits count every
-- worker's calls, so they hold fleet-wide. Times are the server's clock, the same for all
-- hosts. Rows older than a day are deleted as calls are made.
CREATE TABLE weather_calls (
    call_pk  BIGSERIAL PRIMARY KEY,
    provider TEXT NOT NULL,
    at_s     DOUBLE PRECISION NOT NULL, -- Unix seconds
    weight   DOUBLE PRECISION NOT NULL  -- Open-Meteo's call weight
);
CREATE INDEX weather_calls_by_time ON weather_calls (provider, at_s);

-- (provider, grid point, UTC day) that a worker is fetching now. Others needing the same day
-- wait for its response instead of asking again. A claim is kept alive while its fetch runs;
-- one whose holder died expires and can be taken. Deleted with the fetch's results.
CREATE TABLE weather_claims (
    provider     TEXT NOT NULL,
    location_key TEXT NOT NULL,
    day          BIGINT NOT NULL,
    holder       TEXT NOT NULL,        -- host/pid/start of the claiming process
    expires_at   TIMESTAMPTZ NOT NULL,
    PRIMARY KEY (provider, location_key, day)
);
CREATE INDEX weather_claims_by_holder ON weather_claims (holder);
