# An alertmanager.yml that mails the on-call address and posts to a Slack channel (docs/monitoring.md). Use it in
# place of deploy/alertmanager/alertmanager.yml (an override mounting it at /etc/alertmanager/saavn.yml: start.sh
# leaves a file without the webhook placeholder as it is). Checked by `amtool check-config` in the test suite.
route:
  receiver: oncall
  group_by: [alertname, run_id]
  group_wait: 10s
  group_interval: 1m
  repeat_interval: 4h
  routes:
    # warnings (stale checkpoint, missing RIRs, too few workers, ...) only to the channel; critical ones also by mail
    - matchers: ['severity="warning"']
      receiver: channel
receivers:
  - name: oncall
    email_configs:
      - to: oncall@example.org
        from: saavn-alerts@example.org
        smarthost: smtp.example.org:587
        auth_username: saavn-alerts@example.org
        auth_password: change-me          # or keep this file out of the repository
        send_resolved: true
    slack_configs:
      - api_url_file: /etc/alertmanager/slack_webhook_url   # the incoming-webhook URL, in a mounted secret
        channel: "#saavn-runs"
        send_resolved: true
  - name: channel
    slack_configs:
      - api_url_file: /etc/alertmanager/slack_webhook_url
        channel: "#saavn-runs"
        send_resolved: true
