apiVersion: apps/v1
kind: Deployment
metadata:
  name: mvs2d
  labels:
    app.kubernetes.io/name: mvs2d
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: mvs2d
  template:
    metadata:
      labels:
        app.kubernetes.io/name: mvs2d
    spec:
      # longer than MVS2D_DRAIN_SECONDS, so requests in flight finish after SIGTERM
      terminationGracePeriodSeconds: 45
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      containers:
        - name: mvs2d
          image: mvs2d:0.1.0
          ports:
            - name: http
              containerPort: 8000
          env:
            - name: MVS2D_THREADS
              value: "2"          # = the CPU limit: one onnxruntime thread per core
            - name: MVS2D_QUEUE_SIZE
              value: "4"
            - name: MVS2D_MAX_BATCH
              value: "1"
            - name: MVS2D_DRAIN_SECONDS
              value: "30"
            - name: MVS2D_LOG_FORMAT
              value: json
            # auto: OpenVINO bf16 where the CPU has it and the model's recorded validation allows
            # it, else fp32; pin both (e.g. openvino / bf16) to make a node without it fail fast
            - name: MVS2D_PROVIDER
              value: auto
            - name: MVS2D_PRECISION
              value: auto
            - name: MVS2D_CACHE_DIR   # compiled model, kept across container restarts in the pod
              value: /var/cache/mvs2d
          resources:
            # measured: 454 MiB idle, 784 MiB after 8 concurrent 480x640 clients (docs/service.md)
            requests:
              cpu: "2"
              memory: 1Gi
            limits:
              cpu: "2"
              memory: 2Gi
          startupProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 2
            failureThreshold: 90
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
            - name: compile-cache
              mountPath: /var/cache/mvs2d
      volumes:
        - name: tmp
          emptyDir: {}
        - name: compile-cache
          emptyDir: {}
