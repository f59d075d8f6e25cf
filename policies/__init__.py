"""Policies for coopenv: heuristic baselines and Stable-Baselines3 training (built on the environment)."""
