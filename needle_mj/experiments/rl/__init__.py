"""Reinforcement learning: the steering environment (`env`) and its Gymnasium wrapper and
registration (`env_gym`, id needle_mj/Steer-v0)."""
