"""Figures, the markdown report, summary.json and the artifact inspector."""
