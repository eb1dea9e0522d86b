# docker compose -f docker/compose.yaml up --build
services:
  cas6d:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: cas6d-service:0.1.0
    ports:
      - "8000:8000"
    environment:
      CAS6D_THREADS: "2"          # CPU-bound pose work per process
      CAS6D_QUEUE_SIZE: "8"       # waiting jobs beyond the threads; more -> 503 + Retry-After
      CAS6D_WORKERS: "1"          # uvicorn processes (they share the store)
      CAS6D_ESTIMATOR: "cascade"
      # CAS6D_API_KEY: "change-me"  # when set, X-API-Key is required (not on /healthz, /readyz)
    volumes:
      - cas6d-store:/data
    read_only: true
    tmpfs:
      - /tmp                      # multipart uploads spool here
    restart: unless-stopped

volumes:
  cas6d-store: {}
