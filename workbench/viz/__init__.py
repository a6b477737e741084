"""Visualization: Rerun recordings of runs and comparisons (every ``rerun`` call is in ``recording``)."""
