"""dronetwin: twin package."""
