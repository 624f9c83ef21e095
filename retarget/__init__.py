"""retarget pipeline."""
