"""The console's runtime: each axis's control loop in a process of its own (the servo, the
clock, the shared state and telemetry ring it writes), the host side that commands it and watches
it, the recorder, the store and the audit log, commissioning, and the console service the API
calls."""
