apiVersion: 1
providers:
  - name: saavn
    folder: saavn
    type: file
    disableDeletion: true
    updateIntervalSeconds: 30
    options:
      path: /var/lib/grafana/dashboards
