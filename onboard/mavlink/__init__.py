"""MAVLink: link ownership, the SI codec, and the telemetry log writer."""
