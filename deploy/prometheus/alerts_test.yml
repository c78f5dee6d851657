# promtool test rules alerts_test.yml  (run by tests/test_alert_rules.py)
rule_files: [alerts.yml]
evaluation_interval: 1m
tests:
  - interval: 1m
    input_series:
      - series: 'saavn_learner_updates_total{instance="learner:9101"}'
        values: '0+1x10 10x20'          # updates for 10 min, then none
      - series: 'saavn_learner_steps_trained_total{instance="learner:9101"}'
        values: '0+512x10 5120x20'
      - series: 'saavn_learner_workers_alive{instance="learner:9101"}'
        values: '2x10 0x20'
      - series: 'saavn_learner_loss{instance="learner:9101",player="agent",term="total"}'
        values: '0.5x10 NaN NaN NaN NaN NaN NaN NaN NaN NaN NaN'
      - series: 'saavn_eval_spl_ratio{instance="evaluator:9103",env="clean",split="val_telephone"}'
        values: '0.2+0.05x10 0.1x50'    # rises to 0.7, then drops to 0.1
      - series: 'saavn_learner_disk_free_bytes{instance="learner:9101"}'
        values: '10e9x10 1e9x20'
    alert_rule_test:
      - eval_time: 9m
        alertname: SaavnLearnerStalled
        exp_alerts: []
      - eval_time: 25m
        alertname: SaavnLearnerStalled
        exp_alerts:
          - exp_labels: {severity: critical, instance: "learner:9101"}
            exp_annotations:
              summary: "learner learner:9101 made no PPO update for 10 minutes"
              description: "no usable chunks (see the learner log's 'no usable chunk' line: workers alive, stale, other epoch)"
      - eval_time: 15m
        alertname: SaavnNoWorkers
        exp_alerts:
          - exp_labels: {severity: critical, instance: "learner:9101"}
            exp_annotations:
              summary: "no sim worker has sent a heartbeat to learner learner:9101 for 2 minutes"
      - eval_time: 5m
        alertname: SaavnLossNotFinite
        exp_alerts: []
      - eval_time: 12m
        alertname: SaavnLossNotFinite
        exp_alerts:
          - exp_labels: {severity: critical, instance: "learner:9101", player: agent, term: total}
            exp_annotations:
              summary: "agent total loss is NaN or infinite"
      - eval_time: 30m
        alertname: SaavnEvalRegression
        exp_alerts: []
      - eval_time: 50m
        alertname: SaavnEvalRegression
        exp_alerts:
          - exp_labels: {severity: warning, instance: "evaluator:9103", env: clean, split: val_telephone}
            exp_annotations:
              summary: "clean SPL on val_telephone fell below half of its 6-hour best for 30 minutes"
      - eval_time: 20m
        alertname: SaavnDiskNearlyFull
        exp_alerts:
          - exp_labels: {severity: warning, instance: "learner:9101"}
            exp_annotations:
              summary: "less than 5 GB free under the learner's run directory (953.7MiB)"
