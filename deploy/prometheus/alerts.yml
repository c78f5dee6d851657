# Alerting rules for a long saavn run (metric names: saavn_common/bus/telemetry.py). Load them by adding
#   rule_files: ["alerts.yml"]
# to prometheus.yml (with this file next to it); tests: alerts_test.yml (`promtool test rules alerts_test.yml`).
groups:
  - name: saavn
    rules:
      - alert: SaavnLearnerStalled
        expr: increase(saavn_learner_updates_total[5m]) == 0 and saavn_learner_steps_trained_total > 0
        for: 5m
        labels: {severity: critical}
        annotations:
          summary: "learner {{ $labels.instance }} made no PPO update for 10 minutes"
          description: "no usable chunks (see the learner log's 'no usable chunk' line: workers alive, stale, other epoch)"
      - alert: SaavnNoWorkers
        expr: saavn_learner_workers_alive == 0
        for: 2m
        labels: {severity: critical}
        annotations:
          summary: "no sim worker has sent a heartbeat to learner {{ $labels.instance }} for 2 minutes"
      - alert: SaavnLossNotFinite
        expr: (saavn_learner_loss != saavn_learner_loss) or (abs(saavn_learner_loss) == +Inf)
        labels: {severity: critical}
        annotations:
          summary: "{{ $labels.player }} {{ $labels.term }} loss is NaN or infinite"
      - alert: SaavnEvalRegression
        expr: >
          saavn_eval_spl_ratio{env="clean"} < 0.5 * max_over_time(saavn_eval_spl_ratio{env="clean"}[6h])
          and max_over_time(saavn_eval_spl_ratio{env="clean"}[6h]) > 0.2
        for: 30m
        labels: {severity: warning}
        annotations:
          summary: "clean SPL on {{ $labels.split }} fell below half of its 6-hour best for 30 minutes"
      - alert: SaavnDiskNearlyFull
        expr: saavn_learner_disk_free_bytes < 5e9
        for: 5m
        labels: {severity: warning}
        annotations:
          summary: "less than 5 GB free under the learner's run directory ({{ $value | humanize1024 }}B)"
