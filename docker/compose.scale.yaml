# Scaled out: PostgreSQL, two service replicas sharing it, and nginx in front on port 8000.
#   docker compose -f docker/compose.scale.yaml up --build
# More replicas: copy a cas6d-N block and add it to docker/nginx.conf's upstream.
x-replica: &replica
  build:
    context: ..
    dockerfile: docker/Dockerfile
  image: cas6d-service:0.1.0
  # no --store flag: the store comes from CAS6D_STORE (flags would win over it)
  command: ["python", "-m", "service", "serve", "--host", "0.0.0.0", "--port", "8000"]
  environment:
    CAS6D_STORE: "postgresql://cas6d:cas6d@postgres:5432/cas6d"  # change the password
    CAS6D_THREADS: "2"              # CPU-bound pose work per replica
    CAS6D_QUEUE_SIZE: "8"           # beyond threads + queue: 503 + Retry-After
    CAS6D_CACHE_BYTES: "1073741824" # prepared objects kept in memory per replica
    # CAS6D_API_KEY: "change-me"
  depends_on:
    postgres:
      condition: service_healthy
  read_only: true
  tmpfs:
    - /tmp                          # multipart uploads spool here
  restart: unless-stopped

services:
  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: cas6d
      POSTGRES_PASSWORD: cas6d
      POSTGRES_DB: cas6d
    volumes:
      - cas6d-pg:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "cas6d", "-d", "cas6d"]
      interval: 5s
      timeout: 3s
      retries: 20
    restart: unless-stopped

  cas6d-1: *replica
  cas6d-2: *replica

  lb:
    image: nginx:1.27-alpine
    ports:
      - "8000:8000"
    volumes:
      - ./nginx.conf:/etc/nginx/nginx.conf:ro
    depends_on:
      - cas6d-1
      - cas6d-2
    restart: unless-stopped

volumes:
  cas6d-pg: {}
