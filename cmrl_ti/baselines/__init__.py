"""Non-learned controllers flown through the same protocol as the learned policies."""
