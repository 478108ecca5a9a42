# Stand-in for the upstream `prom/prometheus` image in the deploy tests: Debian's
# prometheus on the same local base, with the upstream image's paths (config at
# /etc/prometheus/prometheus.yml, data under /prometheus).  Users keep prom/prometheus.
ARG BASE=localhost/koopline-base:bookworm
FROM ${BASE}
RUN apt-get update -qq \
 && apt-get install -y -qq --no-install-recommends prometheus \
 && apt-get clean && rm -rf /var/lib/apt/lists/* \
 && mkdir -p /prometheus && chown prometheus /prometheus
USER prometheus
EXPOSE 9090
ENTRYPOINT ["/usr/bin/prometheus"]
CMD ["--config.file=/etc/prometheus/prometheus.yml", "--storage.tsdb.path=/prometheus", "--web.listen-address=:9090"]
