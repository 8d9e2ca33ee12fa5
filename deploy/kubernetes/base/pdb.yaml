apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: facestream
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: facestream
