"""dronetwin: experiments package."""
