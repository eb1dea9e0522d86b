# Cas6D pose service runtime: CPU, onnxruntime, no torch.
# Build from the repository root:  docker build -f docker/Dockerfile -t cas6d-service .
# (BuildKit reads docker/Dockerfile.dockerignore for this build context.)
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    CAS6D_HOST=0.0.0.0 \
    CAS6D_PORT=8000 \
    CAS6D_STORE=/data

WORKDIR /app
COPY pyproject.toml README.md ./
COPY service ./service
# the onboarding extra (pycolmap): uploads without poses, built by structure from motion
RUN pip install --no-cache-dir '.[postgres,onboarding]' \
    && python -c "import service.api, service.estimators, service.store.postgres, service.sfm"

RUN useradd --system --uid 10001 --no-create-home --home-dir /nonexistent cas6d \
    && mkdir -p /data && chown cas6d:cas6d /data
USER cas6d
VOLUME ["/data"]
EXPOSE 8000

HEALTHCHECK --interval=30s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:' + os.environ.get('CAS6D_PORT', '8000') + '/healthz', timeout=4)"]

CMD ["python", "-m", "service", "serve", "--host", "0.0.0.0", "--port", "8000", "--store", "/data"]
