# `promtool test rules` unit tests of deploy/prometheus/alerts.yml (run by test_deploy.py):
# each alert fires for the instance whose series cross its threshold, after its `for`, with
# its labels and annotations rendered, and stays silent for the healthy instance.
rule_files:
  - ../../deploy/prometheus/alerts.yml
evaluation_interval: 1m

tests:
  - name: server down
    interval: 1m
    input_series:
      - series: 'up{job="vla-server", instance="a:9464"}'
        values: '1 1 0 0 0 0 0'
      - series: 'up{job="vla-server", instance="b:9464"}'
        values: '1x6'
    alert_rule_test:
      - eval_time: 2m  # down, but not yet for 1 minute
        alertname: VlaServerDown
        exp_alerts: []
      - eval_time: 5m
        alertname: VlaServerDown
        exp_alerts:
          - exp_labels: {severity: critical, job: vla-server, instance: "a:9464"}
            exp_annotations:
              summary: "vla-server a:9464 is not answering /metrics"
              description: "Prometheus has failed to scrape a:9464 for 1 minute."

  - name: p99 step latency
    interval: 1m
    input_series:
      # a: 10 steps a minute, all between 250 and 500 ms -> p99 = 0.25 + 0.25 * 0.99 = 497.5 ms
      - series: 'vla_step_duration_seconds_bucket{job="vla-server", instance="a:9464", stage="total", le="0.25"}'
        values: '0x30'
      - series: 'vla_step_duration_seconds_bucket{job="vla-server", instance="a:9464", stage="total", le="0.5"}'
        values: '0+10x30'
      - series: 'vla_step_duration_seconds_bucket{job="vla-server", instance="a:9464", stage="total", le="+Inf"}'
        values: '0+10x30'
      # a's vision stage is slow too, but only stage="total" counts
      - series: 'vla_step_duration_seconds_bucket{job="vla-server", instance="a:9464", stage="vision", le="+Inf"}'
        values: '0+10x30'
      # b: every step under 25 ms
      - series: 'vla_step_duration_seconds_bucket{job="vla-server", instance="b:9464", stage="total", le="0.025"}'
        values: '0+10x30'
      - series: 'vla_step_duration_seconds_bucket{job="vla-server", instance="b:9464", stage="total", le="0.25"}'
        values: '0+10x30'
      - series: 'vla_step_duration_seconds_bucket{job="vla-server", instance="b:9464", stage="total", le="0.5"}'
        values: '0+10x30'
      - series: 'vla_step_duration_seconds_bucket{job="vla-server", instance="b:9464", stage="total", le="+Inf"}'
        values: '0+10x30'
    alert_rule_test:
      - eval_time: 8m  # slow for less than 10 minutes
        alertname: VlaStepLatencyP99High
        exp_alerts: []
      - eval_time: 20m
        alertname: VlaStepLatencyP99High
        exp_alerts:
          - exp_labels: {severity: warning, instance: "a:9464"}
            exp_annotations:
              summary: "p99 step latency of a:9464 is 497.5ms"
              description: "The server-side p99 of Step/Predict (stage total) has been above 250 ms for 10 minutes."

  - name: error rates by code
    interval: 1m
    input_series:
      # a: 100 OK, 5 INTERNAL, 1 INVALID_ARGUMENT a minute -> 5/106 = 4.7 % server errors, 0.9 % client
      - series: 'vla_requests_total{job="vla-server", instance="a:9464", transport="grpc", rpc="Step", code="OK"}'
        values: '0+100x30'
      - series: 'vla_requests_total{job="vla-server", instance="a:9464", transport="grpc", rpc="Step", code="INTERNAL"}'
        values: '0+5x30'
      - series: 'vla_requests_total{job="vla-server", instance="a:9464", transport="grpc", rpc="Step", code="INVALID_ARGUMENT"}'
        values: '0+1x30'
      # b: 50 OK, 50 NOT_FOUND a minute -> 50 % client errors, no server errors
      - series: 'vla_requests_total{job="vla-server", instance="b:9464", transport="websocket", rpc="Infer", code="OK"}'
        values: '0+50x30'
      - series: 'vla_requests_total{job="vla-server", instance="b:9464", transport="websocket", rpc="Infer", code="NOT_FOUND"}'
        values: '0+50x30'
    alert_rule_test:
      - eval_time: 3m
        alertname: VlaServerErrors
        exp_alerts: []
      - eval_time: 15m
        alertname: VlaServerErrors
        exp_alerts:
          - exp_labels: {severity: critical, instance: "a:9464", code: INTERNAL}
            exp_annotations:
              summary: "INTERNAL on 4.717% of the RPCs of a:9464"
              description: "More than 1 % of the RPCs have answered INTERNAL for 5 minutes."
      - eval_time: 15m
        alertname: VlaClientErrorsHigh
        exp_alerts:
          - exp_labels: {severity: warning, instance: "b:9464", code: NOT_FOUND}
            exp_annotations:
              summary: "NOT_FOUND on 50% of the RPCs of b:9464"
              description: "More than 10 % of the RPCs have answered NOT_FOUND for 10 minutes."

  - name: KV cache near full
    interval: 1m
    input_series:
      - series: 'vla_kv_cache_bytes{job="vla-server", instance="a:9464", state="used"}'
        values: '95x20'
      - series: 'vla_kv_cache_bytes{job="vla-server", instance="a:9464", state="budget"}'
        values: '100x20'
      - series: 'vla_kv_cache_bytes{job="vla-server", instance="b:9464", state="used"}'
        values: '50x20'
      - series: 'vla_kv_cache_bytes{job="vla-server", instance="b:9464", state="budget"}'
        values: '100x20'
    alert_rule_test:
      - eval_time: 3m
        alertname: VlaKvCacheNearFull
        exp_alerts: []
      - eval_time: 10m
        alertname: VlaKvCacheNearFull
        exp_alerts:
          - exp_labels: {severity: warning, job: vla-server, instance: "a:9464"}
            exp_annotations:
              summary: "KV cache of a:9464 is 95% full"
              description: "New sessions are refused (RESOURCE_EXHAUSTED) once the budget is spent; raise --kv_cache_budget_bytes or add a replica."
