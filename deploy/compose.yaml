# docker compose -f deploy/compose.yaml up --build
services:
  embodiedsplat:
    build: { context: .., dockerfile: Dockerfile }
    image: embodiedsplat-server:0.1.0
    # all interfaces inside the container (the server's default is loopback); set API keys before exposing it
    command: ["--device", "cpu", "--perception", "conse", "--grpc-host", "0.0.0.0", "--http-host", "0.0.0.0"]
    environment:
      EMBODIEDSPLAT_MAX_SESSIONS: "8"
      EMBODIEDSPLAT_QUEUE_SIZE: "8"
      # EMBODIEDSPLAT_API_KEYS: "change-me"          # comma-separated; enables auth on REST and gRPC
    ports: ["50051:50051", "8080:8080"]
    volumes: ["snapshots:/data"]
    stop_grace_period: 90s                            # > drain_timeout_s (60 s) + snapshot time
    # GPU: uncomment and set --device cuda (one container per GPU)
    # deploy: { resources: { reservations: { devices: [{ driver: nvidia, count: 1, capabilities: [gpu] }] } } }
volumes:
  snapshots: {}
