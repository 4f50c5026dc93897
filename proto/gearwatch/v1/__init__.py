"""Generated gRPC/protobuf code of the wire contract ``gearwatch.v1`` (see proto/)."""
