# Keep at least one replica through voluntary disruptions (node drains, cluster upgrades).
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: nerfgrad
  labels:
    app.kubernetes.io/name: nerfgrad
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: nerfgrad
