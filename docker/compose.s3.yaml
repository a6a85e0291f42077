# docker compose -f docker/compose.yaml -f docker/compose.s3.yaml --profile scaled up --build
# The scaled profile with its maps in an S3-compatible object store instead of one shared volume: replicas
# and workers share only PostgreSQL and the bucket, each keeps a cache of its own in its container's /data.
# The store here is OpenStack Swift's all-in-one image (s3api, tempauth user test:tester / testing); point
# LIDAR_RELOC_MAP_STORE_ENDPOINT_URL and the AWS_* variables at any S3 endpoint instead. Not run by CI (no
# Docker there): tests/api/test_s3_map_store.py runs the same processes against Debian's Swift.
services:
  s3:
    profiles: ["scaled"]
    image: openstackswift/saio:latest
    healthcheck:
      test: ["CMD-SHELL", "python3 -c \"import urllib.request as u; u.urlopen('http://127.0.0.1:8080/healthcheck')\""]
      interval: 5s
      retries: 30
    volumes:
      - lidar-reloc-s3:/srv
    restart: unless-stopped

  api:
    environment: &s3-env
      LIDAR_RELOC_MAP_STORE: s3://lidar-reloc-maps
      LIDAR_RELOC_MAP_STORE_ENDPOINT_URL: http://s3:8080
      AWS_ACCESS_KEY_ID: "test:tester"
      AWS_SECRET_ACCESS_KEY: testing
      AWS_DEFAULT_REGION: us-east-1
    volumes:
      - /data  # replaces the shared maps volume: a cache per container
    depends_on:
      s3:
        condition: service_healthy

  worker:
    environment: *s3-env
    volumes:
      - /data
    depends_on:
      s3:
        condition: service_healthy

volumes:
  lidar-reloc-s3: {}
