"""Protobuf and gRPC code generated from proto/arcoord/v1 (``make proto``)."""
