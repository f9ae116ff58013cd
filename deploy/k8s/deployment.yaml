# nerfgrad Deployment: stateless replicas of the image built by `make docker` (Dockerfile).
#
# Why these choices:
# - Scenes are read-only and baked into the image, so any replica answers any request; scaling out
#   is the replica count (hpa.yaml), and a rollout is a new image tag.
# - Probes: startup = HTTP GET /readyz (scenes loaded and warmed up; loading can take a while, so
#   it alone may be slow), readiness = the standard gRPC health service on :50051 (what gRPC
#   clients depend on; it goes NOT_SERVING while the server drains), liveness = HTTP GET /healthz.
# - requests == limits: torch's thread pool is sized to the CPU limit (NERFGRAD_THREADS from the
#   limit below), and Guaranteed QoS keeps latency steady; the HPA's utilisation is measured
#   against the same number.
# - Termination: preStop waits 5 s for endpoints to drop the pod, then SIGTERM makes the server
#   drain requests and streams; 30 s is the bound before SIGKILL.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: nerfgrad
  labels:
    app.kubernetes.io/name: nerfgrad
    app.kubernetes.io/component: geometry-service
spec:
  replicas: 2
  revisionHistoryLimit: 3
  selector:
    matchLabels:
      app.kubernetes.io/name: nerfgrad
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: nerfgrad
        app.kubernetes.io/component: geometry-service
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      terminationGracePeriodSeconds: 30
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: nerfgrad
      containers:
        - name: nerfgrad
          image: nerfgrad:latest  # set the registry and tag in kustomization.yaml (images:)
          imagePullPolicy: IfNotPresent
          ports:
            - name: http
              containerPort: 8000
              protocol: TCP
            - name: grpc
              containerPort: 50051
              protocol: TCP
          env:
            # The image's defaults: scenes in /opt/nerfgrad/scenes, 0.0.0.0, :8000 and :50051.
            # torch threads = the CPU limit (rounded up), so the pool never oversubscribes the pod.
            - name: NERFGRAD_THREADS
              valueFrom:
                resourceFieldRef:
                  containerName: nerfgrad
                  resource: limits.cpu
                  divisor: "1"
            # No busy-polling after answers (the CLI's default is 2000 us): the HPA scales on CPU
            # utilisation, and a spinning event loop would count as load (up to one core of the
            # two while callers keep coming back). Next to a single planner, where latency matters
            # more than the CPU signal, leave it unset (docker-compose.yml does).
            - name: NERFGRAD_SPIN_US
              value: "0"
            # Batching: unset keeps the CLI's defaults. Uncomment to tune per deployment.
            # - name: NERFGRAD_MAX_BATCH_POINTS
            #   value: "65536"
            # - name: NERFGRAD_MAX_WAIT_US
            #   value: "500"
            # - name: NERFGRAD_QUEUE_SIZE
            #   value: "1024"
          resources:
            requests:
              cpu: "2"
              memory: 1536Mi
            limits:
              cpu: "2"
              memory: 1536Mi
          startupProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 2
            timeoutSeconds: 2
            failureThreshold: 90  # up to 3 min to load and warm up the scenes
          readinessProbe:
            grpc:
              port: 50051  # grpc probes take a number, not a port name
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 2
            failureThreshold: 3
          lifecycle:
            preStop:
              exec:
                command: ["sleep", "5"]
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: tmp
          emptyDir:
            sizeLimit: 64Mi
