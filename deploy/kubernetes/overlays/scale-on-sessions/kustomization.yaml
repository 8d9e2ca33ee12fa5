# The base, scaled on sessions per pod: kubectl apply -k deploy/kubernetes/overlays/scale-on-sessions
# (with the Prometheus adapter installed: deploy/prometheus-adapter/values.yaml).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
components:
  - ../../components/scale-on-sessions
