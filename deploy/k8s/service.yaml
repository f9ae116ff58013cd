# Two Services over the same pods.
#
# nerfgrad-grpc is headless (clusterIP: None): DNS returns every ready pod's IP, so a gRPC client
# that dials  dns:///nerfgrad-grpc.<namespace>.svc.cluster.local:50051  with the round_robin
# load-balancing policy spreads its calls (and Plan streams) over all replicas. Through a
# ClusterIP Service, one long-lived HTTP/2 connection would pin every call to one pod.
#
# nerfgrad is a plain ClusterIP Service for REST clients, where kube-proxy balances connections.
apiVersion: v1
kind: Service
metadata:
  name: nerfgrad-grpc
  labels:
    app.kubernetes.io/name: nerfgrad
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: nerfgrad
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: kubernetes.io/h2c
---
apiVersion: v1
kind: Service
metadata:
  name: nerfgrad
  labels:
    app.kubernetes.io/name: nerfgrad
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: nerfgrad
  ports:
    - name: http
      port: 8000
      targetPort: http
      protocol: TCP
      appProtocol: http
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: kubernetes.io/h2c
