"""Offline identification of the prediction model's parameters from flight logs."""
