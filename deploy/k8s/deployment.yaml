# dbstereo-service on CPU. Sizing: one pod = one uvicorn worker with 2 onnxruntime threads, read
# from the CPU limit (service/cpu.py), so requests = limits = 2 CPUs (Guaranteed QoS, steady latency).
# Shutdown timeline, all of it inside terminationGracePeriodSeconds (45 s):
#   preStop sleep 5 s          endpoints controller and kube-proxy/ingress stop sending new requests
#   SIGTERM, drain 2 s         DBSTEREO_DRAIN_DELAY_S: /readyz answers 503, requests still served
#   graceful <= 30 s           DBSTEREO_GRACEFUL_TIMEOUT_S: in-flight requests finish, then exit 0
#   5 + 2 + 30 = 37 s < 45 s   SIGKILL only if draining hangs
apiVersion: apps/v1
kind: Deployment
metadata:
  name: dbstereo
  labels: {app.kubernetes.io/name: dbstereo, app.kubernetes.io/component: inference}
spec:
  replicas: 2
  revisionHistoryLimit: 3
  selector:
    matchLabels: {app.kubernetes.io/name: dbstereo, app.kubernetes.io/component: inference}
  strategy:
    type: RollingUpdate
    rollingUpdate: {maxUnavailable: 0, maxSurge: 1}   # never below the replica count during a rollout
  template:
    metadata:
      labels: {app.kubernetes.io/name: dbstereo, app.kubernetes.io/component: inference}
    spec:
      terminationGracePeriodSeconds: 45
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001          # the image's user
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile: {type: RuntimeDefault}
      containers:
        - name: dbstereo
          image: dbstereo-service:latest
          imagePullPolicy: IfNotPresent
          ports:
            - {name: http, containerPort: 8000, protocol: TCP}
          env:
            - {name: DBSTEREO_HOST, value: "0.0.0.0"}
            - {name: DBSTEREO_PORT, value: "8000"}
            - {name: DBSTEREO_DRAIN_DELAY_S, value: "2"}
            - {name: DBSTEREO_GRACEFUL_TIMEOUT_S, value: "30"}
            - {name: DBSTEREO_REQUEST_TIMEOUT_MS, value: "30000"}
            # Above the ingress/LB idle timeout to the pods (60 s in deploy/nginx.conf).
            - {name: DBSTEREO_KEEP_ALIVE_S, value: "75"}
            # Camera rigs (NAME.json / NAME.yaml) from the ConfigMap below: every replica reads
            # the same files at startup, and requests write nothing, so replicas agree.
            - {name: DBSTEREO_RIGS_DIR, value: /etc/dbstereo/rigs}
            # API keys (docs/deployment.md, Security): apply api-keys-secret.yaml, then uncomment.
            # - {name: DBSTEREO_API_KEYS_FILE, value: /etc/dbstereo/keys/keys.json}
          # python -m bench.memory: peak RSS 3365 MiB with one 1280x960 pair (the largest inference
          # size, max_work_pixels) in each shipped model at once; 465 MiB once the arenas shrink.
          resources:
            requests: {cpu: "2", memory: 2Gi}
            limits: {cpu: "2", memory: 4Gi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: tmp, mountPath: /tmp}   # the only path the service writes (TensorRT cache on GPU)
            - {name: rigs, mountPath: /etc/dbstereo/rigs, readOnly: true}
            - {name: api-keys, mountPath: /etc/dbstereo/keys, readOnly: true}
          # Warm-up (models loaded and run once per warm-up shape, the native stage compiled into
          # /tmp: about 40 s on 2 cores) happens before the port opens; give it up to 5 minutes
          # before liveness may restart the pod.
          startupProbe:
            httpGet: {path: /healthz, port: http}
            periodSeconds: 2
            failureThreshold: 150
          livenessProbe:
            httpGet: {path: /healthz, port: http}
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          readinessProbe:
            httpGet: {path: /readyz, port: http}
            periodSeconds: 2
            timeoutSeconds: 2
            failureThreshold: 1    # out of the endpoints within ~2 s of a drain starting
            successThreshold: 1
          lifecycle:
            preStop:
              exec: {command: ["sleep", "5"]}
      volumes:
        - name: tmp
          emptyDir: {sizeLimit: 1Gi}
        # kubectl create configmap dbstereo-rigs --from-file=front.json --from-file=rear.yaml
        # (optional: without it the service starts with no rigs).
        - name: rigs
          configMap: {name: dbstereo-rigs, optional: true}
        # The keys' hashes (api-keys-secret.yaml); optional: without it, and without
        # DBSTEREO_API_KEYS_FILE, every route is open.
        - name: api-keys
          secret: {secretName: dbstereo-api-keys, optional: true, defaultMode: 0440}
