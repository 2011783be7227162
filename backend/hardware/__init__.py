"""One stage interface for the simulated stage and real devices (backend.hardware.stage), and its
implementations. Nothing is imported here: a process that keeps a clock sets its environment
(rtsched) before numpy loads."""
