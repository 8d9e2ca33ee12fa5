# Values for the prometheus-community/prometheus-adapter Helm chart: the custom metric
# facestream_active_sessions per pod, which the HPA of
# deploy/kubernetes/overlays/scale-on-sessions scales on.
#   helm install prometheus-adapter prometheus-community/prometheus-adapter \
#     -n monitoring -f deploy/prometheus-adapter/values.yaml
# Prometheus must scrape the pods (the Deployment's prometheus.io annotations) and give
# each series its namespace and pod labels, as the usual kubernetes_sd relabelling does.
prometheus:
  url: http://prometheus-server.monitoring.svc
  port: 80
rules:
  default: false
  custom:
    - seriesQuery: 'facestream_active_sessions{namespace!="",pod!=""}'
      resources:
        overrides:
          namespace:
            resource: namespace
          pod:
            resource: pod
      name:
        matches: "^facestream_active_sessions$"
        as: "facestream_active_sessions"
      # The gauge per transport, summed per pod.
      metricsQuery: 'sum(<<.Series>>{<<.LabelMatchers>>}) by (<<.GroupBy>>)'
