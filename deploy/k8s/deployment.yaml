# nerfgrad Deployment: stateless replicas of the image built by `make docker` (Dockerfile).
#
# Why these choices:
# - Scenes are read-only and the same in every replica, so any replica answers any request; scaling
#   out is the replica count (hpa.yaml), and a rollout is a new image tag.
# - Scenes volume: the server's scenes directory (the image's NERFGRAD_SCENES, /opt/nerfgrad/scenes)
#   is an emptyDir, mounted read-only, that the init container `scenes` fills before the server
#   starts: by default with the scenes baked into the image. The commented alternatives under
#   initContainers fetch them from an object store instead, once per pod start, or keep them in
#   sync with a sidecar; the server reloads scenes that change in its scenes directory without a
#   restart (its scenes poll, --scenes-poll-s), so new scenes then need no new image.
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
      # Fill the scenes volume before the server starts. The same security settings as the server:
      # non-root (the pod's), no privilege escalation, read-only root, no capabilities. Every
      # container of the pod has requests == limits, init containers too, or the pod loses its
      # Guaranteed QoS.
      initContainers:
        # Default: the scenes baked into the image (the same image: kustomization.yaml's images:
        # retags it too), so the manifests serve what the image ships. cp -R, not -a: the volume's
        # root belongs to root, and preserving its times fails (exit 1) for a non-root user.
        - name: scenes
          image: nerfgrad:latest
          imagePullPolicy: IfNotPresent
          command: ["cp", "-R", "/opt/nerfgrad/scenes/.", "/scenes/"]
          resources:
            requests:
              cpu: 500m
              memory: 128Mi
            limits:
              cpu: 500m
              memory: 128Mi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: scenes
              mountPath: /scenes
        # Alternative 1, scenes from an object store, copied once at pod start: replace the
        # container above with this one. BUCKET is yours; the Secret nerfgrad-scenes-store holds
        # AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY and AWS_REGION (and AWS_ENDPOINT_URL for an
        # S3-compatible store). A new scene reaches the pods with their next restart.
        # - name: scenes-s3
        #   image: amazon/aws-cli:2.17.0  # pin the release you vetted
        #   command: ["aws", "s3", "sync", "--no-progress", "s3://BUCKET/scenes", "/scenes"]
        #   env:
        #     - name: HOME  # the CLI's config and cache dir, on the writable /tmp
        #       value: /tmp
        #   envFrom:
        #     - secretRef:
        #         name: nerfgrad-scenes-store
        #   resources:
        #     requests:
        #       cpu: 500m
        #       memory: 256Mi
        #     limits:
        #       cpu: 500m
        #       memory: 256Mi
        #   securityContext:
        #     allowPrivilegeEscalation: false
        #     readOnlyRootFilesystem: true
        #     capabilities:
        #       drop: ["ALL"]
        #   volumeMounts:
        #     - name: scenes
        #       mountPath: /scenes
        #     - name: tmp
        #       mountPath: /tmp
        # Alternative 2, scenes kept in sync with an object store: replace the default container
        # with this sidecar (an init container with restartPolicy: Always; Kubernetes >= 1.29). It
        # syncs once before the server starts (its startup probe waits for that), then every 60 s;
        # the server reloads scenes that change in its scenes directory without a restart (its
        # scenes poll, --scenes-poll-s), so every replica follows the bucket. rclone reads the same
        # Secret as alternative 1 (env_auth: the AWS_* variables), writes each file under a
        # temporary name before renaming it, and leaves directory times alone (the volume's root
        # belongs to root). With the sidecar, scale on the server container's CPU alone (hpa.yaml).
        # - name: scenes-sync
        #   image: rclone/rclone:1.68  # pin the release you vetted
        #   restartPolicy: Always
        #   command: ["/bin/sh", "-c"]
        #   args:
        #     - >-
        #       pull() { rclone sync --no-update-dir-modtime store:BUCKET/scenes /scenes; };
        #       until pull; do sleep 5; done; touch /tmp/scenes-synced;
        #       while sleep 60; do pull; done
        #   env:
        #     - name: HOME
        #       value: /tmp
        #     - name: RCLONE_CONFIG_STORE_TYPE
        #       value: s3
        #     - name: RCLONE_CONFIG_STORE_PROVIDER
        #       value: AWS
        #     - name: RCLONE_CONFIG_STORE_ENV_AUTH
        #       value: "true"
        #     - name: RCLONE_CONFIG_STORE_REGION
        #       valueFrom:
        #         secretKeyRef:
        #           name: nerfgrad-scenes-store
        #           key: AWS_REGION
        #   envFrom:
        #     - secretRef:
        #         name: nerfgrad-scenes-store
        #   startupProbe:
        #     exec:
        #       command: ["test", "-f", "/tmp/scenes-synced"]
        #     periodSeconds: 2
        #     failureThreshold: 150  # up to 5 min for the first sync
        #   resources:
        #     requests:
        #       cpu: 100m
        #       memory: 128Mi
        #     limits:
        #       cpu: 100m
        #       memory: 128Mi
        #   securityContext:
        #     allowPrivilegeEscalation: false
        #     readOnlyRootFilesystem: true
        #     capabilities:
        #       drop: ["ALL"]
        #   volumeMounts:
        #     - name: scenes
        #       mountPath: /scenes
        #     - name: tmp
        #       mountPath: /tmp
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
            # over the image's own copy, at the directory the server reads (NERFGRAD_SCENES)
            - name: scenes
              mountPath: /opt/nerfgrad/scenes
              readOnly: true
      volumes:
        - name: tmp
          emptyDir:
            sizeLimit: 64Mi
        # filled by the init container `scenes`; on the node's disk, gone with the pod
        - name: scenes
          emptyDir:
            sizeLimit: 2Gi  # room for the scenes you serve
