# The production stack: PostgreSQL (MLflow and Prefect metadata), MinIO (S3: the lake's
# Delta tables and the quarantine, MLflow's artifacts), the MLflow server, the Prefect
# server and a Prefect worker that runs the flows of prefect.yaml from the `dvse-process`
# work pool.
#
#   cp .env.example .env   # fill in the passwords and DVSE_SECRET
#   docker compose up -d
#
# Then point the CLI at it (README, "Production stack"):
#   DVSE_MLFLOW_TRACKING_URI=http://localhost:5000 DVSE_PREFECT_API_URL=http://localhost:4200/api
#   MLFLOW_TRACKING_USERNAME=admin MLFLOW_TRACKING_PASSWORD=... PREFECT_API_AUTH_STRING=...
#
# Security: every published port listens on ${DVSE_BIND:-127.0.0.1} only (put a TLS proxy
# in front to serve a network); MLflow runs its basic-auth app and Prefect checks
# PREFECT_SERVER_API_AUTH_STRING; MLflow and Prefect each have their own database user
# (the PostgreSQL superuser only creates them); MLflow and the worker each reach MinIO
# with a key whose policy covers their own bucket alone, not the MinIO root keys; the
# analysts' key may read the lake's bucket and write nothing.

x-platform: &platform
  image: dvse-platform:latest
  build: .
  restart: unless-stopped

