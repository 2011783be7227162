"""The HTTP and WebSocket API of the console (FastAPI)."""
