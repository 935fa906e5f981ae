"""gRPC error statuses with google.rpc details: which field (its wire path) and value were wrong.

A failed call carries a ``google.rpc.Status`` in its ``grpc-status-details-bin`` trailer (read by
``grpc_status.rpc_status.from_call`` and every gRPC library's rich-error helpers):

- INVALID_ARGUMENT with a field: ``google.rpc.BadRequest``, one field violation whose ``field`` is the
  path in the request message (``intrinsics.fx``, ``perception.features``) and whose ``description``
  names the value seen and what is expected;
- RESOURCE_EXHAUSTED over a configured limit: ``google.rpc.QuotaFailure``, ``subject`` the setting's
  name, ``description`` its value.
"""

from __future__ import annotations

import grpc
from google.protobuf import any_pb2
from google.rpc import error_details_pb2, status_pb2
from grpc_status import rpc_status

# Engine field names (embodiedsplat.frame) -> the Frame message's field paths.
_WIRE_PATH = {
    "rgb": "color", "timestamp": "timestamp_s", "instance_ids": "perception.instance_ids",
    "instance_features": "perception.features", "embedding_space": "perception.embedding_space",
}


def wire_path(field: str) -> str:
    """The request-message path of a field named by the engine or the service (``rgb`` -> ``color``)."""
    return _WIRE_PATH.get(field, field)


def _packed(message) -> any_pb2.Any:
    out = any_pb2.Any()
    out.Pack(message)
    return out


def rich_status(code: grpc.StatusCode, message: str, field: str = "", limit: str = "",
                limit_value=None) -> grpc.Status:
    """A status whose trailer holds the google.rpc details of ``field`` / ``limit`` (none without them)."""
    details = []
    if field and code is grpc.StatusCode.INVALID_ARGUMENT:
        details.append(_packed(error_details_pb2.BadRequest(field_violations=[
            error_details_pb2.BadRequest.FieldViolation(field=wire_path(field), description=message)])))
    if limit and code is grpc.StatusCode.RESOURCE_EXHAUSTED:
        details.append(_packed(error_details_pb2.QuotaFailure(violations=[
            error_details_pb2.QuotaFailure.Violation(subject=limit, description=f"{limit} = {limit_value}: {message}")])))
    return rpc_status.to_status(status_pb2.Status(code=code.value[0], message=message, details=details))


async def abort(context, code: grpc.StatusCode, message: str, field: str = "", limit: str = "",
                limit_value=None):
    """End the call with ``code`` and its rich details (never returns)."""
    status = rich_status(code, message, field, limit, limit_value)
    await context.abort(status.code, status.details, status.trailing_metadata)
