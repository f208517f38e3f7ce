"""dronetwin: physical package."""
