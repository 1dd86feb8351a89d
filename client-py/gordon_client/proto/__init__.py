"""Generated gRPC stubs for gordon.v1 (scripts/gen_proto.py)."""
