# Stand-in for the upstream `redis` image in the deploy tests (no registry can be pulled
# on the test machines): Debian's redis-server on the same local base.  Users keep redis:7.
ARG BASE=localhost/koopline-base:bookworm
FROM ${BASE}
RUN apt-get update -qq \
 && apt-get install -y -qq --no-install-recommends redis-server \
 && apt-get clean && rm -rf /var/lib/apt/lists/*
USER redis
EXPOSE 6379
CMD ["redis-server", "--save", "", "--appendonly", "no", "--protected-mode", "no", "--bind", "0.0.0.0"]
