# svdag on one Redis queue: an API, two workers and Redis; the DAG store is a volume
# they all mount (on several hosts, a shared file system such as NFS in its place).
# The API listens on every address, so it needs API keys: make the key file first
# (it holds hashes only; the key is printed once) and it travels as a secret:
#   SVDAG_KEYS_FILE=docker/keys.json svdag keys add ops --scopes admin
#   docker compose -f docker/compose.yaml up --build
name: svdag

x-svdag-env: &svdag-env
  SVDAG_QUEUE_URL: redis://redis:6379/0
  SVDAG_DATA: /data
  SVDAG_LOG_LEVEL: info
  SVDAG_JOB_TIMEOUT: "1800"
  SVDAG_LEASE_SECONDS: "30"

services:
  redis:
    image: redis:7-bookworm
    command: ["redis-server", "--appendonly", "yes", "--appendfsync", "everysec"]
    volumes:
      - redis:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  api:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: svdag:latest
    command: ["svdag", "serve", "--workers", "0", "--host", "0.0.0.0", "--port", "8000"]
    environment:
      <<: *svdag-env
      SVDAG_PORT: "8000"
      SVDAG_KEYS_FILE: /run/secrets/svdag_keys
    secrets:
      - svdag_keys
    ports:
      - "8000:8000"
    volumes:
      - store:/data
    depends_on:
      redis:
        condition: service_healthy
    restart: unless-stopped

  worker:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: svdag:latest
    command: ["svdag", "worker", "--data", "/data"]
    environment:
      <<: *svdag-env
    volumes:
      - store:/data
    depends_on:
      redis:
        condition: service_healthy
      api:
        condition: service_started
    deploy:
      replicas: 2
    healthcheck:
      disable: true
    stop_grace_period: 30s
    restart: unless-stopped

volumes:
  store: {}
  redis: {}

secrets:
  svdag_keys:
    file: ./keys.json
