# Postgres, the map service and the map-building worker, from the repository root:
#
#   docker compose -f docker/compose.yml up -d --build
#   docker compose -f docker/compose.yml exec api atdn keys create --role admin --name ops
#
# The second command prints the first admin key (once, on its last line); every /v1 request
# needs it as `Authorization: Bearer <key>` (the viewer at / asks for it). More keys, vehicle
# keys among them, are made the same way or listed with `atdn keys list`.
#
# Settings are the service's ATDN_* variables (README, Configuration). Set POSTGRES_PASSWORD
# (and ATDN_PORT, the host port; 8000) in the environment or in docker/.env.
services:
  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: atdn
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-atdn}
      POSTGRES_DB: atdn
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U atdn -d atdn"]
      interval: 5s
      timeout: 5s
      retries: 20
    restart: unless-stopped

  api:
    build: &build
      context: ..
      dockerfile: docker/Dockerfile
    image: atdn:latest
    command: ["atdn", "serve", "--host", "0.0.0.0", "--port", "8000"]
    environment: &environment
      ATDN_DATABASE_URL: postgresql+psycopg://atdn:${POSTGRES_PASSWORD:-atdn}@postgres:5432/atdn
      ATDN_DATA_DIR: /data
      # API keys on /v1 (the default, said here so that nobody turns it off by accident)
      ATDN_AUTH: "true"
      # the worker runs in its own container, below
      ATDN_WORKER: "false"
    volumes:
      # encoders installed by imports and the relocalization heads the worker trains live here,
      # so the service and the worker share it; FAISS indexes are rebuilt from Postgres if lost
      - atdn-data:/data
    ports:
      - "${ATDN_PORT:-8000}:8000"
    depends_on:
      postgres:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/health', timeout=5)"]
      interval: 10s
      timeout: 10s
      start_period: 120s
      retries: 5
    restart: unless-stopped

  worker:
    build: *build
    image: atdn:latest
    command: ["atdn", "worker"]
    environment: *environment
    volumes:
      - atdn-data:/data
    depends_on:
      # the service's entrypoint has migrated the database by the time it is healthy
      api:
        condition: service_healthy
    healthcheck:
      # the worker has no port; healthy while it can reach its database
      test: ["CMD", "python", "-c", "import sqlalchemy as sa; from app.core.config import get_settings; sa.create_engine(get_settings().effective_database_url).connect().close()"]
      interval: 30s
      timeout: 10s
      start_period: 60s
      retries: 3
    restart: unless-stopped

volumes:
  postgres-data:
  atdn-data:
