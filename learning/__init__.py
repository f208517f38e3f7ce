"""dronetwin: learning package."""
