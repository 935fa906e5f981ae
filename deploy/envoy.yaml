# Session routing across many GPU machines: clients send `x-session-id: <id>` (gRPC metadata or HTTP
# header); a consistent-hash (ring hash) load balancer pins each session to one pod. A session is
# created on any pod with a client-chosen id (CreateSession.session_id) so the id is known up front.
static_resources:
  listeners:
    - name: ingress
      address: { socket_address: { address: 0.0.0.0, port_value: 10000 } }
      filter_chains:
        - filters:
            - name: envoy.filters.network.http_connection_manager
              typed_config:
                "@type": type.googleapis.com/envoy.extensions.filters.network.http_connection_manager.v3.HttpConnectionManager
                stat_prefix: ingress
                codec_type: AUTO
                stream_idle_timeout: 0s          # long-lived frame streams
                route_config:
                  virtual_hosts:
                    - name: embodiedsplat
                      domains: ["*"]
                      routes:
                        - match: { prefix: "/embodiedsplat.v1.Ingest/" }
                          route: { cluster: grpc, timeout: 0s, hash_policy: [{ header: { header_name: x-session-id } }] }
                        - match: { prefix: "/" }
                          route: { cluster: http, hash_policy: [{ header: { header_name: x-session-id } }] }
                http_filters:
                  - name: envoy.filters.http.router
                    typed_config: { "@type": type.googleapis.com/envoy.extensions.filters.http.router.v3.Router }
  clusters:
    - name: grpc
      type: STRICT_DNS
      lb_policy: RING_HASH
      typed_extension_protocol_options:
        envoy.extensions.upstreams.http.v3.HttpProtocolOptions:
          "@type": type.googleapis.com/envoy.extensions.upstreams.http.v3.HttpProtocolOptions
          explicit_http_config: { http2_protocol_options: {} }
      load_assignment:
        cluster_name: grpc
        endpoints: [{ lb_endpoints: [{ endpoint: { address: { socket_address: { address: embodiedsplat, port_value: 50051 } } } }] }]
    - name: http
      type: STRICT_DNS
      lb_policy: RING_HASH
      load_assignment:
        cluster_name: http
        endpoints: [{ lb_endpoints: [{ endpoint: { address: { socket_address: { address: embodiedsplat, port_value: 8080 } } } }] }]
