"""The wire format: protobuf messages of selfcal_v1.proto (generated code checked in)."""
