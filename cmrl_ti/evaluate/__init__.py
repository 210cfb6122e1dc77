"""Evaluation: batched flights, metrics, and (later) the paper's protocol, tables and plots."""
