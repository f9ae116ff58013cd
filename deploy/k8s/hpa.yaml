# Scale replicas on CPU: every query is torch work on the pod's CPUs, so CPU utilisation tracks
# load. Utilisation is relative to the CPU request (== limit in deployment.yaml). Scale up fast,
# down slowly, so that a planner fleet's bursts do not flap the replica count.
# Needs metrics-server (or another resource-metrics API) in the cluster.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: nerfgrad
  labels:
    app.kubernetes.io/name: nerfgrad
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: nerfgrad
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 0
      policies:
        - type: Pods
          value: 2
          periodSeconds: 30
    scaleDown:
      stabilizationWindowSeconds: 300
      policies:
        - type: Percent
          value: 50
          periodSeconds: 60
