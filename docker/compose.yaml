# docker compose -f docker/compose.yaml up --build
# Keys: put one "role:key" (or "role:sha256:<hex>") per line in docker/keys.txt (roles: operator, robot).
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

volumes:
  lidar-reloc-data: {}

secrets:
  lidar_reloc_keys:
    file: ./keys.txt
