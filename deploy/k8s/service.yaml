# One ClusterIP service for the CPU pods (put an Ingress or LB in front with the timeouts of
# deploy/nginx.conf: body 64m, read timeout 35 s, idle timeout to pods below 75 s).
apiVersion: v1
kind: Service
metadata:
  name: dbstereo
  labels: {app.kubernetes.io/name: dbstereo}
spec:
  type: ClusterIP
  selector: {app.kubernetes.io/name: dbstereo, app.kubernetes.io/component: inference}
  ports:
    - {name: http, port: 80, targetPort: http, protocol: TCP}
