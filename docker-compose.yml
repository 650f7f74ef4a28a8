# condo: the API server and the background worker, sharing one data volume (SQLite file, blobs, models).
#   CONDO_ADMIN_TOKEN=... CONDO_CLIENT_TOKENS=tok1,tok2 docker compose up -d
#   docker compose run --rm server condo scene init smoke /data/datasets/smoke --max-iters 2000
# Both tokens are required: compose refuses to start when either is unset.
# SQLite in WAL mode needs both processes on the same host (one volume, one machine); for several hosts
# set CONDO_DATABASE_URL to a PostgreSQL URL.

x-condo-env: &condo-env
  CONDO_DATA_DIR: /data
  CONDO_ADMIN_TOKEN: ${CONDO_ADMIN_TOKEN:?set CONDO_ADMIN_TOKEN}
  CONDO_CLIENT_TOKENS: ${CONDO_CLIENT_TOKENS:?set CONDO_CLIENT_TOKENS (comma-separated)}
  CONDO_MAX_UPLOAD_BYTES: ${CONDO_MAX_UPLOAD_BYTES:-16777216}
  CONDO_ROUND_MIN_NEW: ${CONDO_ROUND_MIN_NEW:-32}
  OPENBLAS_NUM_THREADS: "1"

services:
  migrate:
    build: .
    image: condo:latest
    environment: *condo-env
    volumes: [condo-data:/data]
    command: ["condo", "db", "upgrade"]
    restart: "no"

  server:
    image: condo:latest
    depends_on:
      migrate: {condition: service_completed_successfully}
    environment: *condo-env
    volumes: [condo-data:/data]
    ports: ["${CONDO_PORT:-8000}:8000"]
    command: ["condo", "serve", "--host", "0.0.0.0", "--port", "8000"]
    healthcheck:
      test: ["CMD", "curl", "-fsS", "http://127.0.0.1:8000/readyz"]
      interval: 10s
      timeout: 3s
      retries: 5
      start_period: 20s
    restart: unless-stopped

  worker:
    image: condo:latest
    depends_on:
      migrate: {condition: service_completed_successfully}
    environment: *condo-env
    volumes: [condo-data:/data]
    command: ["condo", "worker"]
    # alive = it wrote a heartbeat in the last 60 s (it beats every loop, and while a round trains)
    healthcheck:
      test: ["CMD", "condo", "worker", "--healthcheck"]
      interval: 30s
      timeout: 10s
      retries: 3
      start_period: 60s
    stop_grace_period: 30s
    restart: unless-stopped

volumes:
  condo-data:
