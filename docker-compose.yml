# The production stack: PostgreSQL (MLflow, Prefect and the upload service's metadata),
# SeaweedFS (S3: the lake's Delta tables, the quarantine, the phones' incoming/ uploads,
# MLflow's artifacts), the MLflow server, the Prefect server, the upload service (`dvse
# api`), a Dask scheduler with its workers, and a Prefect worker that runs the flows of
# prefect.yaml from the `dvse-process` work pool, their tasks fanned out on Dask.
#
#   cp .env.example .env   # fill in the passwords, keys and DVSE_SECRET
#   docker compose up -d
#   docker compose exec api dvse devices add --driver <account id>   # a phone's token
#
# Then point the CLI at it (README, "Production stack"):
#   DVSE_MLFLOW_TRACKING_URI=http://localhost:5000 DVSE_PREFECT_API_URL=http://localhost:4200/api
#   MLFLOW_TRACKING_USERNAME=admin MLFLOW_TRACKING_PASSWORD=... PREFECT_API_AUTH_STRING=...
#
# The S3 server is SeaweedFS (Apache-2.0, released monthly): MinIO's community edition went
# maintenance-only in December 2025 and its last pinned image predates CVE-2025-62506.
# SeaweedFS honours conditional writes (`If-None-Match: *`, seaweedfs#7154, 3.97), atomic
# under concurrent PUTs since 4.17 (seaweedfs#8801): the Delta commits need nothing else.
#
# Security: every published port listens on ${DVSE_BIND:-127.0.0.1} only (put a TLS proxy
# in front to serve a network); MLflow runs its basic-auth app and Prefect checks
# PREFECT_SERVER_API_AUTH_STRING; MLflow, Prefect and the upload service each have their
# own database user (the PostgreSQL superuser only creates them); each S3 user has its own
# key (docker/seaweedfs/s3_config.py): MLflow its bucket, the workers the lake's bucket,
# the upload service incoming/ alone (the phones' presigned URLs carry its rights), the
# analysts read-only.

x-platform: &platform
  image: dvse-platform:latest
  build: .
  restart: unless-stopped

