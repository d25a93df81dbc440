-- Remote weather calls made, with their weights (issue #9). The Open-Meteo rate limits count
-- every call in this table, so they hold across the runs of a day (a cron job run twice), and
-- on PostgreSQL across every worker of the fleet, not per process. Rows older than a day
-- are deleted as calls are made.
CREATE TABLE weather_calls (
    call_pk  INTEGER PRIMARY KEY,
    provider TEXT NOT NULL,
    at_s     REAL NOT NULL, -- Unix seconds
    weight   REAL NOT NULL  -- Open-Meteo's call weight
);
CREATE INDEX weather_calls_by_time ON weather_calls (provider, at_s);
