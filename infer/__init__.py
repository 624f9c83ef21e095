"""infer pipeline."""
