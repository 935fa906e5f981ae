# One pod per GPU; each pod keeps its sessions in memory and snapshots them to its own volume.
# Sessions are pinned to pods by the x-session-id header (see deploy/envoy.yaml and docs/service.md).
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: embodiedsplat
spec:
  serviceName: embodiedsplat          # the headless Service: pods are embodiedsplat-0.embodiedsplat, ...
  replicas: 2
  podManagementPolicy: Parallel
  selector: { matchLabels: { app: embodiedsplat } }
  template:
    metadata: { labels: { app: embodiedsplat } }
    spec:
      terminationGracePeriodSeconds: 120   # > preStop (5 s) + drain_timeout_s (60 s) + snapshots
      securityContext: { runAsNonRoot: true, runAsUser: 10001, fsGroup: 10001 }
      containers:
        - name: server
          image: embodiedsplat-server:0.1.0-cuda   # the Dockerfile built with a CUDA TORCH_INDEX (see its header)
          # all interfaces of the pod (the server's default is loopback, which probes and the gateway cannot reach)
          args: ["--device", "cuda", "--perception", "conse", "--data-dir", "/data",
                 "--grpc-host", "0.0.0.0", "--http-host", "0.0.0.0"]
          env:
            - { name: EMBODIEDSPLAT_DRAIN_TIMEOUT_S, value: "60" }
            - name: EMBODIEDSPLAT_API_KEYS
              valueFrom: { secretKeyRef: { name: embodiedsplat-keys, key: api_keys, optional: true } }
          ports:
            - { name: grpc, containerPort: 50051 }
            - { name: http, containerPort: 8080 }
          resources:
            limits: { nvidia.com/gpu: 1, memory: 32Gi }
            requests: { cpu: "4", memory: 16Gi }
          startupProbe: { grpc: { port: 50051 }, periodSeconds: 5, failureThreshold: 60 }
          readinessProbe: { httpGet: { path: /readyz, port: http }, periodSeconds: 5 }
          livenessProbe: { grpc: { port: 50051, service: embodiedsplat.v1.Ingest }, periodSeconds: 15 }
          lifecycle:
            preStop: { exec: { command: ["sleep", "5"] } }   # let the gateway stop routing first
          volumeMounts: [{ name: snapshots, mountPath: /data }]
  volumeClaimTemplates:
    - metadata: { name: snapshots }
      spec:
        accessModes: ["ReadWriteOnce"]
        resources: { requests: { storage: 50Gi } }
