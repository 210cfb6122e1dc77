"""The navigation task: observations, rewards, terminations, and the rsl-rl VecEnv adapter."""
