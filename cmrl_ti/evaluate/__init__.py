"""Evaluation: batched flights, metrics, the paper's protocol (and the validation and single-obstacle ones),
tables and plots.
"""
