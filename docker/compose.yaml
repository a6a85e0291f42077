# docker compose -f docker/compose.yaml up --build                    (one process, SQLite: the default)
# docker compose -f docker/compose.yaml --profile scaled up --build   (PostgreSQL, 2 API replicas, 2 workers,
#   nginx on :8080; scale with --scale api=N --scale worker=M; the maps volume is the shared map store)
# Keys: put one "role:key" (or "role:sha256:<hex>") per line in docker/keys.txt (roles: operator, robot).
# Monitoring: Prometheus on :9090 (docker/prometheus: scrape config and alert rules), Grafana on :3000
# (docker/grafana: the lidar-reloc dashboard, provisioned; default login admin / admin).
services:
  lidar-reloc:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    ports:
      - "8000:8000"
    environment:
      LIDAR_RELOC_API_KEYS_FILE: /run/secrets/lidar_reloc_keys
      LIDAR_RELOC_BACKEND: xfeat
      # LIDAR_RELOC_MAX_CONCURRENT_RELOCALIZATIONS: "2"   # default: the container's cores
    secrets:
      - lidar_reloc_keys
    volumes:
      - lidar-reloc-data:/data
    restart: unless-stopped

  prometheus:
    image: prom/prometheus:v2.53.0
    ports:
      - "9090:9090"
    volumes:
      - ./prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - ./prometheus/alerts.yml:/etc/prometheus/alerts.yml:ro
    depends_on:
      - lidar-reloc
    restart: unless-stopped

  grafana:
    image: grafana/grafana:11.1.0
    ports:
      - "3000:3000"
    volumes:
      - ./grafana/provisioning/datasources.yml:/etc/grafana/provisioning/datasources/lidar-reloc.yml:ro
      - ./grafana/provisioning/dashboards.yml:/etc/grafana/provisioning/dashboards/lidar-reloc.yml:ro
      - ./grafana/lidar-reloc.json:/var/lib/grafana/dashboards/lidar-reloc.json:ro
    depends_on:
      - prometheus
    restart: unless-stopped

  # ---- the scaled profile: state in PostgreSQL, jobs through its queue, maps on one shared volume ----------
  postgres:
    profiles: ["scaled"]
    image: postgres:16
    environment:
      POSTGRES_USER: lidar
      POSTGRES_PASSWORD: lidar
      POSTGRES_DB: lidar_reloc
    volumes:
      - lidar-reloc-postgres:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U lidar -d lidar_reloc"]
      interval: 5s
      timeout: 3s
      retries: 20
    restart: unless-stopped

  api:
    profiles: ["scaled"]
    build:
      context: ..
      dockerfile: docker/Dockerfile
    command: ["lidar-reloc", "serve", "--no-worker", "--host", "0.0.0.0", "--port", "8000"]
    environment: &scaled-env
      LIDAR_RELOC_DATABASE_URL: postgresql+psycopg://lidar:lidar@postgres:5432/lidar_reloc
      LIDAR_RELOC_API_KEYS_FILE: /run/secrets/lidar_reloc_keys
      LIDAR_RELOC_BACKEND: xfeat
    secrets:
      - lidar_reloc_keys
    volumes:
      - lidar-reloc-maps:/data
    depends_on:
      postgres:
        condition: service_healthy
    deploy:
      replicas: 2
    restart: unless-stopped

  worker:
    profiles: ["scaled"]
    build:
      context: ..
      dockerfile: docker/Dockerfile
    command: ["lidar-reloc", "worker"]
    environment: *scaled-env
    secrets:
      - lidar_reloc_keys
    volumes:
      - lidar-reloc-maps:/data
    depends_on:
      postgres:
        condition: service_healthy
    healthcheck:  # a worker has no HTTP: alive while its process runs
      test: ["CMD-SHELL", "kill -0 1"]
      interval: 30s
    deploy:
      replicas: 2
    restart: unless-stopped

  balancer:
    profiles: ["scaled"]
    image: nginx:1.27
    ports:
      - "8080:8080"
    volumes:
      - ./nginx/scaled.conf:/etc/nginx/conf.d/default.conf:ro
    depends_on:
      - api
    healthcheck:
      test: ["CMD-SHELL", "curl -fs http://127.0.0.1:8080/healthz || exit 1"]
      interval: 10s
    restart: unless-stopped

volumes:
  lidar-reloc-data: {}
  lidar-reloc-maps: {}
  lidar-reloc-postgres: {}

secrets:
  lidar_reloc_keys:
    file: ./keys.txt
