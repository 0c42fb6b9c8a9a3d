"""One router per resource: health, jobs, uploads, instrument, keys."""
