# Alert rules over lidar-reloc's /metrics (names checked against a running service by
# tests/api/test_monitoring_kit.py). Budgets: global relocalization p95 2.5 s (issue 15's target under load).
groups:
  - name: lidar-reloc
    rules:
      - alert: LidarRelocDown
        expr: up{job="lidar-reloc"} == 0
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "lidar-reloc does not answer /metrics"
      - alert: LidarRelocNotReady
        expr: lidar_reloc_ready{check="all"} == 0
        for: 2m
        labels:
          severity: critical
        annotations:
          summary: "lidar-reloc is not ready (database unreachable or behind the newest schema, or no feature backend)"
      - alert: LidarReloc5xxRate
        expr: >-
          sum(rate(lidar_reloc_http_requests_total{status=~"5..", status!="503"}[5m]))
          / clamp_min(sum(rate(lidar_reloc_http_requests_total[5m])), 1e-9) > 0.01
        for: 5m
        labels:
          severity: critical
        annotations:
          summary: "more than 1 % of lidar-reloc requests answer a server error (503 overload excluded)"
      - alert: LidarRelocOverloaded
        expr: >-
          sum(rate(lidar_reloc_relocalizations_rejected_total[5m]))
          / clamp_min(sum(rate(lidar_reloc_relocalizations_total[5m])) + sum(rate(lidar_reloc_relocalizations_rejected_total[5m])), 1e-9) > 0.1
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "more than 10 % of relocalizations are refused with 503 (add replicas or cores)"
      - alert: LidarRelocLatencyOverBudget
        expr: >-
          histogram_quantile(0.95, sum by (le) (rate(lidar_reloc_relocalization_seconds_bucket{mode="global"}[10m]))) > 2.5
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "global relocalization p95 is over 2.5 s"
      - alert: LidarRelocJobFailed
        expr: delta(lidar_reloc_ingest_jobs{state="failed"}[15m]) > 0
        labels:
          severity: warning
        annotations:
          summary: "an ingest or adaptation job failed (GET /v1/jobs/{id} says why)"
