-- The lake's ingested uploads per format and the version of the reader that read them
-- (NULL: ingested before versions were recorded, i.e. version 1); pipeline.ingest
-- compares them with the current readers' (pipeline.formats.stale_readers).
SELECT source_format, reader_version, count(*) AS uploads
FROM uploads
WHERE status = 'ingested'
GROUP BY ALL
ORDER BY ALL;
