"""The google.rpc details of a failed gRPC call (``grpc-status-details-bin``): which field was wrong."""

from __future__ import annotations

import grpc
from google.rpc import error_details_pb2
from grpc_status import rpc_status


def field_violations(error: grpc.RpcError) -> list[tuple[str, str]]:
    """(field path, description) of each ``google.rpc.BadRequest`` field violation of a failed call,
    e.g. ``[("intrinsics.fx", "intrinsics.fx: got 1e-300, expected > 0 (in float32)")]``; [] without any."""
    status = rpc_status.from_call(error) if isinstance(error, grpc.Call) else None
    out = []
    for detail in status.details if status is not None else ():
        if detail.Is(error_details_pb2.BadRequest.DESCRIPTOR):
            bad = error_details_pb2.BadRequest()
            detail.Unpack(bad)
            out += [(v.field, v.description) for v in bad.field_violations]
    return out
