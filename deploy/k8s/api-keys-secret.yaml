# API keys for dbstereo-service (service/access.py), off until this Secret exists and the
# deployment's DBSTEREO_API_KEYS_FILE line is uncommented. The file holds each key's sha256, never
# the key: make a key and its record with
#   python -m service.access robot-fleet      # prints the key (to stderr) and the record
# and put the records here. Edits are picked up by the pods within a second of the kubelet
# updating the mounted file (or on SIGHUP), without a restart.
apiVersion: v1
kind: Secret
metadata:
  name: dbstereo-api-keys
  labels: {app: dbstereo}
type: Opaque
stringData:
  keys.json: |
    {"keys": [
      {"name": "robot-fleet", "sha256": "0000000000000000000000000000000000000000000000000000000000000000",
       "max_in_flight": 8, "rate_per_s": 20, "burst": 40, "metrics": false},
      {"name": "prometheus", "sha256": "1111111111111111111111111111111111111111111111111111111111111111",
       "max_in_flight": 2, "rate_per_s": 1, "burst": 5, "metrics": true}
    ]}
