"""The console: controllers, stage interface, control loop, API and command line."""
