#!/bin/sh
# Renders alertmanager.yml with $SAAVN_ALERT_WEBHOOK_URL (empty: no webhook, alerts at the API only) and runs the
# Alertmanager on it. Alertmanager does not expand environment variables in its config, hence the render step.
set -eu
src=${SAAVN_AM_TEMPLATE:-/etc/alertmanager/saavn.yml}
out=${SAAVN_AM_RENDERED:-/tmp/alertmanager.yml}
url="${SAAVN_ALERT_WEBHOOK_URL:-}"
if [ -z "$url" ]; then
  sed '/# webhook-begin/,/# webhook-end/d' "$src" > "$out"
else
  esc=$(printf '%s' "$url" | sed 's/[&|\\]/\\&/g')   # the URL as a literal sed replacement
  sed "s|\"SAAVN_ALERT_WEBHOOK_URL\"|\"$esc\"|" "$src" > "$out"
fi
[ "${1:-}" = "--render-only" ] && exit 0   # tests: check the rendered file with amtool
# --cluster.listen-address= : one Alertmanager, no HA gossip (it would look for a private IP and may fail)
exec /bin/alertmanager --config.file="$out" --storage.path=/alertmanager --cluster.listen-address= "$@"
