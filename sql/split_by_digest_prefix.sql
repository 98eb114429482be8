-- The stored splits whose digest starts with a prefix (`dvse train --digest`,
-- pipeline.splits.resolve): digest, kind and seed, one row per split; exactly one row
-- names the split. Parameters: $prefix (VARCHAR: a digest or a prefix of one).
SELECT DISTINCT digest, kind, seed
FROM splits
WHERE starts_with(digest, $prefix);
