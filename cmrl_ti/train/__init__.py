"""Policy training: PPO on rsl-rl, the five-stage pipeline and export."""
