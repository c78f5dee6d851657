# Alerting rules for a long saavn run (metric names: saavn_common/telemetry.py). prometheus.yml loads them
# (`rule_files`) and sends what fires to the Alertmanager (`alerting:`; deploy/alertmanager: who is notified).
# Tests: alerts_test.yml (`promtool test rules alerts_test.yml`, run by tests/test_alert_rules.py). Every saavn
# series carries run_id, so the alerts say which run.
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
      # a service that cannot be scraped is down (crashed and not restarted, or its host is gone); absent(): the
      # target is not even configured/resolvable any more. It also fires after the run ended: `docker compose down`
      # the stack or silence it in the Alertmanager.
      - alert: SaavnLearnerDown
        expr: up{job="learner"} == 0 or absent(up{job="learner"})
        for: 1m
        labels: {severity: critical}
        annotations:
          summary: "the learner ({{ $labels.instance }}) has not answered a scrape for 1 minute"
          description: "no updates, no weights, no checkpoints: see the learner's log; a crash restarts it with --resume"
      - alert: SaavnEvaluatorDown
        expr: up{job="evaluator"} == 0 or absent(up{job="evaluator"})
        for: 5m
        labels: {severity: warning}
        annotations:
          summary: "the evaluator ({{ $labels.instance }}) has not answered a scrape for 5 minutes"
          description: "training goes on, but no validation results (and no best checkpoint) are written"
      # the learner checkpoints every dist.ckpt_every updates: 30 minutes without one means a crash now would lose
      # them (a stalled learner, or checkpoints failing to write); also when none was written 30 min after start
      - alert: SaavnCheckpointStale
        expr: >
          (time() - saavn_learner_last_checkpoint_timestamp_seconds > 1800
           and saavn_learner_last_checkpoint_timestamp_seconds > 0)
          or (saavn_learner_last_checkpoint_timestamp_seconds == 0
              and on (job, instance) time() - saavn_service_start_time_seconds > 1800)
        for: 5m
        labels: {severity: warning}
        annotations:
          summary: "learner {{ $labels.instance }}: no checkpoint for over 30 minutes"
      # a missing RIR is played as silence (one log warning): the agent trains on deaf episodes
      - alert: SaavnRirMissing
        expr: rate(saavn_data_rir_missing_total[5m]) > 0
        labels: {severity: warning}
        annotations:
          summary: "{{ $labels.job }} {{ $labels.instance }} plays missing RIRs as silence ({{ $value | humanize }}/s)"
          description: "the data tree is incomplete: `saavn data check --data-root ...` lists what is missing"
      # every unit of the agent's audio embedding silent on a whole batch: a dead ReLU passes no gradient, so the
      # agent navigates from vision alone for the rest of the run (docs/results.md 'Why seed 1 did not learn')
      - alert: SaavnAgentDeaf
        expr: saavn_learner_audio_live_ratio == 0
        for: 10m
        labels: {severity: critical}
        annotations:
          summary: "learner {{ $labels.instance }}: the agent's audio encoder has been silent for 10 minutes"
          description: "the run will not learn to hear again: stop it and restart with a centred input (model.audio_shift) or another seed"
      - alert: SaavnWorkersBelowExpected
        expr: saavn_learner_workers_alive < saavn_learner_workers_expected
        for: 5m
        labels: {severity: warning}
        annotations:
          summary: "{{ $value }} sim worker(s) alive, fewer than the deployment's --expect-workers for 5 minutes"
