"""Generated gRPC stubs for proto/nerfgrad/v1/geometry.proto (``make proto``; do not edit).

The one copy of the stubs: the nerfgrad server imports them from here too, so both sides always
speak the same contract.
"""

from . import geometry_pb2, geometry_pb2_grpc

__all__ = ["geometry_pb2", "geometry_pb2_grpc"]
