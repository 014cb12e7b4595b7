"""Benchmarks: commands that print figures and log them to MLflow."""
