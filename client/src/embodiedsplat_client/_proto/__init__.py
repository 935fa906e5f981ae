"""Generated from proto/embodiedsplat/v1 by client/gen_proto.py: do not edit."""
