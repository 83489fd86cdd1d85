# Multi-host style deployment: PostgreSQL, Redis, the API, N workers, beat, Flower.
#   COGRL_SECRET_KEY=... FLOWER_BASIC_AUTH=user:password docker compose up --scale worker=4
#   docker compose run --rm api cogrl keys create --scope submit   # the API needs keys in production
# Artifacts (checkpoints, policies, episodes) live in PostgreSQL, so workers need no shared volume.
x-cogrl: &cogrl
  build: .
  image: cogrl:latest
  environment:
    COGRL_PROFILE: production
    COGRL_SECRET_KEY: ${COGRL_SECRET_KEY:?set COGRL_SECRET_KEY}
    DATABASE_URL: postgresql+psycopg://cogrl:${POSTGRES_PASSWORD:-cogrl}@postgres:5432/cogrl
    BROKER_URL: redis://redis:6379/0
    COGRL_DATA_DIR: /var/lib/cogrl
  depends_on:
    postgres: {condition: service_healthy}
    redis: {condition: service_healthy}
  restart: unless-stopped

services:
  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: cogrl
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-cogrl}
      POSTGRES_DB: cogrl
    volumes: [pgdata:/var/lib/postgresql/data]
    healthcheck: {test: ["CMD", "pg_isready", "-U", "cogrl"], interval: 5s, retries: 20}

  redis:
    image: redis:7
    # Append-only file: queued tasks survive a Redis restart.
    command: ["redis-server", "--appendonly", "yes"]
    volumes: [redisdata:/data]
    healthcheck: {test: ["CMD", "redis-cli", "ping"], interval: 5s, retries: 20}

  migrate:
    <<: *cogrl
    command: ["cogrl", "migrate"]
    restart: "no"

  api:
    <<: *cogrl
    command: ["cogrl", "serve", "--host", "0.0.0.0", "--port", "8000"]
    ports: ["8000:8000"]
    depends_on:
      migrate: {condition: service_completed_successfully}

  # SIGTERM (docker stop) hands running restarts back to the queue within a progress report.
  worker:
    <<: *cogrl
    command: ["cogrl", "worker"]
    stop_grace_period: 60s
    depends_on:
      migrate: {condition: service_completed_successfully}

  # Beat and the housekeeping queue (the reaper). One is enough; a second is harmless, since each
  # tick is claimed once in the database (app/schedule.py).
  beat:
    <<: *cogrl
    command: ["cogrl", "beat"]
    deploy: {replicas: 1}
    depends_on:
      migrate: {condition: service_completed_successfully}

  # Flower shows the workers' task events (on in app/queue.py). It can revoke tasks and read their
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
