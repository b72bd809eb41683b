-- A zone-hour's simulated trips are stored as bytes, 13 per trip (see
-- `backend/src/domain/zone_hours.rs`, `encode`), instead of jsonb: parsing them (jsonb_recv,
-- pg_parse_json) took 2.6 % of the machine's CPU in the 318-zone day, and the day's process
-- built and parsed them as JSON values too. The columns only carry results between a zone-hour's
-- worker and the day that reads them (then they are cleared), so unread results of a day that
-- was running across this change are dropped: that day cannot go on with workers of two
-- versions anyway.
ALTER TABLE zone_hour_results ALTER COLUMN pp TYPE bytea USING NULL,
                              ALTER COLUMN mp TYPE bytea USING NULL;
DO $$
BEGIN
    ALTER TABLE zone_hour_results ALTER COLUMN pp SET COMPRESSION lz4,
                                  ALTER COLUMN mp SET COMPRESSION lz4;
EXCEPTION WHEN feature_not_supported THEN
    RAISE NOTICE 'lz4 is not available: zone-hour results keep the default compression';
END $$;
