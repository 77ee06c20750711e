# docker compose -f docker/compose.yaml up --build     (or: podman compose ...)
# The service listens on 127.0.0.1:8000; models and jobs persist in the named volume planshift-data.
services:
  planshift:
    build:
      context: ..
      dockerfile: docker/Dockerfile
      args:
        BASE_IMAGE: python:3.11-slim
    image: localhost/planshift:latest
    ports:
      - "127.0.0.1:8000:8000"
    environment:
      PLANSHIFT_API_KEY: ${PLANSHIFT_API_KEY:-}
      PLANSHIFT_MAX_CONCURRENT_JOBS: ${PLANSHIFT_MAX_CONCURRENT_JOBS:-1}
      PLANSHIFT_LOG_FORMAT: json
    volumes:
      - planshift-data:/data
    read_only: true
    tmpfs:
      - /tmp
    ulimits:
      nofile: { soft: 1024, hard: 1024 }
      nproc: { soft: 1024, hard: 1024 }
    stop_grace_period: 20s
    restart: unless-stopped

volumes:
  planshift-data: {}
