# lidar-reloc REST service. Not built on the development machines (no Docker engine there): keep it simple.
#   docker build -f docker/Dockerfile -t lidar-reloc .      (from the repository root)
# The learned backends need their ONNX files in app/features/models/ before the build
# (`lidar-reloc models export xfeat`); without them set LIDAR_RELOC_BACKEND=sift.
FROM python:3.11-slim

RUN apt-get update \
    && apt-get install -y --no-install-recommends libgomp1 \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /srv/lidar-reloc
COPY pyproject.toml README.md alembic.ini ./
COPY app ./app
COPY migrations ./migrations
COPY openapi ./openapi
# Editable install: the Alembic migrations stay next to the package, where `lidar-reloc db upgrade` finds them.
RUN pip install --no-cache-dir -e . \
    && useradd --system --uid 10001 lidar \
    && mkdir -p /data && chown lidar /data

USER lidar
ENV LIDAR_RELOC_DATA_DIR=/data \
    PYTHONUNBUFFERED=1
VOLUME ["/data"]
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s \
    CMD python -c "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"
# Listening on 0.0.0.0 needs API keys: LIDAR_RELOC_API_KEYS or LIDAR_RELOC_API_KEYS_FILE (see compose.yaml).
CMD ["lidar-reloc", "serve", "--host", "0.0.0.0", "--port", "8000"]
