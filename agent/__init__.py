"""The edge agent: recordings, revolution framing, the simulator, and the gRPC client."""
