# UFG Studio for a team: the studio (API + live stream + viewer) on PostgreSQL.
#   docker compose up -d --build        # first start prints the admin token: docker compose logs studio
#   docker compose exec studio ufg users add alice --role annotator
# Settings are UFG_* environment variables (server/core/config.py); see docs/deployment.md.
name: ufg-studio

services:
  postgres:
    image: postgres:16
    restart: unless-stopped
    environment:
      POSTGRES_USER: ufg
      POSTGRES_PASSWORD: ${UFG_DB_PASSWORD:-change-me}
      POSTGRES_DB: ufg
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U ufg -d ufg"]
      interval: 5s
      timeout: 5s
      retries: 20
      start_period: 10s

  studio:
    build: .
    image: ufg-studio:latest
    restart: unless-stopped
    depends_on:
      postgres:
        condition: service_healthy
    environment:
      UFG_DATABASE_URL: postgresql+psycopg://ufg:${UFG_DB_PASSWORD:-change-me}@postgres:5432/ufg
      UFG_DATA_DIR: /data
      UFG_HOST: 0.0.0.0
      UFG_PORT: "8000"
      UFG_VIEWER_PORT: "8080"
    # migrations on start: `ufg db upgrade` is a no-op on an up-to-date database; `ufg serve` refuses an un-migrated one
    command: ["sh", "-c", "ufg db upgrade && exec ufg serve --host 0.0.0.0 --port 8000 --viewer-port 8080"]
    ports:
      - "${UFG_PORT:-8000}:8000"
      - "${UFG_VIEWER_PORT:-8080}:8080"
    volumes:
      - studio-data:/data
      - studio-backups:/backups     # docker compose exec studio ufg db backup /backups/$(date +%F)
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/api/health')"]
      interval: 10s
      timeout: 5s
      retries: 6
      start_period: 30s

  # A Ray cluster for batch work (ufg dataset generate --engine ray): docker compose --profile cluster up -d
  # --scale ray-worker=N; the studio reaches it with UFG_RAY_ADDRESS=ray-head:6379. See docs/deployment.md.
  ray-head:
    image: ufg-studio:latest
    profiles: ["cluster"]
    restart: unless-stopped
    environment:
      UFG_DATA_DIR: /data
      UFG_DATABASE_URL: postgresql+psycopg://ufg:${UFG_DB_PASSWORD:-change-me}@postgres:5432/ufg
      RAY_AUTH_MODE: disabled
    command: ["ray", "start", "--head", "--port=6379", "--dashboard-host=0.0.0.0", "--num-cpus=${UFG_RAY_HEAD_CPUS:-1}",
              "--block"]
    shm_size: 2gb
    volumes:
      - studio-data:/data

  ray-worker:
    image: ufg-studio:latest
    profiles: ["cluster"]
    restart: unless-stopped
    depends_on: [ray-head]
    environment:
      UFG_DATA_DIR: /data
      RAY_AUTH_MODE: disabled
    command: ["ray", "start", "--address=ray-head:6379", "--block"]
    shm_size: 2gb
    volumes:
      - studio-data:/data

volumes:
  pgdata:
  studio-data:
  studio-backups:
