# The Ingresses of ingress-nginx for the gRPC and the HTTP/WebSocket ports.
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component
resources:
  - ingress.yaml
