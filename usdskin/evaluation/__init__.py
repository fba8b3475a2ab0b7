"""Scoring a result against truth, its report and plots, QC previews."""
