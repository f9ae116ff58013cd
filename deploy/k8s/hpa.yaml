# Scale replicas on CPU utilisation, averaged over the pods: every query is torch work on the
# pod's CPUs, so CPU tracks load. That holds because deployment.yaml turns the server's
# busy-polling after answers off (NERFGRAD_SPIN_US=0): a spinning event loop burns CPU while idle
# and would read as load. Utilisation is relative to the CPU request (== limit in
# deployment.yaml). Scale up fast, down slowly, so that a planner fleet's bursts do not flap the
# replica count. Needs metrics-server (or another resource-metrics API) in the cluster.
#
# Why not queue depth: the server exports it (the gauge nerfgrad_queue_requests, requests admitted
# and not yet computed, per scene), and it is the more direct signal, but an HPA reads it only
# through the custom-metrics API, i.e. a Prometheus adapter that the cluster may not have. Where
# it does, add the commented metric under metrics: (the HPA follows whichever metric asks for
# more replicas), with an adapter rule that sums the gauge over scenes per pod.
# With the scenes sidecar of deployment.yaml, the pod's CPU includes the sidecar's: use
# type: ContainerResource (container: nerfgrad) in place of type: Resource to scale on the server's.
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
    # - type: Pods
    #   pods:
    #     metric:
    #       name: nerfgrad_queue_requests
    #     target:
    #       type: AverageValue
    #       averageValue: "8"  # requests waiting per pod: tune to your batch size and latency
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