services:
  postgres:
    networks: [data]
    image: postgres:16-alpine
    restart: unless-stopped
    environment:
      POSTGRES_USER: ${POSTGRES_USER:-dvse}
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in .env}
      MLFLOW_DB_PASSWORD: ${MLFLOW_DB_PASSWORD:?set MLFLOW_DB_PASSWORD in .env}
      PREFECT_DB_PASSWORD: ${PREFECT_DB_PASSWORD:?set PREFECT_DB_PASSWORD in .env}
      UPLOADS_DB_PASSWORD: ${UPLOADS_DB_PASSWORD:?set UPLOADS_DB_PASSWORD in .env}
    volumes:
      - postgres-data:/var/lib/postgresql/data
      - ./docker/initdb:/docker-entrypoint-initdb.d:ro
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U $${POSTGRES_USER} -d postgres"]
      interval: 5s
      timeout: 5s
      retries: 20

  s3-config:  # the S3 identities, from .env, before SeaweedFS starts
    networks: [data]
    image: dvse-platform:latest
    build: .
    environment: &s3_keys
      LAKE_BUCKET: ${DVSE_LAKE_BUCKET:-dvse-lake}
      MLFLOW_BUCKET: ${MLFLOW_BUCKET:-mlflow}
      S3_ADMIN_ACCESS_KEY: ${S3_ADMIN_ACCESS_KEY:-dvse-admin}
      S3_ADMIN_SECRET_KEY: ${S3_ADMIN_SECRET_KEY:?set S3_ADMIN_SECRET_KEY in .env}
      MLFLOW_S3_ACCESS_KEY: ${MLFLOW_S3_ACCESS_KEY:-mlflow}
      MLFLOW_S3_SECRET_KEY: ${MLFLOW_S3_SECRET_KEY:?set MLFLOW_S3_SECRET_KEY in .env}
      LAKE_S3_ACCESS_KEY: ${DVSE_LAKE_S3_ACCESS_KEY:-dvse-lake}
      LAKE_S3_SECRET_KEY: ${DVSE_LAKE_S3_SECRET_KEY:?set DVSE_LAKE_S3_SECRET_KEY in .env}
      API_S3_ACCESS_KEY: ${DVSE_API_S3_ACCESS_KEY:-dvse-api}
      API_S3_SECRET_KEY: ${DVSE_API_S3_SECRET_KEY:?set DVSE_API_S3_SECRET_KEY in .env}
      READER_S3_ACCESS_KEY: ${DVSE_READER_S3_ACCESS_KEY:-dvse-reader}
      READER_S3_SECRET_KEY: ${DVSE_READER_S3_SECRET_KEY:?set DVSE_READER_S3_SECRET_KEY in .env}
    command: python /app/docker/seaweedfs/s3_config.py /config/s3.json
    volumes:
      - s3-config:/config
    healthcheck:
      test: ["CMD-SHELL", "test -f /config/s3.json"]
      interval: 2s
      timeout: 2s
      retries: 30

  seaweedfs:
    networks: [data]
    image: chrislusf/seaweedfs:4.44
    restart: unless-stopped
    depends_on:
      s3-config:
        condition: service_completed_successfully
    command: server -dir=/data -s3 -s3.port=8333 -s3.config=/config/s3.json -master.volumeSizeLimitMB=1024
    volumes:
      - seaweedfs-data:/data
      - s3-config:/config:ro
    ports:  # 8333: S3, where phones PUT their uploads and analysts' tools read the lake
      - "${DVSE_BIND:-127.0.0.1}:8333:8333"
    healthcheck:
      test: ["CMD", "wget", "-qO-", "http://127.0.0.1:8333/healthz"]
      interval: 5s
      timeout: 5s
      retries: 30

  s3-init:  # the buckets (the admin key's only use)
    networks: [data]
    image: dvse-platform:latest
    build: .
    depends_on:
      seaweedfs:
        condition: service_healthy
    environment:
      <<: *s3_keys
    command: >-
      python -c "import boto3, os;
      e = os.environ;
      s3 = boto3.client('s3', endpoint_url='http://seaweedfs:8333', region_name='us-east-1',
      aws_access_key_id=e['S3_ADMIN_ACCESS_KEY'], aws_secret_access_key=e['S3_ADMIN_SECRET_KEY']);
      have = {b['Name'] for b in s3.list_buckets()['Buckets']};
      [s3.create_bucket(Bucket=e[b]) for b in ('LAKE_BUCKET', 'MLFLOW_BUCKET') if e[b] not in have]"
    healthcheck:
      test: ["CMD", "python", "-c", "0"]
      interval: 2s
      timeout: 2s
      retries: 30

  mlflow:
    networks: [data]
    <<: *platform
    depends_on:
      postgres:
        condition: service_healthy
      s3-init:
        condition: service_completed_successfully
    environment:
      MLFLOW_S3_ENDPOINT_URL: http://seaweedfs:8333
      AWS_ACCESS_KEY_ID: ${MLFLOW_S3_ACCESS_KEY:-mlflow}
      AWS_SECRET_ACCESS_KEY: ${MLFLOW_S3_SECRET_KEY:?set MLFLOW_S3_SECRET_KEY in .env}
      # from the environment, not the command line (where `ps` would show its password)
      MLFLOW_BACKEND_STORE_URI: postgresql://mlflow:${MLFLOW_DB_PASSWORD:?set MLFLOW_DB_PASSWORD in .env}@postgres:5432/mlflow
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
    networks: [data]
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

  dask-scheduler:
    networks: [compute]
    <<: *platform
    command: dask scheduler --host 0.0.0.0 --port 8786 --dashboard-address :8787
    ports:  # 8787: the Dask dashboard (tasks, workers, memory)
      - "${DVSE_BIND:-127.0.0.1}:8787:8787"
    healthcheck:
      test: ["CMD", "python", "/app/docker/healthcheck.py", "http://localhost:8787/health"]
      interval: 10s
      timeout: 5s
      retries: 30

  dask-worker:  # one process, one thread each; scale with `docker compose up --scale`
    networks: [data, compute]
    <<: *platform
    depends_on:
      dask-scheduler:
        condition: service_healthy
    deploy:
      replicas: 2
    environment: &flows_env
      PREFECT_API_URL: http://prefect-server:4200/api
      PREFECT_API_AUTH_STRING: ${PREFECT_AUTH_STRING:?set PREFECT_AUTH_STRING (user:password) in .env}
      MLFLOW_TRACKING_USERNAME: ${MLFLOW_ADMIN_USER:-admin}
      MLFLOW_TRACKING_PASSWORD: ${MLFLOW_ADMIN_PASSWORD:?set MLFLOW_ADMIN_PASSWORD in .env}
      DVSE_PROFILE: production
      DVSE_WORKDIR: /data/dvse
      DVSE_MLFLOW_TRACKING_URI: http://mlflow:5000
      DVSE_PREFECT_API_URL: http://prefect-server:4200/api
      DVSE_SECRET: ${DVSE_SECRET:?set DVSE_SECRET in .env}
      # the lake's Delta tables (and, beside them, the quarantine) on SeaweedFS: any worker
      # or host with the key reads and writes the same lake; commits use conditional puts
      DVSE_LAKE__URI: s3://${DVSE_LAKE_BUCKET:-dvse-lake}/lake
      DVSE_LAKE__S3__ENDPOINT_URL: http://seaweedfs:8333
      DVSE_LAKE__S3__ACCESS_KEY_ID: ${DVSE_LAKE_S3_ACCESS_KEY:-dvse-lake}
      DVSE_LAKE__S3__SECRET_ACCESS_KEY: ${DVSE_LAKE_S3_SECRET_KEY:?set DVSE_LAKE_S3_SECRET_KEY in .env}
      # the phones' uploads, read (and moved out) with the lake's key
      DVSE_UPLOADS__INCOMING_URI: s3://${DVSE_LAKE_BUCKET:-dvse-lake}/incoming
      DVSE_UPLOADS__DATABASE_URL: postgresql+psycopg://uploads:${UPLOADS_DB_PASSWORD:?set UPLOADS_DB_PASSWORD in .env}@postgres:5432/uploads
      # the flows' tasks on the Dask cluster
      DVSE_ORCHESTRATION__TASK_RUNNER: dask
      DVSE_ORCHESTRATION__DASK_ADDRESS: tcp://dask-scheduler:8786
      DVSE_ORCHESTRATION__TORCH_THREADS: "1"
      DO_NOT_TRACK: "true"
    command: dask worker tcp://dask-scheduler:8786 --nworkers 1 --nthreads 1 --dashboard-address :8789
    volumes:
      - dvse-data:/data/dvse
    healthcheck:
      test: ["CMD", "python", "/app/docker/healthcheck.py", "http://localhost:8789/health"]
      interval: 10s
      timeout: 5s
      retries: 30

  api:  # the upload service: phones start, PUT (to SeaweedFS), complete, poll
    networks: [data]
    <<: *platform
    depends_on:
      postgres:
        condition: service_healthy
      s3-init:
        condition: service_completed_successfully
      prefect-server:
        condition: service_healthy
    environment:
      PREFECT_API_URL: http://prefect-server:4200/api
      PREFECT_API_AUTH_STRING: ${PREFECT_AUTH_STRING:?set PREFECT_AUTH_STRING (user:password) in .env}
      DVSE_PROFILE: production
      DVSE_WORKDIR: /data/api
      DVSE_PREFECT_API_URL: http://prefect-server:4200/api
      DVSE_SECRET: ${DVSE_SECRET:?set DVSE_SECRET in .env}
      DVSE_UPLOADS__INCOMING_URI: s3://${DVSE_LAKE_BUCKET:-dvse-lake}/incoming
      DVSE_UPLOADS__S3__ENDPOINT_URL: http://seaweedfs:8333
      DVSE_UPLOADS__S3__ACCESS_KEY_ID: ${DVSE_API_S3_ACCESS_KEY:-dvse-api}
      DVSE_UPLOADS__S3__SECRET_ACCESS_KEY: ${DVSE_API_S3_SECRET_KEY:?set DVSE_API_S3_SECRET_KEY in .env}
      # the S3 address as phones reach it (the presigned URLs' host)
      DVSE_UPLOADS__PUBLIC_S3_URL: ${DVSE_PUBLIC_S3_URL:-http://127.0.0.1:8333}
      DVSE_UPLOADS__PUBLIC_URL: ${DVSE_PUBLIC_API_URL:-http://127.0.0.1:8000}
      DVSE_UPLOADS__DATABASE_URL: postgresql+psycopg://uploads:${UPLOADS_DB_PASSWORD:?set UPLOADS_DB_PASSWORD in .env}@postgres:5432/uploads
      # each completed upload: a run of the ingest deployment for it (its tasks on Dask)
      DVSE_UPLOADS__TRIGGER: deployment
      DO_NOT_TRACK: "true"
    command: dvse api --host 0.0.0.0 --port 8000
    ports:
      - "${DVSE_BIND:-127.0.0.1}:8000:8000"
    healthcheck:
      test: ["CMD", "python", "/app/docker/healthcheck.py", "http://localhost:8000/healthz"]
      interval: 10s
      timeout: 5s
      retries: 30

  worker:
    networks: [data, compute]
    <<: *platform
    depends_on:
      mlflow:
        condition: service_healthy
      prefect-server:
        condition: service_healthy
      dask-scheduler:
        condition: service_healthy
    environment:
      <<: *flows_env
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

networks:
  # the upload service faces phones: it is on `data` alone, never on `compute`, where the
  # Dask scheduler (no authentication) runs code on workers that hold the lake's key
  data:
  compute:

volumes:
  postgres-data:
  seaweedfs-data:
  s3-config:
  dvse-data:
