"""Batch work on MCAP files: training samples, scoring, reports, the baseline."""
