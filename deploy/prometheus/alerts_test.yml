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
  # learner / evaluator down: scrapes fail from minute 5 (the evaluator's only from minute 10)
  - interval: 1m
    input_series:
      - series: 'up{job="learner",instance="learner:9101"}'
        values: '1x4 0x20'
      - series: 'up{job="evaluator",instance="evaluator:9103"}'
        values: '1x9 0x20'
    alert_rule_test:
      - eval_time: 5m
        alertname: SaavnLearnerDown
        exp_alerts: []
      - eval_time: 7m
        alertname: SaavnLearnerDown
        exp_alerts:
          - exp_labels: {severity: critical, job: learner, instance: "learner:9101"}
            exp_annotations:
              summary: "the learner (learner:9101) has not answered a scrape for 1 minute"
              description: "no updates, no weights, no checkpoints: see the learner's log; a crash restarts it with --resume"
      - eval_time: 12m
        alertname: SaavnEvaluatorDown
        exp_alerts: []
      - eval_time: 16m
        alertname: SaavnEvaluatorDown
        exp_alerts:
          - exp_labels: {severity: warning, job: evaluator, instance: "evaluator:9103"}
            exp_annotations:
              summary: "the evaluator (evaluator:9103) has not answered a scrape for 5 minutes"
              description: "training goes on, but no validation results (and no best checkpoint) are written"
  # no learner target at all (absent): fires with the job label
  - interval: 1m
    input_series:
      - series: 'up{job="router",instance="router:9100"}'
        values: '1x10'
    alert_rule_test:
      - eval_time: 3m
        alertname: SaavnLearnerDown
        exp_alerts:
          - exp_labels: {severity: critical, job: learner}
            exp_annotations:
              summary: "the learner () has not answered a scrape for 1 minute"
              description: "no updates, no weights, no checkpoints: see the learner's log; a crash restarts it with --resume"
  # checkpoints every 10 min until minute 20, then none; a second learner that never checkpoints
  - interval: 1m
    input_series:
      - series: 'saavn_learner_last_checkpoint_timestamp_seconds{job="learner",instance="learner:9101"}'
        values: '0x9 600x10 1200x60'
      - series: 'saavn_service_start_time_seconds{job="learner",instance="learner:9101"}'
        values: '0x80'
      - series: 'saavn_learner_last_checkpoint_timestamp_seconds{job="learner",instance="other:9101"}'
        values: '0x80'
      - series: 'saavn_service_start_time_seconds{job="learner",instance="other:9101"}'
        values: '0x80'
    alert_rule_test:
      - eval_time: 25m
        alertname: SaavnCheckpointStale
        exp_alerts: []
      - eval_time: 58m
        alertname: SaavnCheckpointStale
        exp_alerts:
          - exp_labels: {severity: warning, job: learner, instance: "learner:9101"}
            exp_annotations:
              summary: "learner learner:9101: no checkpoint for over 30 minutes"
          - exp_labels: {severity: warning, job: learner, instance: "other:9101"}
            exp_annotations:
              summary: "learner other:9101: no checkpoint for over 30 minutes"
  # missing RIRs from minute 10 on one worker; workers alive 3 of 4 expected from minute 10
  - interval: 1m
    input_series:
      - series: 'saavn_data_rir_missing_total{job="sim_worker",instance="10.0.0.5:9102"}'
        values: '0x10 0+6x10'
      - series: 'saavn_data_rir_missing_total{job="sim_worker",instance="10.0.0.6:9102"}'
        values: '0x20'
      - series: 'saavn_learner_workers_alive{job="learner",instance="learner:9101"}'
        values: '4x10 3x20'
      - series: 'saavn_learner_workers_expected{job="learner",instance="learner:9101"}'
        values: '4x30'
    alert_rule_test:
      - eval_time: 9m
        alertname: SaavnRirMissing
        exp_alerts: []
      - eval_time: 18m
        alertname: SaavnRirMissing
        exp_alerts:
          - exp_labels: {severity: warning, job: sim_worker, instance: "10.0.0.5:9102"}
            exp_annotations:
              summary: "sim_worker 10.0.0.5:9102 plays missing RIRs as silence (100m/s)"
              description: "the data tree is incomplete: `saavn data check --data-root ...` lists what is missing"
      - eval_time: 13m
        alertname: SaavnWorkersBelowExpected
        exp_alerts: []
      - eval_time: 16m
        alertname: SaavnWorkersBelowExpected
        exp_alerts:
          - exp_labels: {severity: warning, job: learner, instance: "learner:9101"}
            exp_annotations:
              summary: "3 sim worker(s) alive, fewer than the deployment's --expect-workers for 5 minutes"
  # the audio encoder hears for 10 minutes, then every unit is silent
  - interval: 1m
    input_series:
      - series: 'saavn_learner_audio_live_ratio{job="learner",instance="learner:9101"}'
        values: '0.5x10 0x20'
    alert_rule_test:
      - eval_time: 15m
        alertname: SaavnAgentDeaf
        exp_alerts: []
      - eval_time: 25m
        alertname: SaavnAgentDeaf
        exp_alerts:
          - exp_labels: {severity: critical, job: learner, instance: "learner:9101"}
            exp_annotations:
              summary: "learner learner:9101: the agent's audio encoder has been silent for 10 minutes"
              description: "the run will not learn to hear again: stop it and restart with a centred input (model.audio_shift) or another seed"
