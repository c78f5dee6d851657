# Prometheus from Debian's `prometheus` package, for hosts that cannot pull prom/prometheus (the compose test uses
# it on its local Debian base; docs/deploy.md, "Offline build"). Same flags and paths as the upstream image, so the
# compose file's prometheus service runs it unchanged when only the image name is swapped:
#   docker build -t saavn-prometheus deploy/prometheus                               # apt-get install inside
#   (cd deploy/prometheus/debs && apt-get download prometheus)                       # offline: the package on disk
#   docker build --build-arg BASE_IMAGE=saavn-base:bookworm -t saavn-prometheus deploy/prometheus
ARG BASE_IMAGE=debian:bookworm-slim
FROM ${BASE_IMAGE}
# debs/ may be missing or empty: `Dockerfile` keeps the COPY valid, the RUN then installs from the archive.
COPY Dockerfile debs* /tmp/debs/
# Offline, only the package's files are unpacked: the binary is static, and its dependencies (adduser, the
# classic console's JavaScript) are not needed by the server and its HTTP API.
RUN set -e; deb=$(ls /tmp/debs/prometheus_*.deb 2>/dev/null | head -n1); \
    if [ -n "$deb" ]; then dpkg-deb -x "$deb" /tmp/pkg && cp -a /tmp/pkg/usr/bin/prometheus /usr/bin/ \
      && cp -a /tmp/pkg/usr/share/prometheus /usr/share/ && cp -a /tmp/pkg/etc/prometheus /etc/ && rm -rf /tmp/pkg; \
    else apt-get update && apt-get install -y --no-install-recommends prometheus && rm -rf /var/lib/apt/lists/*; fi; \
    rm -rf /tmp/debs; /usr/bin/prometheus --version; \
    mkdir -p /prometheus /etc/prometheus && chown nobody:nogroup /prometheus
USER nobody
WORKDIR /prometheus
EXPOSE 9090
ENTRYPOINT ["/usr/bin/prometheus"]
CMD ["--config.file=/etc/prometheus/prometheus.yml", "--storage.tsdb.path=/prometheus"]
