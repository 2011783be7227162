"""The control loop in its own thread, its telemetry ring, the recorder and the audit log."""
