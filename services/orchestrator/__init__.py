"""The orchestrator: REST admin API that admits devices, places them on a backend and starts, watches,
configures and stops their per-device services (decoder, engines, selector)."""
