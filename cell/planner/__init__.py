"""Bridge Cell."""
