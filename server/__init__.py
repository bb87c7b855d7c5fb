"""The studio process: CLI, viser UI, FastAPI API, run loop, recorder, jobs."""
