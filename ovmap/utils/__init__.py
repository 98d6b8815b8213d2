"""Small helpers shared across ovmap (atomic file writes, logging, progress bars)."""
