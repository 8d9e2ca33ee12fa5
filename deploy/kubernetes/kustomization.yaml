# The plain deployment (no API keys, no TLS in the server): `kubectl apply -k
# deploy/kubernetes`. overlays/secure adds both from Secrets.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - base
