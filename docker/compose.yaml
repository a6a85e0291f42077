# docker compose -f docker/compose.yaml up --build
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

volumes:
  lidar-reloc-data: {}

secrets:
  lidar_reloc_keys:
    file: ./keys.txt
