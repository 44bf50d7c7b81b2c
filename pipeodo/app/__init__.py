"""The application: the estimation session, replay, live runner, recorder, field check and the CLI.

The only layer that wires drivers, fusion and mapping together."""
