# dbstereo-service on one NVIDIA GPU per pod: the GPU image (Dockerfile header: BASE_IMAGE a CUDA
# runtime, ORT_PACKAGE=onnxruntime-gpu). The timeline and probes are those of deployment.yaml;
# the startup probe allows longer, since TensorRT builds its engines on first load (cached in /tmp).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: dbstereo-gpu
  labels: {app.kubernetes.io/name: dbstereo, app.kubernetes.io/component: inference-gpu}
spec:
  replicas: 1
  revisionHistoryLimit: 3
  selector:
    matchLabels: {app.kubernetes.io/name: dbstereo, app.kubernetes.io/component: inference-gpu}
  strategy:
    type: RollingUpdate
    rollingUpdate: {maxUnavailable: 0, maxSurge: 1}
  template:
    metadata:
      labels: {app.kubernetes.io/name: dbstereo, app.kubernetes.io/component: inference-gpu}
    spec:
      terminationGracePeriodSeconds: 45
      automountServiceAccountToken: false
      tolerations:
        - {key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile: {type: RuntimeDefault}
      containers:
        - name: dbstereo
          image: dbstereo-service:gpu
          imagePullPolicy: IfNotPresent
          ports:
            - {name: http, containerPort: 8000, protocol: TCP}
          env:
            - {name: DBSTEREO_PROVIDERS, value: '["TensorrtExecutionProvider","CUDAExecutionProvider","CPUExecutionProvider"]'}
            - {name: DBSTEREO_TENSORRT_CACHE_DIR, value: /tmp/dbstereo-trt-cache}
            - {name: DBSTEREO_ENGINE_SLOTS, value: "2"}   # overlap host work with the GPU
            - {name: DBSTEREO_DRAIN_DELAY_S, value: "2"}
            - {name: DBSTEREO_GRACEFUL_TIMEOUT_S, value: "30"}
            - {name: DBSTEREO_KEEP_ALIVE_S, value: "75"}
          resources:
            requests: {cpu: "2", memory: 4Gi, nvidia.com/gpu: 1}
            limits: {cpu: "4", memory: 8Gi, nvidia.com/gpu: 1}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: tmp, mountPath: /tmp}
          startupProbe:
            httpGet: {path: /healthz, port: http}
            periodSeconds: 5
            failureThreshold: 120    # up to 10 minutes for TensorRT engine builds
          livenessProbe:
            httpGet: {path: /healthz, port: http}
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          readinessProbe:
            httpGet: {path: /readyz, port: http}
            periodSeconds: 2
            timeoutSeconds: 2
            failureThreshold: 1
          lifecycle:
            preStop:
              exec: {command: ["sleep", "5"]}
      volumes:
        - name: tmp
          emptyDir: {sizeLimit: 4Gi}
