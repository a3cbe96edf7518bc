//! Reinforcement learning: environments, candle actor-critic, PPO, checkpoints, allocation-free inference.
