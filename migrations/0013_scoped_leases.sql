-- Schema version 13 on both backends. PostgreSQL's migration 0006 scopes its workers' leases
-- to the selection that took them (issue #36); a SQLite catalogue has one run at a time and
-- no leases, so nothing changes here: this migration keeps the two schema versions in step,
-- as `catalogue copy` and `status` compare and show them.
SELECT 1;
