# Multi-host style deployment: PostgreSQL, Redis, MinIO, the API, N workers, beat, Flower.
#   COGRL_SECRET_KEY=... FLOWER_BASIC_AUTH=user:password MINIO_ROOT_PASSWORD=... \
#     docker compose up --scale worker=4
#   docker compose run --rm api cogrl keys create --scope submit   # the API needs keys in production
# Artifacts (checkpoints, policies, episodes, exports) live in MinIO's bucket, their keys, sizes and
# hashes in PostgreSQL, so workers need no shared volume. A deployment that has artifacts in
# PostgreSQL from before moves them once: docker compose run --rm api cogrl artifacts migrate
x-cogrl: &cogrl
  build: .
  image: cogrl:latest
  environment:
    COGRL_PROFILE: production
    COGRL_SECRET_KEY: ${COGRL_SECRET_KEY:?set COGRL_SECRET_KEY}
    DATABASE_URL: postgresql+psycopg://cogrl:${POSTGRES_PASSWORD:-cogrl}@postgres:5432/cogrl
    BROKER_URL: redis://redis:6379/0
    COGRL_DATA_DIR: /var/lib/cogrl
    # The artifact store: MinIO's bucket, made by minio-bucket below. cogrl uses MinIO's root
    # user here; give it a user of its own, limited to the bucket, where others share MinIO.
    COGRL_ARTIFACT_STORE: s3://cogrl-artifacts/cogrl
    COGRL_S3_ENDPOINT_URL: http://minio:9000
    COGRL_S3_REGION: us-east-1
    COGRL_S3_ACCESS_KEY_ID: ${MINIO_ROOT_USER:-cogrl}
    COGRL_S3_SECRET_ACCESS_KEY: ${MINIO_ROOT_PASSWORD:?set MINIO_ROOT_PASSWORD (8 characters or more)}
    # Set, old runs' episodes and pictures go after that many days (docs/guide.md, "Artifacts: ...").
    # COGRL_RETENTION_DAYS: 90
  depends_on:
    postgres: {condition: service_healthy}
    redis: {condition: service_healthy}
    minio-bucket: {condition: service_completed_successfully}
  restart: unless-stopped

services:
  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: cogrl
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-cogrl}
      POSTGRES_DB: cogrl
    # Each API process pools up to 40 connections (app.db), each worker and beat a few.
    command: ["postgres", "-c", "max_connections=300"]
    volumes: [pgdata:/var/lib/postgresql/data]
    healthcheck: {test: ["CMD", "pg_isready", "-U", "cogrl"], interval: 5s, retries: 20}

  redis:
    image: redis:7
    # Append-only file: queued tasks survive a Redis restart.
    command: ["redis-server", "--appendonly", "yes"]
    volumes: [redisdata:/data]
    healthcheck: {test: ["CMD", "redis-cli", "ping"], interval: 5s, retries: 20}

  # S3-compatible object store for the artifacts, on the compose network only (not published).
  # MinIO publishes its images on quay.io; pin the release your registry serves (MINIO_IMAGE).
  minio:
    image: ${MINIO_IMAGE:-quay.io/minio/minio:RELEASE.2025-04-22T22-12-26Z}
    command: ["server", "/data"]
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER:-cogrl}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:?set MINIO_ROOT_PASSWORD (8 characters or more)}
    volumes: [miniodata:/data]
    restart: unless-stopped

  # One shot: waits for MinIO and makes the bucket (again harmlessly on every start).
  minio-bucket:
    image: ${MC_IMAGE:-quay.io/minio/mc:RELEASE.2025-04-16T18-13-26Z}
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER:-cogrl}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:?set MINIO_ROOT_PASSWORD (8 characters or more)}
    entrypoint: ["/bin/sh", "-c"]
    command:
      - |
        set -e
        for i in $$(seq 60); do
          mc alias set local http://minio:9000 "$$MINIO_ROOT_USER" "$$MINIO_ROOT_PASSWORD" >/dev/null 2>&1 && break
          sleep 1
        done
        mc mb --ignore-existing local/cogrl-artifacts
    depends_on:
      minio: {condition: service_started}
    restart: "no"

  migrate:
    <<: *cogrl
    command: ["cogrl", "migrate"]
    healthcheck: {disable: true}
    restart: "no"

  api:
    <<: *cogrl
    # One API process per core it may use (COGRL_API_PROCESSES), sharing the port.
    command: ["cogrl", "serve", "--host", "0.0.0.0", "--port", "8000", "--processes", "${COGRL_API_PROCESSES:-2}"]
    ports: ["8000:8000"]
    depends_on:
      migrate: {condition: service_completed_successfully}

  # SIGTERM (docker stop) hands running restarts back to the queue within a progress report.
  worker:
    <<: *cogrl
    command: ["cogrl", "worker"]
    stop_grace_period: 60s
    # The image's check is the API's; a worker answers Celery's ping under its node name
    # (`cogrl worker` execs Celery, so the pid in the name is the container's 1).
    healthcheck:
      test: ["CMD-SHELL", "celery -A worker.celery_app inspect ping -d celery@cogrl-$$(hostname)-1 --timeout 10 >/dev/null"]
      interval: 30s
      timeout: 20s
      start_period: 60s
    depends_on:
      migrate: {condition: service_completed_successfully}

  # Beat and the housekeeping queue (the reaper). One is enough; a second is harmless, since each
  # tick is claimed once in the database (app/schedule.py).
  beat:
    <<: *cogrl
    command: ["cogrl", "beat"]
    deploy: {replicas: 1}
    healthcheck:
      test: ["CMD-SHELL", "celery -A worker.celery_app inspect ping -d celery@cogrl-beat-$$(hostname)-1 --timeout 10 >/dev/null"]
      interval: 30s
      timeout: 20s
      start_period: 60s
    depends_on:
      migrate: {condition: service_completed_successfully}

  # Flower shows the workers' task events (on in app/queue.py; a run from its receipt, or from its
  # send with COGRL_TASK_SENT_EVENTS=true). It can revoke tasks and read their
  # arguments, so it answers only with basic auth, and the file holds no default credentials.
  flower:
    image: mher/flower:2.0
    command: ["celery", "--broker=redis://redis:6379/0", "flower", "--port=5555"]
    environment:
      FLOWER_BASIC_AUTH: ${FLOWER_BASIC_AUTH:?set FLOWER_BASIC_AUTH=user:password for Flower}
    ports: ["5555:5555"]
    depends_on:
      redis: {condition: service_healthy}

volumes:
  pgdata:
  redisdata:
  miniodata:
