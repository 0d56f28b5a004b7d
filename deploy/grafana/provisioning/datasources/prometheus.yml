# Grafana data source provisioning (deploy/compose/compose.yaml mounts this folder at
# /etc/grafana/provisioning): the compose file's Prometheus, the default data source, which the
# dashboard's ${datasource} variable picks.
apiVersion: 1
datasources:
  - name: Prometheus
    uid: prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    jsonData:
      timeInterval: 15s  # = the scrape interval of deploy/prometheus/prometheus.yml
