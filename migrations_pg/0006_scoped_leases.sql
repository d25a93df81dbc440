-- Leases that say whose they are, and cursors that remember what they passed (issue #36).
--
-- A claim used to skip every frame inside any lease of the stage, also another selection's
-- (`--trip A` beside `--trip B`), and its cursor moved past them: where the trips' frame ids
-- interleave, one worker's lease range covered the other's frames, which nobody came back
-- for. A lease now records the selection that took it and its trips (NULL: every trip), so
-- that it excludes only the frames it can hold; and a cursor records the first frame id
-- behind it that may still be pending (`rescan_from`: leases given back unwritten, or another
-- selection's lease walked past), which replaces the all-or-nothing `swept`.
ALTER TABLE leases ADD COLUMN selection TEXT;
ALTER TABLE leases ADD COLUMN trips BIGINT[];
ALTER TABLE claim_cursors ADD COLUMN rescan_from BIGINT;
UPDATE claim_cursors SET rescan_from = 0 WHERE NOT swept;
ALTER TABLE claim_cursors DROP COLUMN swept;
