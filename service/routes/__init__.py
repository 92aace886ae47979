"""One router per resource: health, geometries, jobs (and their results)."""
