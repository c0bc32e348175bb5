"""Bag recorder and player nodes, telemetry report and timeline plots."""
