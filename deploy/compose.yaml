# A production-shaped layout on one Docker host: PostgreSQL catalog, Redis broker, MinIO as
# S3-compatible object storage, the API, N workers (scale with --scale worker=N) and beat.
# docker compose -f deploy/compose.yaml up -d --scale worker=3
x-flightmet: &flightmet
  image: flightmet:latest
  build: {context: .., dockerfile: deploy/Dockerfile}
  environment:
    FLIGHTMET_CATALOG_URL: postgresql+psycopg://flightmet:flightmet@postgres:5432/flightmet
    FLIGHTMET_BROKER_URL: redis://redis:6379/0
    FLIGHTMET_STORAGE_URL: s3://flightmet/archive
    FLIGHTMET_DATA_DIR: /var/lib/flightmet
    FSSPEC_S3_ENDPOINT_URL: http://minio:9000
    AWS_ACCESS_KEY_ID: flightmet
    AWS_SECRET_ACCESS_KEY: flightmet-secret
  volumes: [scratch:/var/lib/flightmet]
  depends_on:
    migrate: {condition: service_completed_successfully}
    redis: {condition: service_started}
    minio: {condition: service_started}

services:
  postgres:
    image: postgres:16
    environment: {POSTGRES_USER: flightmet, POSTGRES_PASSWORD: flightmet, POSTGRES_DB: flightmet}
    volumes: [pg:/var/lib/postgresql/data]
    healthcheck: {test: ["CMD", "pg_isready", "-U", "flightmet"], interval: 5s}
  redis:
    image: redis:7
    command: ["redis-server", "--appendonly", "yes"]
    volumes: [redis:/data]
  minio:
    image: minio/minio
    command: ["server", "/data"]
    environment: {MINIO_ROOT_USER: flightmet, MINIO_ROOT_PASSWORD: flightmet-secret}
    volumes: [objects:/data]
  migrate:
    <<: *flightmet
    command: ["flightmet", "migrate"]
    depends_on: {postgres: {condition: service_healthy}}
  api:
    <<: *flightmet
    command: ["python", "-m", "service.serve", "--host", "0.0.0.0",
              "--port", "8000", "--workers", "2"]
    ports: ["8000:8000"]
  worker:
    <<: *flightmet
    command: ["celery", "-A", "workers.celery_app", "worker", "-Q", "flightmet",
              "--concurrency", "2", "--loglevel", "INFO"]
    stop_grace_period: 1h
  beat:
    <<: *flightmet
    command: ["celery", "-A", "workers.celery_app", "beat", "--loglevel", "INFO",
              "--schedule", "/var/lib/flightmet/celerybeat-schedule"]

volumes: {pg: {}, redis: {}, objects: {}, scratch: {}}
