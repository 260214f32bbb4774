"""Evaluation: the two-stage protocol (baseline vs. adaptor), metrics, reports and plots."""
