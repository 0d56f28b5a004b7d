# Grafana dashboard provisioning: loads every dashboard JSON under the mounted
# deploy/grafana/dashboards (compose mounts it at /var/lib/grafana/dashboards).
apiVersion: 1
providers:
  - name: vla
    folder: VLA
    type: file
    disableDeletion: false
    allowUiUpdates: true
    updateIntervalSeconds: 60
    options:
      path: /var/lib/grafana/dashboards
