"""minmpc.proto: MAVLink dialect (generated module), link, frame conversions, log/telemetry schemas."""
