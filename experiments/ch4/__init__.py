"""Thesis chapter 4, the input adapter: calibrate (the calibration positions and sweeps of both
robots, to MCAP), adapt (the learned adapters and docs/chapter4.md)."""
