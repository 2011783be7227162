"""Control laws of the console: pure functions of measurements, commands and time."""
