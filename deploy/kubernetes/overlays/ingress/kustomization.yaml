# The base behind ingress-nginx: kubectl apply -k deploy/kubernetes/overlays/ingress
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
components:
  - ../../components/ingress-nginx
