"""data pipeline."""
