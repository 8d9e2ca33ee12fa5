# facestream behind ingress-nginx (an L7 balancer, as deploy/nginx/facestream.conf is
# for plain nginx): each gRPC stream and each WebSocket session goes to a pod on its own.
# gRPC needs TLS at the ingress (HTTP/2 is negotiated by ALPN): the Secret
# `facestream-ingress-tls` holds the certificate of the hosts below.
apiVersion: networking.k8s.io/v1
kind: Ingress
metadata:
  name: facestream-grpc
  annotations:
    nginx.ingress.kubernetes.io/backend-protocol: "GRPC"
    # A session is one long stream: longer than --max-session-secs.
    nginx.ingress.kubernetes.io/proxy-read-timeout: "3600"
    nginx.ingress.kubernetes.io/proxy-send-timeout: "3600"
    nginx.ingress.kubernetes.io/proxy-body-size: "0"
    nginx.ingress.kubernetes.io/load-balance: "ewma"
spec:
  ingressClassName: nginx
  tls:
    - hosts: [grpc.facestream.example.com]
      secretName: facestream-ingress-tls
  rules:
    - host: grpc.facestream.example.com
      http:
        paths:
          - path: /
            pathType: Prefix
            backend:
              service:
                name: facestream
                port:
                  name: grpc
---
apiVersion: networking.k8s.io/v1
kind: Ingress
metadata:
  name: facestream-http
  annotations:
    # ingress-nginx passes WebSocket upgrades by itself; these keep a session's socket
    # open and its frames unbuffered.
    nginx.ingress.kubernetes.io/proxy-read-timeout: "3600"
    nginx.ingress.kubernetes.io/proxy-send-timeout: "3600"
    nginx.ingress.kubernetes.io/proxy-buffering: "off"
spec:
  ingressClassName: nginx
  tls:
    - hosts: [facestream.example.com]
      secretName: facestream-ingress-tls
  rules:
    - host: facestream.example.com
      http:
        paths:
          - path: /
            pathType: Prefix
            backend:
              service:
                name: facestream
                port:
                  name: http
