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
      # After SIGTERM the server reports not ready but keeps its listeners open for
      # FACESTREAM_DRAIN_GRACE_SECS, refusing new sessions, so the endpoints drop the pod
      # before connections are refused: no preStop hook is needed. Live sessions go on
      # until FACESTREAM_SHUTDOWN_TIMEOUT_SECS after SIGTERM, then get their snapshot
      # (with FACESTREAM_RESUME_KEY) and `ended`, which takes at most 5 s more. The grace
      # period covers both: 20 + 5 < 30.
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
            # The pod's name in front of its resume tokens, for a balancer that routes a
            # resume back to its pod (deploy/nginx/facestream.conf).
            - name: FACESTREAM_REPLICA_ID
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
            - name: FACESTREAM_MAX_SESSIONS
              value: "150"
            # Readiness goes false at this many sessions, so the Service's endpoints stop
            # sending this pod new ones while the sessions it has go on; set it to what
            # `facestream-client capacity` holds on your nodes (README), below the cap.
            - name: FACESTREAM_READY_MAX_SESSIONS
              value: "120"
            - name: FACESTREAM_SHUTDOWN_TIMEOUT_SECS
              value: "20"
            - name: FACESTREAM_DRAIN_GRACE_SECS
              value: "5"
            # Shared by the replicas so a drained session resumes on any of them:
            # kubectl create secret generic facestream-resume-key \
            #   --from-literal=key="$(head -c 32 /dev/urandom | base64)"
            # Without the Secret, drained sessions are flushed instead.
            - name: FACESTREAM_RESUME_KEY
              valueFrom:
                secretKeyRef:
                  name: facestream-resume-key
                  key: key
                  optional: true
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
