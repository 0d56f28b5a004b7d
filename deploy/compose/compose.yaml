# vla-server with Prometheus (scraping it, with the alert rules) and Grafana (the dashboard and
# its data source provisioned). From this folder:
#
#   docker compose up -d --build                         # one GPU, embedded tiny model
#   VLA_CHECKPOINTS=/ckpt VLA_MODEL=/models/openvla-7b docker compose up -d --build
#   VLA_CUDA=OFF docker compose -f compose.yaml -f compose.cpu.yaml up -d --build   # CPU only
#
# gRPC on :50051, metrics on :9464, Prometheus on :9090, Grafana on :3000 (dashboard "vla-server"
# in folder VLA; admin password from GRAFANA_ADMIN_PASSWORD, default "admin").
name: vla

services:
  vla-server:
    image: vla-server:${VLA_IMAGE_TAG:-latest}
    build:
      context: ../..
      args:
        VLA_CUDA: ${VLA_CUDA:-ON}
    # Appended to the image's ENTRYPOINT flags (the last of a repeated flag wins).
    command: ["--model=${VLA_MODEL:-/opt/vla/models/openvla-tiny}"]
    volumes:
      - ${VLA_CHECKPOINTS:-./checkpoints}:/models:ro
    ports:
      - "50051:50051"
      - "9464:9464"
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
    restart: unless-stopped

  prometheus:
    image: prom/prometheus:v2.53.2
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=15d
    volumes:
      - ../prometheus:/etc/prometheus:ro
      - prometheus-data:/prometheus
    ports:
      - "9090:9090"
    depends_on:
      - vla-server
    restart: unless-stopped

  grafana:
    image: grafana/grafana:11.2.0
    environment:
      GF_SECURITY_ADMIN_PASSWORD: ${GRAFANA_ADMIN_PASSWORD:-admin}
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /var/lib/grafana/dashboards/vla-server.json
    volumes:
      - ../grafana/provisioning:/etc/grafana/provisioning:ro
      - ../grafana/dashboards:/var/lib/grafana/dashboards:ro
      - grafana-data:/var/lib/grafana
    ports:
      - "3000:3000"
    depends_on:
      - prometheus
    restart: unless-stopped

volumes:
  prometheus-data:
  grafana-data:
