# Prometheus scrape configuration of vla-server (deploy/compose/compose.yaml mounts this folder
# at /etc/prometheus). The job name "vla-server" is the one deploy/prometheus/alerts.yml and the
# Grafana dashboard select on. tests/deploy runs a real Prometheus on this file (targets and the
# interval replaced) and checks it with `promtool check config`.
global:
  scrape_interval: 15s
  scrape_timeout: 10s
  evaluation_interval: 15s

rule_files:
  - alerts.yml

scrape_configs:
  - job_name: vla-server
    metrics_path: /metrics
    static_configs:
      # HOST:PORT of each replica's --metrics_listen (compose: the vla-server service).
      - targets: ["vla-server:9464"]
