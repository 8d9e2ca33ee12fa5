# TLS on the gRPC and HTTP ports from the Secret `facestream-tls` (type kubernetes.io/tls):
#   kubectl create secret tls facestream-tls --cert=server.pem --key=server-key.pem
# /metrics moves to its own plain port, 9090, for the scraper. Kubernetes' gRPC probe
# cannot speak TLS, so liveness becomes an HTTPS /healthz. Certificates are reread on
# SIGHUP; Kubernetes updates the mounted files when the Secret changes, but does not
# signal the process.
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component
patches:
  - target:
      kind: Deployment
      name: facestream
    patch: |-
      - op: add
        path: /spec/template/spec/volumes/-
        value:
          name: tls
          secret:
            secretName: facestream-tls
      - op: add
        path: /spec/template/spec/containers/0/volumeMounts/-
        value:
          name: tls
          mountPath: /etc/facestream/tls
          readOnly: true
      - op: add
        path: /spec/template/spec/containers/0/env/-
        value:
          name: FACESTREAM_TLS_CERT
          value: /etc/facestream/tls/tls.crt
      - op: add
        path: /spec/template/spec/containers/0/env/-
        value:
          name: FACESTREAM_TLS_KEY
          value: /etc/facestream/tls/tls.key
      - op: add
        path: /spec/template/spec/containers/0/env/-
        value:
          name: FACESTREAM_METRICS_ADDR
          value: 0.0.0.0:9090
      - op: add
        path: /spec/template/spec/containers/0/ports/-
        value:
          name: metrics
          containerPort: 9090
      - op: replace
        path: /spec/template/metadata/annotations/prometheus.io~1port
        value: "9090"
      - op: add
        path: /spec/template/spec/containers/0/readinessProbe/httpGet/scheme
        value: HTTPS
      - op: add
        path: /spec/template/spec/containers/0/startupProbe/httpGet/scheme
        value: HTTPS
      - op: replace
        path: /spec/template/spec/containers/0/livenessProbe
        value:
          httpGet:
            path: /healthz
            port: http
            scheme: HTTPS
          periodSeconds: 10
