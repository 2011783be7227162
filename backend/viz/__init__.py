"""The viser 3D scene of the stage: it displays, it never commands."""
