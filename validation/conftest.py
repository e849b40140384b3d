"""Third-party cross-checks; see validation/_refs.py for the skip rule."""
