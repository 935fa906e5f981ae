# buf lint of proto/ (CI: .ci/run runs `buf lint proto`; buf is pinned as buf-bin in pyproject's test extra).
version: v2
modules:
  - path: .
lint:
  use:
    - STANDARD
  except:
    # The service and its message names are the wire's: renaming Ingest to IngestService changes every
    # method path (/embodiedsplat.v1.Ingest/StreamFrames) that deployed clients call, and Frame /
    # FrameAck / SessionInfo are each shared by several RPCs on purpose (a frame is the same message
    # streamed or sent alone; every lifecycle call answers the session's state).
    - SERVICE_SUFFIX
    - RPC_REQUEST_STANDARD_NAME
    - RPC_RESPONSE_STANDARD_NAME
    - RPC_REQUEST_RESPONSE_UNIQUE
