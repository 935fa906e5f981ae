"""Thin client of the EmbodiedSplat streaming service (no torch).

    from embodiedsplat_client import Client, iter_dataset
    client = Client("localhost:50051", "http://localhost:8080")
    session = client.create_session()
    session.stream(iter_dataset("7scenes-redkitchen", limit=100), progress=True)
    session.query("a red cupboard", top_k=5)
"""

from embodiedsplat_proto import ingest_pb2 as pb

from .client import Client, Rendered, ServiceError, Session, StreamResult
from .datasets import dataset_length, iter_dataset, open_dataset
from .rpc_errors import field_violations
from .wire import MAX_MESSAGE_BYTES, channel_options, encode_frame, server_options

__all__ = [
    "MAX_MESSAGE_BYTES", "Client", "Rendered", "ServiceError", "Session", "StreamResult", "channel_options",
    "dataset_length", "encode_frame", "field_violations", "iter_dataset", "open_dataset", "pb", "server_options",
]
__version__ = "0.1.0"
