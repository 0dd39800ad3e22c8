# The mvs2d image as a KServe custom predictor on the Open Inference Protocol (v2).
# kubectl apply -f deploy/kserve/inferenceservice.yaml   (KServe >= 0.11 installed; see docs/deployment.md)
apiVersion: serving.kserve.io/v1beta1
kind: InferenceService
metadata:
  name: mvs2d
  annotations:
    serving.kserve.io/enable-prometheus-scraping: "true"
    prometheus.kserve.io/port: "8080"
    prometheus.kserve.io/path: /metrics
spec:
  predictor:
    minReplicas: 1
    maxReplicas: 4
    scaleMetric: concurrency
    scaleTarget: 2          # requests in flight per replica (MVS2D_QUEUE_SIZE holds 4)
    containerConcurrency: 4
    timeout: 120
    containers:
      - name: kserve-container
        image: mvs2d:0.1.0
        ports:
          - containerPort: 8080   # where KServe sends the traffic
            protocol: TCP
        env:
          - name: MVS2D_PORT
            value: "8080"
          - name: MVS2D_THREADS
            value: "2"            # = the CPU limit: one onnxruntime thread per core
          - name: MVS2D_QUEUE_SIZE
            value: "4"
          - name: MVS2D_MAX_BATCH
            value: "1"
          - name: MVS2D_DRAIN_SECONDS
            value: "30"
          - name: MVS2D_LOG_FORMAT
            value: json
          - name: MVS2D_PROVIDER
            value: auto
          - name: MVS2D_PRECISION
            value: auto
          - name: MVS2D_CACHE_DIR
            value: /var/cache/mvs2d
        resources:
          requests:
            cpu: "2"
            memory: 1Gi
          limits:
            cpu: "2"
            memory: 2Gi
        startupProbe:
          httpGet:
            path: /v2/health/ready
            port: 8080
          periodSeconds: 2
          failureThreshold: 90
        readinessProbe:
          httpGet:
            path: /v2/health/ready
            port: 8080
          periodSeconds: 5
          failureThreshold: 2
        livenessProbe:
          httpGet:
            path: /v2/health/live
            port: 8080
          periodSeconds: 10
          timeoutSeconds: 5
          failureThreshold: 3
        securityContext:
          runAsNonRoot: true
          runAsUser: 10001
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
