"""train pipeline."""