services:
  postgres:
    image: postgres:16-alpine
    restart: unless-stopped
    environment:
      POSTGRES_USER: ${POSTGRES_USER:-dvse}
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in .env}
      MLFLOW_DB_PASSWORD: ${MLFLOW_DB_PASSWORD:?set MLFLOW_DB_PASSWORD in .env}
      PREFECT_DB_PASSWORD: ${PREFECT_DB_PASSWORD:?set PREFECT_DB_PASSWORD in .env}
    volumes:
      - postgres-data:/var/lib/postgresql/data
      - ./docker/initdb:/docker-entrypoint-initdb.d:ro
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U $${POSTGRES_USER} -d postgres"]
      interval: 5s
      timeout: 5s
      retries: 20

  minio:
    image: minio/minio:RELEASE.2025-09-07T16-13-09Z
    restart: unless-stopped
    command: server /data --console-address :9001
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER:-dvse}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:?set MINIO_ROOT_PASSWORD in .env}
    volumes:
      - minio-data:/data
    ports:  # 9000: S3, where analysts' tools read the lake (their read-only key); 9001: console
      - "${DVSE_BIND:-127.0.0.1}:9000:9000"
      - "${DVSE_BIND:-127.0.0.1}:9001:9001"
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 5s
      timeout: 5s
      retries: 20

  minio-init:
    image: minio/mc:RELEASE.2025-08-13T08-35-41Z
    depends_on:
      minio:
        condition: service_healthy
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER:-dvse}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:?set MINIO_ROOT_PASSWORD in .env}
      MLFLOW_BUCKET: ${MLFLOW_BUCKET:-mlflow}
      MLFLOW_S3_ACCESS_KEY: ${MLFLOW_S3_ACCESS_KEY:-mlflow}
      MLFLOW_S3_SECRET_KEY: ${MLFLOW_S3_SECRET_KEY:?set MLFLOW_S3_SECRET_KEY in .env}
      LAKE_BUCKET: ${DVSE_LAKE_BUCKET:-dvse-lake}
      LAKE_S3_ACCESS_KEY: ${DVSE_LAKE_S3_ACCESS_KEY:-dvse-lake}
      LAKE_S3_SECRET_KEY: ${DVSE_LAKE_S3_SECRET_KEY:?set DVSE_LAKE_S3_SECRET_KEY in .env}
      READER_S3_ACCESS_KEY: ${DVSE_READER_S3_ACCESS_KEY:-dvse-reader}
      READER_S3_SECRET_KEY: ${DVSE_READER_S3_SECRET_KEY:?set DVSE_READER_S3_SECRET_KEY in .env}
    volumes:
      - ./docker/minio:/policy:ro
    # the buckets, and a key per user with a policy on its bucket alone: MLflow's, the
    # lake's writer (the worker), the lake's reader (analysts); attaching again on a
    # restart fails harmlessly: the policy is attached already
    entrypoint: >-
      sh -c "mc alias set local http://minio:9000 $${MINIO_ROOT_USER} $${MINIO_ROOT_PASSWORD}
      && mc mb --ignore-existing local/$${MLFLOW_BUCKET}
      && sed s/BUCKET/$${MLFLOW_BUCKET}/g /policy/mlflow-bucket.json > /tmp/policy.json
      && mc admin policy create local mlflow-bucket /tmp/policy.json
      && mc admin user add local $${MLFLOW_S3_ACCESS_KEY} $${MLFLOW_S3_SECRET_KEY}
      && (mc admin policy attach local mlflow-bucket --user $${MLFLOW_S3_ACCESS_KEY} || true)
      && mc mb --ignore-existing local/$${LAKE_BUCKET}
      && sed s/BUCKET/$${LAKE_BUCKET}/g /policy/mlflow-bucket.json > /tmp/lake.json
      && mc admin policy create local lake-bucket /tmp/lake.json
      && mc admin user add local $${LAKE_S3_ACCESS_KEY} $${LAKE_S3_SECRET_KEY}
      && (mc admin policy attach local lake-bucket --user $${LAKE_S3_ACCESS_KEY} || true)
      && sed s/BUCKET/$${LAKE_BUCKET}/g /policy/read-bucket.json > /tmp/read.json
      && mc admin policy create local lake-read /tmp/read.json
      && mc admin user add local $${READER_S3_ACCESS_KEY} $${READER_S3_SECRET_KEY}
      && (mc admin policy attach local lake-read --user $${READER_S3_ACCESS_KEY} || true)
      && touch /tmp/ready && sleep 5"
    healthcheck:
      test: ["CMD-SHELL", "test -f /tmp/ready"]
      interval: 2s
      timeout: 2s
      retries: 30

  mlflow:
    <<: *platform
    depends_on:
      postgres:
        condition: service_healthy
      minio-init:
        condition: service_completed_successfully
    environment:
      MLFLOW_S3_ENDPOINT_URL: http://minio:9000
      AWS_ACCESS_KEY_ID: ${MLFLOW_S3_ACCESS_KEY:-mlflow}
      AWS_SECRET_ACCESS_KEY: ${MLFLOW_S3_SECRET_KEY:?set MLFLOW_S3_SECRET_KEY in .env}
      MLFLOW_BACKEND_URI: postgresql://mlflow:${MLFLOW_DB_PASSWORD:?set MLFLOW_DB_PASSWORD in .env}@postgres:5432/mlflow
      MLFLOW_AUTH_DATABASE_URI: postgresql://mlflow:${MLFLOW_DB_PASSWORD:?set MLFLOW_DB_PASSWORD in .env}@postgres:5432/mlflow_auth
      MLFLOW_AUTH_CONFIG_PATH: /tmp/basic_auth.ini
      MLFLOW_FLASK_SERVER_SECRET_KEY: ${MLFLOW_FLASK_SERVER_SECRET_KEY:?set MLFLOW_FLASK_SERVER_SECRET_KEY in .env}
      MLFLOW_TRACKING_USERNAME: ${MLFLOW_ADMIN_USER:-admin}
      MLFLOW_TRACKING_PASSWORD: ${MLFLOW_ADMIN_PASSWORD:?set MLFLOW_ADMIN_PASSWORD in .env}
      MLFLOW_SERVER_ENABLE_JOB_EXECUTION: "false"
      MLFLOW_DISABLE_TELEMETRY: "true"
    # the basic-auth app: its admin from .env (never MLflow's default password)
    command: >-
      sh -c "printf '[mlflow]\ndefault_permission = READ\ndatabase_uri = %s\nadmin_username = %s\nadmin_password = %s\nauthorization_function = mlflow.server.auth:authenticate_request_basic_auth\n'
      \"$${MLFLOW_AUTH_DATABASE_URI}\" \"$${MLFLOW_TRACKING_USERNAME}\" \"$${MLFLOW_TRACKING_PASSWORD}\" > $${MLFLOW_AUTH_CONFIG_PATH}
      && chmod 600 $${MLFLOW_AUTH_CONFIG_PATH}
      && mlflow server --app-name basic-auth --host 0.0.0.0 --port 5000 --workers 1
      --backend-store-uri $${MLFLOW_BACKEND_URI}
      --artifacts-destination s3://${MLFLOW_BUCKET:-mlflow}
      --allowed-hosts mlflow,mlflow:5000,localhost,localhost:5000,127.0.0.1,127.0.0.1:5000"
    ports:
      - "${DVSE_BIND:-127.0.0.1}:5000:5000"
    healthcheck:
      test: ["CMD", "python", "/app/docker/healthcheck.py", "http://localhost:5000/health"]
      interval: 10s
      timeout: 5s
      retries: 30

  prefect-server:
    <<: *platform
    depends_on:
      postgres:
        condition: service_healthy
    environment:
      PREFECT_API_DATABASE_CONNECTION_URL: postgresql+asyncpg://prefect:${PREFECT_DB_PASSWORD:?set PREFECT_DB_PASSWORD in .env}@postgres:5432/prefect
      PREFECT_SERVER_API_HOST: 0.0.0.0
      PREFECT_SERVER_API_AUTH_STRING: ${PREFECT_AUTH_STRING:?set PREFECT_AUTH_STRING (user:password) in .env}
      PREFECT_API_AUTH_STRING: ${PREFECT_AUTH_STRING:?set PREFECT_AUTH_STRING (user:password) in .env}
      PREFECT_SERVER_ANALYTICS_ENABLED: "false"
      PREFECT_UI_API_URL: http://localhost:4200/api
    command: prefect server start --host 0.0.0.0 --port 4200
    ports:
      - "${DVSE_BIND:-127.0.0.1}:4200:4200"
    healthcheck:
      test: ["CMD", "python", "/app/docker/healthcheck.py", "http://localhost:4200/api/health"]
      interval: 10s
      timeout: 5s
      retries: 30

  worker:
    <<: *platform
    depends_on:
      mlflow:
        condition: service_healthy
      prefect-server:
        condition: service_healthy
    environment:
      PREFECT_API_URL: http://prefect-server:4200/api
      PREFECT_API_AUTH_STRING: ${PREFECT_AUTH_STRING:?set PREFECT_AUTH_STRING (user:password) in .env}
      MLFLOW_TRACKING_USERNAME: ${MLFLOW_ADMIN_USER:-admin}
      MLFLOW_TRACKING_PASSWORD: ${MLFLOW_ADMIN_PASSWORD:?set MLFLOW_ADMIN_PASSWORD in .env}
      DVSE_PROFILE: production
      DVSE_WORKDIR: /data/dvse
      DVSE_MLFLOW_TRACKING_URI: http://mlflow:5000
      DVSE_PREFECT_API_URL: http://prefect-server:4200/api
      DVSE_SECRET: ${DVSE_SECRET:?set DVSE_SECRET in .env}
      # the lake's Delta tables (and, beside them, the quarantine) on MinIO: any worker or
      # host with the key reads and writes the same lake; commits use conditional puts
      DVSE_LAKE__URI: s3://${DVSE_LAKE_BUCKET:-dvse-lake}/lake
      DVSE_LAKE__S3__ENDPOINT_URL: http://minio:9000
      DVSE_LAKE__S3__ACCESS_KEY_ID: ${DVSE_LAKE_S3_ACCESS_KEY:-dvse-lake}
      DVSE_LAKE__S3__SECRET_ACCESS_KEY: ${DVSE_LAKE_S3_SECRET_KEY:?set DVSE_LAKE_S3_SECRET_KEY in .env}
      DO_NOT_TRACK: "true"
    command: >-
      sh -c "prefect work-pool create dvse-process --type process --overwrite
      && prefect --no-prompt deploy --all
      && prefect worker start --pool dvse-process --type process --with-healthcheck"
    volumes:
      - dvse-data:/data/dvse
    healthcheck:  # the worker's own health endpoint (--with-healthcheck)
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://localhost:8080/health')"]
      interval: 15s
      timeout: 5s
      retries: 10

volumes:
  postgres-data:
  minio-data:
  dvse-data:
