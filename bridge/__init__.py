"""dronetwin: bridge package."""
