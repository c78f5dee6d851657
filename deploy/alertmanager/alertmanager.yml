# Who is told when an alert of deploy/prometheus/alerts.yml fires. deploy/docker-compose.yml renders this file with
# start.sh: the webhook URL comes from SAAVN_ALERT_WEBHOOK_URL (left empty, the block between the markers is dropped
# and alerts are only listed at the Alertmanager's UI/API, http://localhost:9093). E-mail, Slack and the others:
# docs/monitoring.md ("Who gets told").
route:
  receiver: saavn
  # one notification per alert name and run; a run-level incident (learner down) is not repeated per series
  group_by: [alertname, run_id]
  group_wait: 10s
  group_interval: 1m
  repeat_interval: 4h
receivers:
  - name: saavn
    # webhook-begin
    webhook_configs:
      - url: "SAAVN_ALERT_WEBHOOK_URL"
        send_resolved: true
    # webhook-end
