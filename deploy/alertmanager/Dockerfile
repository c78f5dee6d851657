# Alertmanager from Debian's `prometheus-alertmanager` package, on the same local base as deploy/prometheus (for
# hosts that cannot pull prom/alertmanager; the compose test builds it offline). Same binary path and flags as the
# upstream image, so the compose file's alertmanager service runs it unchanged when only the image name is swapped:
#   docker build -t saavn-alertmanager deploy/alertmanager                                  # apt-get inside
#   (cd deploy/alertmanager/debs && apt-get download prometheus-alertmanager)               # offline: the .deb
#   docker build --build-arg BASE_IMAGE=saavn-base:bookworm -t saavn-alertmanager deploy/alertmanager
ARG BASE_IMAGE=debian:bookworm-slim
FROM ${BASE_IMAGE}
# debs/ may be missing or empty: `Dockerfile` keeps the COPY valid, the RUN then installs from the archive.
COPY Dockerfile debs* /tmp/debs/
# Offline, only the package's files are unpacked: the binaries are static (Go) and read their notification
# templates from /usr/share/prometheus/alertmanager; adduser/tzdata are for the Debian service unit.
RUN set -e; deb=$(ls /tmp/debs/prometheus-alertmanager_*.deb 2>/dev/null | head -n1); \
    if [ -n "$deb" ]; then dpkg-deb -x "$deb" /tmp/pkg && cp -a /tmp/pkg/usr/bin/prometheus-alertmanager /tmp/pkg/usr/bin/amtool /usr/bin/ \
      && mkdir -p /usr/share/prometheus && cp -a /tmp/pkg/usr/share/prometheus/alertmanager /usr/share/prometheus/ \
      && rm -rf /tmp/pkg; \
    else apt-get update && apt-get install -y --no-install-recommends prometheus-alertmanager && rm -rf /var/lib/apt/lists/*; fi; \
    rm -rf /tmp/debs; ln -s /usr/bin/prometheus-alertmanager /bin/alertmanager; /bin/alertmanager --version; \
    mkdir -p /alertmanager /etc/alertmanager && chown nobody:nogroup /alertmanager
USER nobody
WORKDIR /alertmanager
EXPOSE 9093
ENTRYPOINT ["/bin/alertmanager"]
CMD ["--config.file=/etc/alertmanager/alertmanager.yml", "--storage.path=/alertmanager"]
