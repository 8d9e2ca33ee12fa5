# The HPA on open sessions per pod instead of CPU: a session costs the same CPU whether it
# talks or not, and the high-water mark (FACESTREAM_READY_MAX_SESSIONS) is counted in
# sessions, so the autoscaler adds pods before the ready ones fill up. The metric comes
# from the Prometheus adapter with the rule in deploy/prometheus-adapter/values.yaml.
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component
patches:
  - target:
      kind: HorizontalPodAutoscaler
      name: facestream
    patch: |-
      - op: replace
        path: /spec/metrics
        value:
          # Three quarters of the high-water mark: room for the sessions that arrive
          # while a new pod starts.
          - type: Pods
            pods:
              metric:
                name: facestream_active_sessions
              target:
                type: AverageValue
                averageValue: "90"
      - op: add
        path: /spec/behavior
        value:
          # Sessions end on their own: wait before taking pods away, and then one at a
          # time (a removed pod drains its sessions to the others).
          scaleDown:
            stabilizationWindowSeconds: 300
            policies:
              - type: Pods
                value: 1
                periodSeconds: 60
