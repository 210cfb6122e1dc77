"""Representation stage (paper Section 3): collision-aware preprocessing of depth images."""
