"""Gain design for the Ragnar robot: sweeps, tuning, reports and the `ragnar` command."""
