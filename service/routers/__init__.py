"""One router per resource: bench, control, walls, experiments, logs, telemetry, analysis."""
