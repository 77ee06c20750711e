# Two forms of the planshift service (README "The service"):
#
#   embedded (one process, SQLite in the volume planshift-data, learning in the server's own workers):
#     docker compose -f docker/compose.yaml --profile embedded up --build
#     -> http://127.0.0.1:8000
#
#   scale-out (PostgreSQL, Redis, two API replicas and two learning workers):
#     docker compose -f docker/compose.yaml --profile scale-out up --build
#     -> replicas on http://127.0.0.1:8001 and http://127.0.0.1:8002 (put your load balancer in front; any
#        replica serves every route, a plan made on one is stepped on the other)
#
# (or: podman compose ...).  Set PLANSHIFT_API_KEY in the environment to require a key on /v1.
x-planshift: &planshift
  build:
    context: ..
    dockerfile: docker/Dockerfile
    args:
      BASE_IMAGE: python:3.11-slim
  image: localhost/planshift:latest
  read_only: true
  tmpfs:
    - /tmp
  ulimits:
    nofile: { soft: 1024, hard: 1024 }
    nproc: { soft: 1024, hard: 1024 }
  stop_grace_period: 20s
  restart: unless-stopped

x-scale-out-env: &scale-out-env
  PLANSHIFT_DATABASE_URL: postgresql://planshift:${PLANSHIFT_DB_PASSWORD:-planshift}@postgres:5432/planshift
  PLANSHIFT_QUEUE_URL: redis://redis:6379/0
  PLANSHIFT_API_KEY: ${PLANSHIFT_API_KEY:-}
  PLANSHIFT_MAX_CONCURRENT_JOBS: ${PLANSHIFT_MAX_CONCURRENT_JOBS:-2}
  PLANSHIFT_LOG_FORMAT: json

x-api-health: &api-health
  test: ["CMD", "python", "-c", "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=4).status == 200 else 1)"]
  interval: 15s
  timeout: 5s
  start_period: 60s
  retries: 3

x-api-depends: &api-depends
  postgres: { condition: service_healthy }
  redis: { condition: service_healthy }

services:
  # ------------------------------------------------------------------ embedded form
  planshift:
    <<: *planshift
    profiles: ["embedded"]
    ports:
      - "127.0.0.1:8000:8000"
    environment:
      PLANSHIFT_API_KEY: ${PLANSHIFT_API_KEY:-}
      PLANSHIFT_MAX_CONCURRENT_JOBS: ${PLANSHIFT_MAX_CONCURRENT_JOBS:-1}
      PLANSHIFT_LOG_FORMAT: json
    volumes:
      - planshift-data:/data

  # ------------------------------------------------------------------ scale-out form
  postgres:
    image: postgres:16-alpine
    profiles: ["scale-out"]
    environment:
      POSTGRES_USER: planshift
      POSTGRES_PASSWORD: ${PLANSHIFT_DB_PASSWORD:-planshift}
      POSTGRES_DB: planshift
    volumes:
      - planshift-postgres:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "planshift", "-d", "planshift"]
      interval: 5s
      timeout: 3s
      retries: 20
    restart: unless-stopped

  redis:
    image: redis:7-alpine
    profiles: ["scale-out"]
    # the queue's state is worth keeping across a restart: append-only file in its volume
    command: ["redis-server", "--appendonly", "yes", "--save", ""]
    volumes:
      - planshift-redis:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 20
    restart: unless-stopped

  api-1:
    <<: *planshift
    profiles: ["scale-out"]
    command: ["python", "-m", "service", "--host", "0.0.0.0", "--port", "8000"]
    ports:
      - "127.0.0.1:8001:8000"
    environment: *scale-out-env
    depends_on: *api-depends
    healthcheck: *api-health

  api-2:
    <<: *planshift
    profiles: ["scale-out"]
    command: ["python", "-m", "service", "--host", "0.0.0.0", "--port", "8000"]
    ports:
      - "127.0.0.1:8002:8000"
    environment: *scale-out-env
    depends_on: *api-depends
    healthcheck: *api-health

  worker-1: &worker
    <<: *planshift
    profiles: ["scale-out"]
    command: ["planshift", "worker", "--metrics-port", "9100"]
    environment: *scale-out-env
    depends_on: *api-depends
    # the worker answers on its metrics port while its main loop runs
    healthcheck:
      test: ["CMD", "python", "-c", "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:9100/metrics', timeout=4).status == 200 else 1)"]
      interval: 15s
      timeout: 5s
      start_period: 30s
      retries: 3
    # SIGTERM: RQ finishes the job in hand (warm shutdown); give learning time before the SIGKILL
    stop_grace_period: 10m

  worker-2:
    <<: *worker

volumes:
  planshift-data: {}
  planshift-postgres: {}
  planshift-redis: {}
