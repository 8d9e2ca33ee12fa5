apiVersion: apps/v1
kind: Deployment
metadata:
  name: facestream
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: facestream
  template:
    metadata:
      labels:
        app.kubernetes.io/name: facestream
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8080"
        prometheus.io/path: /metrics
    spec:
      # Sessions flush and end within FACESTREAM_SHUTDOWN_TIMEOUT_SECS after SIGTERM.
      terminationGracePeriodSeconds: 30
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        seccompProfile:
          type: RuntimeDefault
      volumes: []
      containers:
        - name: facestream
          image: facestream:0.1.0
          imagePullPolicy: IfNotPresent
          ports:
            - name: grpc
              containerPort: 50051
            - name: http
              containerPort: 8080
          env:
            - name: FACESTREAM_MAX_SESSIONS
              value: "150"
            - name: FACESTREAM_SHUTDOWN_TIMEOUT_SECS
              value: "20"
            - name: FACESTREAM_LOG_FORMAT
              value: json
          # Empty here; the api-keys and tls components (overlays/secure) mount their
          # Secrets.
          volumeMounts: []
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
          livenessProbe:
            grpc:
              port: 50051
            periodSeconds: 10
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            failureThreshold: 30
            periodSeconds: 1
          resources:
            requests:
              cpu: "2"
              memory: 512Mi
            limits:
              cpu: "2"
              memory: 1Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
