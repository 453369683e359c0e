"""The wire: what crosses Zenoh and what MCAP keeps, shared by the services, replay and the CLI.

- `proto`: the selfcal.v1 protobuf messages (generated code checked in)
- `topics`: every key, its payload type, how it is sent and who publishes it
- `codec`: selfcal_core's types <-> the messages, one encode/decode pair per type
- `mcap`: the recording's writer (`McapLog`, `RunRecorder`) and reader (`read_recording`)
- `runspec`: `RunSpec`, what defines one run (spec.json, RunInfo)

Its modules import selfcal_core and the wire's libraries, never a service, replay or the CLI."""

__all__ = ["codec", "mcap", "proto", "runspec", "topics"]
