# koopline control service image: `koopline serve` (HTTP :8000 + gRPC :50051 in one process).
# Build from the repository root:  docker build -f deploy/Dockerfile -t koopline:latest .
# The image never contains torch (the service side is torch-free); bundles are mounted at
# /models; compiled solvers are cached in /var/cache/koopline (mount a volume to keep them).

FROM python:3.11-slim AS build
WORKDIR /src
RUN python -m venv /opt/koopline && /opt/koopline/bin/pip install --no-cache-dir -q --upgrade pip
COPY pyproject.toml README.md koopline_cli.py ./
COPY model_store ./model_store
COPY service ./service
COPY simulator ./simulator
# generate the gRPC code from the .proto (the build step; generated code is never committed)
RUN /opt/koopline/bin/pip install --no-cache-dir -q "grpcio-tools>=1.62" \
 && /opt/koopline/bin/python -m service.grpc_api.codegen \
 && /opt/koopline/bin/pip install --no-cache-dir -q ".[service]" \
 && /opt/koopline/bin/pip uninstall -y -q grpcio-tools

FROM python:3.11-slim
# gcc compiles the feed-forward solver of a bundle on its first load (then cached)
RUN apt-get update -qq && apt-get install -y -qq --no-install-recommends gcc libc6-dev \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --system --uid 10001 --home-dir /nonexistent koopline \
 && mkdir -p /models /var/cache/koopline && chown koopline /var/cache/koopline
COPY --from=build /opt/koopline /opt/koopline
ENV PATH=/opt/koopline/bin:$PATH \
    KOOPLINE_HOST=0.0.0.0 \
    KOOPLINE_MODEL_STORE=/models \
    KOOPLINE_SOLVER_CACHE=/var/cache/koopline \
    PYTHONUNBUFFERED=1
USER koopline
EXPOSE 8000 50051
HEALTHCHECK --interval=10s --timeout=2s --start-period=20s \
  CMD python -c "import urllib.request,sys; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=2).status != 200)"
# KOOPLINE_API_TOKENS and KOOPLINE_ADMIN_TOKEN come from the orchestrator's secrets
CMD ["koopline", "serve"]
