# Scrapes every saavn service of docker-compose.yml. Metric names: saavn_common/telemetry.py.
global:
  scrape_interval: 5s
  evaluation_interval: 5s

# learner stalled/down, evaluator down, no or too few workers, NaN loss, eval regression, stale checkpoint, missing
# RIRs, disk nearly full (unit-tested: tests/test_alert_rules.py)
rule_files: ["alerts.yml"]

# firing alerts go to the compose stack's Alertmanager (deploy/alertmanager: who is notified, SAAVN_ALERT_WEBHOOK_URL)
alerting:
  alertmanagers:
    - static_configs:
        - targets: ["alertmanager:9093"]

scrape_configs:
  - job_name: router
    static_configs:
      - targets: ["router:9100"]

  - job_name: learner
    static_configs:
      - targets: ["learner:9101"]

  # Scaled workers: the compose service name resolves to one A record per replica
  # (`tasks.sim_worker` is the same list under Docker Swarm), so new replicas are found without a restart.
  - job_name: sim_worker
    dns_sd_configs:
      - names: ["sim_worker", "tasks.sim_worker"]
        type: A
        port: 9102
        refresh_interval: 10s

  - job_name: evaluator
    static_configs:
      - targets: ["evaluator:9103"]
