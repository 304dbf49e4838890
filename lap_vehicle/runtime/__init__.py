"""The on-vehicle runtime: timing, tracking, smoothing, watchdog, the planning loop."""
