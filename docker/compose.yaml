# svdag on one Redis queue: an API, two workers and Redis; the DAG store is a volume
# they all mount (on several hosts, a shared file system such as NFS in its place).
# From the repository root (README.md, "docker/"):
#   DOCKER_BUILDKIT=1 docker build -f docker/Dockerfile -t svdag:latest .
#   mkdir -p docker/keys && SVDAG_KEYS_FILE=docker/keys/keys.json svdag keys add ops --scopes admin
#   chmod 0644 docker/keys/keys.json     # hashes only; the containers' user must read it
#   docker-compose -p svdag -f docker/compose.yaml up -d
# The API listens on every address, so it needs API keys: the key file made on the host
# is bind-mounted read-only, its folder rather than the file, so that `svdag keys add`
# and `revoke` on the host (which replace the file) reach the running API at once.
# Variables, all optional: IMAGE (svdag:latest), REDIS_IMAGE (redis:7-bookworm),
# API_PORT (8000; 127.0.0.1:8000 publishes on loopback alone), KEYS_DIR (./keys).
x-svdag-env: &svdag-env
  SVDAG_QUEUE_URL: redis://redis:6379/0
  SVDAG_DATA: /data
  SVDAG_LOG_LEVEL: info
  SVDAG_JOB_TIMEOUT_BASE: "1800"
  SVDAG_LEASE_SECONDS: "30"

services:
  redis:
    image: ${REDIS_IMAGE:-redis:7-bookworm}
    # The network is the stack's own; Redis is published nowhere.
    command: ["redis-server", "--dir", "/data", "--protected-mode", "no",
              "--appendonly", "yes", "--appendfsync", "everysec"]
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
    image: ${IMAGE:-svdag:latest}
    command: ["svdag", "serve", "--workers", "0", "--host", "0.0.0.0", "--port", "8000"]
    environment:
      <<: *svdag-env
      SVDAG_PORT: "8000"
      SVDAG_KEYS_FILE: /run/svdag/keys/keys.json
    ports:
      - "${API_PORT:-8000}:8000"
    volumes:
      - store:/data
      - kernels:/home/svdag/.cache
      - ${KEYS_DIR:-./keys}:/run/svdag/keys:ro
    depends_on:
      redis:
        condition: service_healthy
    restart: unless-stopped

  worker:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: ${IMAGE:-svdag:latest}
    command: ["svdag", "worker", "--data", "/data"]
    environment:
      <<: *svdag-env
    volumes:
      - store:/data
      - kernels:/home/svdag/.cache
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
  # PoCL's and pyopencl's compiled kernels, for this host's CPU: a container started
  # again (or a new replica) skips the first compile.
  kernels: {}
