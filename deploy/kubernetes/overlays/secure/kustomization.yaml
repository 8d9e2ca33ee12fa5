# The base with API keys and TLS, each from its Secret: `kubectl apply -k
# deploy/kubernetes/overlays/secure` once both Secrets exist (see the components). Take
# one component out to use the other alone.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
components:
  - ../../components/api-keys
  - ../../components/tls
