# Prometheus alerting rules for facestream (rule_files: in prometheus.yml, or the `spec`
# of a prometheus-operator PrometheusRule). Checked by `promtool check rules` in CI;
# tests/python/test_observability.py holds every metric named here to a live server's
# /metrics. `instance` is the scrape target: one replica.
groups:
  - name: facestream
    rules:
      - alert: FacestreamFrameLatencyHigh
        # The server's own time per frame (audio in to frame out); 50 ms is past what a
        # lip-synced face can lag. Set it to your bound.
        expr: |
          histogram_quantile(0.99, sum by (instance, le) (rate(facestream_frame_latency_seconds_bucket[5m]))) > 0.05
        for: 5m
        labels:
          severity: page
        annotations:
          summary: "facestream p99 frame latency {{ $value | humanizeDuration }} on {{ $labels.instance }}"
          description: "More sessions than its cores sustain, or a noisy neighbour: lower --ready-max-sessions or add replicas."
      - alert: FacestreamSessionsFailing
        # Sessions that ended by a failure or a timeout, as a share of all that ended.
        expr: |
          sum by (instance) (rate(facestream_sessions_total{outcome=~"failed|timeout"}[10m]))
            / sum by (instance) (rate(facestream_sessions_total[10m])) > 0.05
        for: 10m
        labels:
          severity: page
        annotations:
          summary: "{{ $value | humanizePercentage }} of facestream sessions fail on {{ $labels.instance }}"
      - alert: FacestreamPanics
        expr: increase(facestream_panics_total[10m]) > 0
        labels:
          severity: page
        annotations:
          summary: "facestream caught a panic ({{ $labels.where }}) on {{ $labels.instance }}: a bug, its sessions got INTERNAL"
      - alert: FacestreamNearHighWater
        # Open sessions against --ready-max-sessions: past it the replica leaves the
        # balancer's rotation; a fleet that lives there needs more replicas.
        expr: |
          max by (instance) (facestream_active_sessions)
            / on (instance) max by (instance) (facestream_session_limit{kind="ready"}) > 0.9
        for: 5m
        labels:
          severity: ticket
        annotations:
          summary: "facestream {{ $labels.instance }} holds {{ $value | humanizePercentage }} of its high-water mark"
      - alert: FacestreamRefusingSessions
        # Refused for capacity (server or tenant full, overloaded).
        expr: sum by (instance) (rate(facestream_errors_total{kind="resource_exhausted"}[5m])) > 0.1
        for: 5m
        labels:
          severity: ticket
        annotations:
          summary: "facestream {{ $labels.instance }} refuses sessions for capacity"
      - alert: FacestreamResumesFailing
        # Resumes refused (token not known here, snapshot rejected) as a share of resumes:
        # a balancer that does not send a token back to its replica, or replicas with
        # different --resume-key or models.
        expr: |
          sum (rate(facestream_resumes_total{outcome="refused"}[15m]))
            / sum (rate(facestream_resumes_total[15m])) > 0.2
        for: 15m
        labels:
          severity: ticket
        annotations:
          summary: "{{ $value | humanizePercentage }} of facestream resumes are refused"
