"""Evaluation: paper table 1, how its trials fail, the controller's tracking benchmark, rendering."""
