"""Views of a running fleet: the terminal dashboard."""
