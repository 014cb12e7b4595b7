"""Studies over several pipeline runs (the seed study)."""
