#!/bin/sh
# The upload service's own role and database (its devices and uploads).
set -eu
psql -v ON_ERROR_STOP=1 --username "$POSTGRES_USER" --dbname postgres \
    -v uploads_pw="$UPLOADS_DB_PASSWORD" <<'SQL'
CREATE ROLE uploads LOGIN PASSWORD :'uploads_pw';
CREATE DATABASE uploads OWNER uploads;
REVOKE ALL ON DATABASE uploads FROM PUBLIC;
SQL
