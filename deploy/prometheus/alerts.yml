# Alerting rules of vla-server (loaded by deploy/prometheus/prometheus.yml). Every expression
# uses only metrics the server exports (server/metrics.cc) and the scrape job "vla-server".
# tests/deploy: `promtool check rules` on this file, `promtool test rules` on
# tests/deploy/alerts_test.yml (each alert fires on the series it is about, and only then), and
# a real Prometheus loads it next to a live server.
#
# Thresholds are for the CUDA backend serving OpenVLA-7B (BENCHMARKS.md: ~36 ms a step at batch
# 1); a CPU deployment wants a higher VlaStepLatencyP99High threshold.
groups:
  - name: vla-server
    rules:
      - alert: VlaServerDown
        expr: up{job="vla-server"} == 0
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "vla-server {{ $labels.instance }} is not answering /metrics"
          description: "Prometheus has failed to scrape {{ $labels.instance }} for 1 minute."

      - alert: VlaStepLatencyP99High
        expr: |
          histogram_quantile(0.99,
            sum by (instance, le) (rate(vla_step_duration_seconds_bucket{job="vla-server", stage="total"}[5m]))
          ) > 0.25
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "p99 step latency of {{ $labels.instance }} is {{ $value | humanizeDuration }}"
          description: "The server-side p99 of Step/Predict (stage total) has been above 250 ms for 10 minutes."

      # Codes that are the server's fault (or its capacity's): not a client's bad request.
      - alert: VlaServerErrors
        expr: |
          sum by (instance, code) (rate(vla_requests_total{job="vla-server", code=~"INTERNAL|UNKNOWN|DATA_LOSS|UNAVAILABLE|DEADLINE_EXCEEDED|RESOURCE_EXHAUSTED"}[5m]))
            / ignoring (code) group_left
          sum by (instance) (rate(vla_requests_total{job="vla-server"}[5m]))
            > 0.01
        for: 5m
        labels:
          severity: critical
        annotations:
          summary: "{{ $labels.code }} on {{ $value | humanizePercentage }} of the RPCs of {{ $labels.instance }}"
          description: "More than 1 % of the RPCs have answered {{ $labels.code }} for 5 minutes."

      # Clients' errors (bad requests, unknown or expired sessions, missing credentials): a
      # misbehaving or misconfigured robot fleet, not a broken server.
      - alert: VlaClientErrorsHigh
        expr: |
          sum by (instance, code) (rate(vla_requests_total{job="vla-server", code=~"INVALID_ARGUMENT|NOT_FOUND|FAILED_PRECONDITION|OUT_OF_RANGE|UNAUTHENTICATED|PERMISSION_DENIED|ALREADY_EXISTS"}[5m]))
            / ignoring (code) group_left
          sum by (instance) (rate(vla_requests_total{job="vla-server"}[5m]))
            > 0.10
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.code }} on {{ $value | humanizePercentage }} of the RPCs of {{ $labels.instance }}"
          description: "More than 10 % of the RPCs have answered {{ $labels.code }} for 10 minutes."

      - alert: VlaKvCacheNearFull
        expr: |
          vla_kv_cache_bytes{job="vla-server", state="used"}
            / ignoring (state)
          vla_kv_cache_bytes{job="vla-server", state="budget"}
            > 0.9
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "KV cache of {{ $labels.instance }} is {{ $value | humanizePercentage }} full"
          description: "New sessions are refused (RESOURCE_EXHAUSTED) once the budget is spent; raise --kv_cache_budget_bytes or add a replica."

