# Headless: DNS returns every pod, so the gateway can hash sessions onto pods.
apiVersion: v1
kind: Service
metadata:
  name: embodiedsplat
spec:
  clusterIP: None
  selector: { app: embodiedsplat }
  ports:
    - { name: grpc, port: 50051, targetPort: grpc, appProtocol: kubernetes.io/h2c }
    - { name: http, port: 8080, targetPort: http }
