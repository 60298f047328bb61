# Scale on CPU: a pod is saturated when its two inference threads are busy, well before memory.
# 70 % leaves headroom for the queue to drain while new pods warm up (startup probe: <= 2 min).
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: dbstereo
spec:
  scaleTargetRef: {apiVersion: apps/v1, kind: Deployment, name: dbstereo}
  minReplicas: 2
  maxReplicas: 8
  metrics:
    - type: Resource
      resource:
        name: cpu
        target: {type: Utilization, averageUtilization: 70}
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 300   # inference load is bursty; do not flap
      policies:
        - {type: Pods, value: 1, periodSeconds: 60}
