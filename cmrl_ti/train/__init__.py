"""Policy training: PPO on rsl-rl, the six-stage pipeline and export."""
