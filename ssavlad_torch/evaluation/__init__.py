"""Evaluation: metrics, the MRCLAM real-data experiment, and the sweep that writes Table 1 and Figs 1-4."""
